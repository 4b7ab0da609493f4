#!/usr/bin/env bash
# Recipe for the shipped default model: render generator sequences (many seeds and scenarios) with
# dimde-synth, then train on all of them with dimde-train at a fixed seed.
#
#   scripts/train_default.sh STEPS [WORK_DIR]
#
# Rerunnable: finished sequences are kept (a sequence is finished once its meta.json exists, which
# dimde-synth writes last), and an existing run in WORK_DIR/run is resumed up to STEPS.
# Environment overrides: N_SEQ (sequences, default 24), FRAMES (per sequence, 40), GEN_SIZE (rendered
# size WxH, 640x192), TRAIN_SIZE (training = net size WxH, 320x96), PRESET (cpu), DEVICE (cpu),
# SEED (training seed, 42), SEED0 (first generator seed, 1000), THREADS (torch CPU threads, torch's default),
# LR_DECAY_EPOCHS (11).
set -euo pipefail

if [ $# -lt 1 ] || ! [[ "$1" =~ ^[0-9]+$ ]]; then
  echo "usage: $0 STEPS [WORK_DIR]" >&2
  exit 2
fi
STEPS="$1"
WORK="${2:-work_data/default_model}"
N_SEQ="${N_SEQ:-24}"
FRAMES="${FRAMES:-40}"
GEN_SIZE="${GEN_SIZE:-640x192}"
TRAIN_SIZE="${TRAIN_SIZE:-320x96}"
PRESET="${PRESET:-cpu}"
DEVICE="${DEVICE:-cpu}"
SEED="${SEED:-42}"
SEED0="${SEED0:-1000}"
SCENARIOS=(mixed static targets3 targets5 speed-low speed-medium speed-high vehicle pedestrian animal
           targets10 same-speed)

mkdir -p "$WORK/sequences"
data_args=()
for ((i = 0; i < N_SEQ; i++)); do
  scenario="${SCENARIOS[$((i % ${#SCENARIOS[@]}))]}"
  seed=$((SEED0 + i))
  dir="$WORK/sequences/${scenario}_${seed}"
  if [ ! -f "$dir/meta.json" ]; then
    dimde-synth --out "$dir" --scenario "$scenario" --seed "$seed" --frames "$FRAMES" --size "$GEN_SIZE" \
      --force --no-progress
  fi
  data_args+=(--data "$dir")
done

# The training seed and schedule are fixed in a config file kept beside the run (the recipe's record):
# lr 3e-4, x0.1 after LR_DECAY_EPOCHS epochs (default 11: step 1672 with 24 sequences of 40 frames).
LR_DECAY_EPOCHS="${LR_DECAY_EPOCHS:-11}"
printf '{"train": {"seed": %d, "lr_decay_epochs": %d}}\n' "$SEED" "$LR_DECAY_EPOCHS" > "$WORK/train_config.json"
resume=()
threads=()
if [ -n "${THREADS:-}" ]; then
  threads=(--threads "$THREADS")
fi
if [ -f "$WORK/run/ckpt_last.pt" ]; then
  resume=(--resume)
fi
dimde-train "${data_args[@]}" --out "$WORK/run" --preset "$PRESET" --config "$WORK/train_config.json" \
  --size "$TRAIN_SIZE" --steps "$STEPS" --device "$DEVICE" "${threads[@]}" "${resume[@]}"
echo "checkpoint: $WORK/run/ckpt_last.pt (export with dimde-export)"
