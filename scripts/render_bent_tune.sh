#!/usr/bin/env bash
# Render the bent and graded tune streets into OUT_DIR/<seed>: generator seeds 12100-12105 (never trained
# on), curved roads and grade changes (dimde-synth --curve 0.0066 --grade 0.08), random cameras, shadows,
# 8 frames at 640x192; mixed scenario, the last two targets5. Used by compare_checkpoints.sh (the "bent"
# column) and measure_default.sh (docs/figures/bent.txt), so both score the same sequences.
#
#   scripts/render_bent_tune.sh OUT_DIR
set -euo pipefail
if [ $# -ne 1 ]; then echo "usage: $0 OUT_DIR" >&2; exit 2; fi
for seed in 12100 12101 12102 12103 12104 12105; do
  scen=mixed; [ "$seed" -ge 12104 ] && scen=targets5
  dimde-synth --out "$1/$seed" --seed "$seed" --scenario "$scen" --frames 8 --size 640x192 --curve 0.0066 \
    --grade 0.08 --random-camera --shadows --force --no-progress >/dev/null
done
