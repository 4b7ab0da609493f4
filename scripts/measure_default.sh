#!/usr/bin/env bash
# Export the default model from a checkpoint into the package, then measure it: accuracy
# (dimde-eval on held-out generator seeds >= 10000 and on the real RGB-D frames of ../shared/data),
# latency (dimde-bench) and a preview of the sample clip. Every figure in the README comes from here.
#
#   scripts/measure_default.sh CHECKPOINT [FIG_DIR]
set -euo pipefail
if [ $# -lt 1 ]; then echo "usage: $0 CHECKPOINT [FIG_DIR]" >&2; exit 2; fi
CKPT="$1"
FIG="${2:-docs/figures}"
SHARED="${SHARED:-../shared/data}"
SEEDS="${SEEDS:-10000,10001,10002}"
BUNDLE=dimde_infer/default_bundle
mkdir -p "$FIG"

dimde-export "$CKPT" --out "$BUNDLE" --height "${NET_H:-96}" --width "${NET_W:-320}" --dynamic-size --name dimde-default-cpu --force \
  | tee "$FIG/export.txt"

# held-out generator sequences rendered at 640x192 (the net runs at its 320x96 and motion masks at 2x):
# a source larger than the net, as with any real video
EVAL=(--bundle "$BUNDLE" --seed "$SEEDS" --frames 8 --size "${EVAL_SIZE:-640x192}" --markdown --no-progress)
dimde-eval "${EVAL[@]}" --ablation --json "$FIG/ablation.json" | tee "$FIG/ablation.md"
dimde-eval "${EVAL[@]}" --ablation --motion-depth --json "$FIG/ablation_motion_depth.json" | tee "$FIG/ablation_motion_depth.md"
# oracle masks (the generator's moving-object labels): separates mask errors from depth / DSA errors
dimde-eval "${EVAL[@]}" --ablation --masks gt --json "$FIG/ablation_oracle_masks.json" | tee "$FIG/ablation_oracle_masks.md"
dimde-eval "${EVAL[@]}" --ablation --motion-scale 1 --json "$FIG/ablation_motion_scale1.json" \
  | tee "$FIG/ablation_motion_scale1.md"
dimde-eval "${EVAL[@]}" --scenarios --json "$FIG/scenarios.json" | tee "$FIG/scenarios.md"
# the same held-out seeds rendered at the net size (motion masks at 320x96)
dimde-eval --bundle "$BUNDLE" --seed "$SEEDS" --frames 8 --markdown --no-progress --ablation \
  --json "$FIG/ablation_320x96.json" | tee "$FIG/ablation_320x96.md"
for fmt in kitti:kitti_object tum:open3d_rgbd nyu:open3d_rgbd sun:open3d_rgbd; do
  f="${fmt%%:*}"; d="${fmt#*:}"
  if [ -d "$SHARED/$d" ]; then
    dimde-eval --bundle "$BUNDLE" --data "$SHARED/$d" --format "$f" --markdown --json "$FIG/real_$f.json" \
      --no-progress | tee "$FIG/real_$f.md"
  fi
done

dimde-bench --bundle "$BUNDLE" --frames 40 --warmup 5 --threads 1 --checkpoint "$CKPT" --markdown \
  --json "$FIG/bench.json" --no-progress | tee "$FIG/bench.md"
dimde-bench --bundle "$BUNDLE" --size 640x192 --frames 40 --warmup 5 --threads 1 --checkpoint "$CKPT" --markdown \
  --json "$FIG/bench_640x192.json" --no-progress | tee "$FIG/bench_640x192.md"
dimde-bench --bundle "$BUNDLE" --input samples/udacity_solidWhiteRight_48f.mp4 --frames 40 --warmup 5 --threads 1 \
  --no-pytorch --markdown --json "$FIG/bench_sample.json" --no-progress | tee "$FIG/bench_sample.md"
dimde-bench --bundle "$BUNDLE" --frames 20 --warmup 3 --threads 1 --no-pytorch --sweep iterations=0,1,3,5,8 \
  --markdown --no-progress | tee "$FIG/sweep_iterations.md"
dimde-bench --bundle "$BUNDLE" --frames 20 --warmup 3 --threads 1 --no-pytorch --sweep size=320x96,640x192,1024x320 \
  --markdown --no-progress | tee "$FIG/sweep_size.md"

cp docs/MODEL_CARD.md "$BUNDLE/MODEL_CARD.md"
rm -rf /tmp/dimde_sample_out
dimde-infer samples/udacity_solidWhiteRight_48f.mp4 --out /tmp/dimde_sample_out --save color,video --side-by-side \
  --threads 1 --quiet
python - "$FIG" <<'PY'
import json, shutil, sys
fig = sys.argv[1]
shutil.copy("/tmp/dimde_sample_out/color/000024.png", f"{fig}/sample_preview.png")
s = json.load(open("/tmp/dimde_sample_out/summary.json"))
json.dump(s, open(f"{fig}/sample_summary.json", "w"), indent=2)
print("sample:", s["frames"]["written"], "frames,", s["fps"], "fps")
PY
