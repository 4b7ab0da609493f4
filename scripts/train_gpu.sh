#!/usr/bin/env bash
# The default recipe on a GPU for a fixed time budget, then export: prior for 60% of MINUTES, mixed for
# the rest (dimde-train --minutes stops each run with its checkpoint saved), then dimde-export.
#
#   scripts/train_gpu.sh MINUTES [WORK_DIR]
# Needs the project (pip install -e '.[train]' on a machine whose torch has CUDA) and the generator
# sequences (rendered by scripts/render_training_set.sh if missing); real video from $SHARED if present.
set -euo pipefail
if [ $# -lt 1 ] || ! [[ "$1" =~ ^[0-9]+([.][0-9]+)?$ ]]; then echo "usage: $0 MINUTES [WORK_DIR]" >&2; exit 2; fi
MIN="$1"; WORK="${2:-work_data/gpu_model}"
A=$(python -c "print(round(0.6 * $MIN, 2))"); B=$(python -c "print(round(0.4 * $MIN, 2))")
here="$(cd "$(dirname "$0")" && pwd)"
# many steps: the time budget is what stops each run
DEVICE=cuda THREADS="${THREADS:-8}" STEPS_A=1000000 STEPS_B=0 STEPS_C=0 STEPS_D=0 STEPS_E=0 STEPS_F=0 STEPS_G=0 STEPS_H=0 STEPS_I=0 EXTRA_A="--minutes $A" "$here/train_default.sh" "$WORK"
DEVICE=cuda THREADS="${THREADS:-8}" STEPS_A=0 STEPS_B=1000000 STEPS_C=0 STEPS_D=0 STEPS_E=0 STEPS_F=0 STEPS_G=0 STEPS_H=0 STEPS_I=0 EXTRA_B="--minutes $B" "$here/train_default.sh" "$WORK"
python -m dimde_models.checkpoint "$WORK/mixed/ckpt_last.pt" "$WORK/weights.pt"
dimde-export "$WORK/weights.pt" --out "$WORK/bundle" --height 96 --width 320 --dynamic-size --force
echo "bundle: $WORK/bundle (dimde-infer VIDEO --bundle $WORK/bundle --out DIR)"
