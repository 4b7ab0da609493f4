#!/usr/bin/env bash
# Same-machine training speed against an older version of the trainer: the default `dimde-train` step
# (cpu preset, 320x96, batch 6, self-supervised on one generator sequence rendered by the old version's
# dimde-synth) of OLD_COMMIT (a git worktree on PYTHONPATH) and of this checkout, in alternate runs, so
# both see the same machine. Each run trains STEPS steps; the rate is taken between the log's step 10
# and its last step (the first steps pay for start-up and the flow cache).
#
#   scripts/train_speed_baseline.sh OLD_COMMIT [PAIRS] [THREADS] [STEPS]     (defaults 3, 2, 20)
#
# Prints one line per run and writes nothing outside a temporary folder (and a git worktree entry,
# removed at exit). Needs this checkout installed (pip install -e '.[train]') and git. OLD_COMMIT must
# have the early package layout (cli/, models/, export/, dimde_infer/; no measure/ or synth/ yet).
set -euo pipefail
usage="usage: $0 OLD_COMMIT [PAIRS] [THREADS] [STEPS]   (alternate run pairs, default 3; torch threads, 2;
       training steps a run, more than 10, default 20)"
case "${1:-}" in ""|-h|--help) echo "$usage" >&2; exit 2;; esac
OLD="$1"; PAIRS="${2:-3}"; THREADS="${3:-2}"; STEPS="${4:-20}"
for v in "$PAIRS" "$THREADS" "$STEPS"; do
  [[ "$v" =~ ^[1-9][0-9]*$ ]] || { echo "error: PAIRS, THREADS and STEPS must be positive integers, got '$v'" >&2; exit 2; }
done
[ "$STEPS" -gt 10 ] || { echo "error: STEPS must be more than 10 (the rate is taken from step 10 on), got $STEPS" >&2; exit 2; }
command -v dimde-train >/dev/null || { echo "error: dimde-train not on PATH (pip install -e '.[train]')" >&2; exit 2; }
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
git -C "$ROOT" rev-parse --verify -q "$OLD^{commit}" >/dev/null || { echo "error: $OLD is not a commit here" >&2; exit 2; }
for d in cli models export dimde_infer; do   # the layout the package links below expect
  git -C "$ROOT" cat-file -e "$OLD:$d" 2>/dev/null || { echo "error: $OLD has no $d/ (another package layout)" >&2; exit 2; }
done
for d in measure synth; do   # packages of later layouts would be imported from this checkout instead
  if git -C "$ROOT" cat-file -e "$OLD:$d" 2>/dev/null; then
    echo "error: $OLD has $d/, which this script does not link (it times the layout before it)" >&2; exit 2
  fi
done
TMP="$(mktemp -d)"
cleanup() {
  git -C "$ROOT" worktree remove --force "$TMP/old" >/dev/null 2>&1 || true
  rm -rf "$TMP"; git -C "$ROOT" worktree prune
}
trap cleanup EXIT
git -C "$ROOT" worktree add -f -q --detach "$TMP/old" "$OLD"
mkdir "$TMP/pk"   # the old version's packages under their import names (pyproject's package-dir)
ln -s "$TMP/old/dimde_infer" "$TMP/pk/dimde_infer"; ln -s "$TMP/old/models" "$TMP/pk/dimde_models"
ln -s "$TMP/old/export" "$TMP/pk/dimde_export"; ln -s "$TMP/old/cli" "$TMP/pk/dimde_cli"
old() {  # old MODULE ARGS...: run the old version's CLI module (from $TMP, so this checkout is not on sys.path)
  local mod="$1"; shift
  (cd "$TMP" && PYTHONPATH="$TMP/pk" python -c "import sys; from $mod import main; main(sys.argv[1:])" "$@")
}
old dimde_cli.synth --out "$TMP/seq" --scenario mixed --seed 1000 --frames 40 --size 640x192 2>/dev/null >/dev/null \
  || { echo "error: $OLD's dimde-synth failed (rerun without the redirections to see why)" >&2; exit 1; }
rate() {  # rate RUN_DIR: samples/s between the log's step 10 and its last step (batch 6)
  python -c "
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1] + '/log.jsonl')]
a = next(r for r in rows if r['step'] >= 10); b = rows[-1]
print(f\"{6 * (b['step'] - a['step']) / (b['elapsed_s'] - a['elapsed_s']):.2f} samples/s, \"
      f\"{1000 * (b['elapsed_s'] - a['elapsed_s']) / (b['step'] - a['step']):.0f} ms/step (steps {a['step']}-{b['step']})\")" "$1"
}
echo "# default dimde-train step, 320x96, batch 6, $THREADS threads, one generator sequence; $(python -c 'import platform; print(platform.processor() or platform.machine())') $(grep -m1 'model name' /proc/cpuinfo 2>/dev/null | cut -d: -f2 | xargs)"
run_old() {
  rm -rf "$TMP/run_old"
  old dimde_cli.train --data "$TMP/seq" --out "$TMP/run_old" --steps "$STEPS" --threads "$THREADS" --batch-size 6 --quiet >/dev/null
  echo "$OLD: $(rate "$TMP/run_old")"
}
run_new() {
  rm -rf "$TMP/run_new"
  dimde-train --data "$TMP/seq" --out "$TMP/run_new" --steps "$STEPS" --threads "$THREADS" --batch-size 6 --quiet >/dev/null
  echo "this version: $(rate "$TMP/run_new")"
}
for i in $(seq "$PAIRS"); do   # alternate which goes first, so neither always runs on a cooler machine
  if [ $((i % 2)) -eq 1 ]; then run_old; run_new; else run_new; run_old; fi
done
