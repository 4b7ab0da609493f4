#!/usr/bin/env bash
# Same-machine training speed against an older version of the trainer: the default `dimde-train` step
# (cpu preset, 320x96, batch 6, self-supervised on one generator sequence rendered by the old version's
# dimde-synth) of OLD_COMMIT (a git worktree on PYTHONPATH) and of this checkout, in alternate runs, so
# both see the same machine. Each run trains STEPS steps; the rate is taken between the log's step 10
# and its last step (the first steps pay for start-up and the flow cache).
#
#   scripts/train_speed_baseline.sh OLD_COMMIT [PAIRS] [THREADS] [STEPS]     (defaults 3, 2, 20)
#
# Prints one line per run and writes nothing outside a temporary folder. Needs this checkout installed
# (pip install -e '.[train]') and git.
set -euo pipefail
if [ $# -lt 1 ]; then echo "usage: $0 OLD_COMMIT [PAIRS] [THREADS] [STEPS]" >&2; exit 2; fi
OLD="$1"; PAIRS="${2:-3}"; THREADS="${3:-2}"; STEPS="${4:-20}"
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
git -C "$ROOT" rev-parse --verify -q "$OLD^{commit}" >/dev/null || { echo "error: $OLD is not a commit here" >&2; exit 2; }
TMP="$(mktemp -d)"
cleanup() { git -C "$ROOT" worktree remove --force "$TMP/old" >/dev/null 2>&1 || true; rm -rf "$TMP"; }
trap cleanup EXIT
git -C "$ROOT" worktree add -f -q --detach "$TMP/old" "$OLD"
mkdir "$TMP/pk"   # the old version's packages under their import names (pyproject's package-dir)
ln -s "$TMP/old/dimde_infer" "$TMP/pk/dimde_infer"; ln -s "$TMP/old/models" "$TMP/pk/dimde_models"
ln -s "$TMP/old/export" "$TMP/pk/dimde_export"; ln -s "$TMP/old/cli" "$TMP/pk/dimde_cli"
old() {  # old MODULE ARGS...: run the old version's CLI module (from $TMP, so this checkout is not on sys.path)
  local mod="$1"; shift
  (cd "$TMP" && PYTHONPATH="$TMP/pk" python -c "import sys; from $mod import main; main(sys.argv[1:])" "$@")
}
old dimde_cli.synth --out "$TMP/seq" --scenario mixed --seed 1000 --frames 40 --size 640x192 >/dev/null 2>&1
rate() {  # rate RUN_DIR: samples/s between the log's step 10 and its last step (batch 6)
  python -c "
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1] + '/log.jsonl')]
a = next(r for r in rows if r['step'] >= 10); b = rows[-1]
print(f\"{6 * (b['step'] - a['step']) / (b['elapsed_s'] - a['elapsed_s']):.2f} samples/s, \"
      f\"{1000 * (b['elapsed_s'] - a['elapsed_s']) / (b['step'] - a['step']):.0f} ms/step (steps {a['step']}-{b['step']})\")" "$1"
}
echo "# default dimde-train step, 320x96, batch 6, $THREADS threads, one generator sequence; $(python -c 'import platform; print(platform.processor() or platform.machine())') $(grep -m1 'model name' /proc/cpuinfo 2>/dev/null | cut -d: -f2 | xargs)"
for i in $(seq "$PAIRS"); do
  rm -rf "$TMP/run_old" "$TMP/run_new"
  old dimde_cli.train --data "$TMP/seq" --out "$TMP/run_old" --steps "$STEPS" --threads "$THREADS" --batch-size 6 --quiet >/dev/null
  echo "$OLD: $(rate "$TMP/run_old")"
  dimde-train --data "$TMP/seq" --out "$TMP/run_new" --steps "$STEPS" --threads "$THREADS" --batch-size 6 --quiet >/dev/null
  echo "this version: $(rate "$TMP/run_new")"
done
