#!/usr/bin/env bash
# Render generator streets seen by other cameras into OUT_DIR/<camera>_<seed>: the varied layout (open
# sides, set-back rows, cross streets, far backdrops), shadows, 8 frames of the mixed scenario, three seeds
# from SEED0 for each of four cameras: the training camera's shape (640x192, 81 degrees), 16:9 at 70 and
# at 90 degrees (640x360) and 4:3 at 60 degrees (640x480). Tune seeds 12200-12202 by default (never
# trained on); the README's held-out figures use 30001-30003. Used by compare_checkpoints.sh (the
# "cameras" column) and measure_default.sh (docs/figures/cameras.txt).
#
#   scripts/render_camera_tune.sh OUT_DIR [SEED0]
set -euo pipefail
if [ $# -lt 1 ] || [ $# -gt 2 ]; then echo "usage: $0 OUT_DIR [SEED0]" >&2; exit 2; fi
SEED0="${2:-12200}"
for cam in 640x192:81 640x360:70 640x360:90 640x480:60; do
  size="${cam%%:*}"; fov="${cam#*:}"
  for k in 0 1 2; do
    seed=$((SEED0 + k))
    dimde-synth --out "$1/${size}_${fov}deg_$seed" --seed "$seed" --scenario mixed --frames 8 --size "$size" \
      --fov "$fov" --layout varied --shadows --force --no-progress >/dev/null
  done
done
