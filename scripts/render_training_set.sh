#!/usr/bin/env bash
# Render the generator part of the default model's training data: N_SEQ sequences, each with its own
# randomised camera (height, field of view, pitch, speed, lighting: dimde_synth.CameraRanges) and a
# scenario cycling through all of them. Finished sequences (meta.json written last) are kept on a rerun.
#
#   scripts/render_training_set.sh OUT_DIR
# Environment: N_SEQ (default 480), FRAMES (12), GEN_SIZE (640x192), SEED0 (20000; the evaluation seeds
# 10000-10099 and this project's own held-out seeds 30000-30099 stay out of training), JOBS (1),
# LAYOUT (street; varied: open sides, set-back rows, cross streets, far backdrops: dimde-synth --layout),
# SHADOWS (0; 1: the boxes cast sun shadows on the ground, dimde-synth --shadows), PHOTOS (none; space-separated
# images, videos or folders of real photos for detail textures, dimde-synth --photos; no spaces in the paths),
# PARKED (0; a share in 0..1: cars parked along the curbs, dimde-synth --parked-cars), CURVE (0; the
# largest curvature in 1/m, at most 0.0066: dimde-synth --curve), GRADE (0; the largest grade change, a rise
# per metre, at most 0.12: dimde-synth --grade).
set -euo pipefail
if [ $# -lt 1 ]; then echo "usage: $0 OUT_DIR" >&2; exit 2; fi
OUT="$1"
N_SEQ="${N_SEQ:-480}"; FRAMES="${FRAMES:-12}"; GEN_SIZE="${GEN_SIZE:-640x192}"; SEED0="${SEED0:-20000}"
JOBS="${JOBS:-1}"; LAYOUT="${LAYOUT:-street}"; SHADOW_FLAG=""; [ "${SHADOWS:-0}" = 1 ] && SHADOW_FLAG="--shadows"
EXTRA_FLAGS=" --parked-cars ${PARKED:-0} --curve ${CURVE:-0} --grade ${GRADE:-0}"; for p in ${PHOTOS:-}; do EXTRA_FLAGS="$EXTRA_FLAGS --photos $p"; done
SCENARIOS=(mixed static targets3 targets5 speed-low speed-medium speed-high vehicle pedestrian animal
           targets10 same-speed)
mkdir -p "$OUT"
for ((i = 0; i < N_SEQ; i++)); do
  scenario="${SCENARIOS[$((i % ${#SCENARIOS[@]}))]}"
  seed=$((SEED0 + i))
  dir="$OUT/${scenario}_${seed}"
  [ -f "$dir/meta.json" ] && continue
  echo "dimde-synth --out $dir --scenario $scenario --seed $seed --frames $FRAMES --size $GEN_SIZE --random-camera --layout $LAYOUT $SHADOW_FLAG$EXTRA_FLAGS --force --no-progress"
done | xargs -P "$JOBS" -I{} sh -c '{} >/dev/null'
ls "$OUT" | wc -l
