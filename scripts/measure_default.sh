#!/usr/bin/env bash
# Export the default model from a checkpoint into the package, then measure it. Every figure in the
# README comes from here (outputs in FIG_DIR):
#   accuracy  dimde-eval on held-out generator seeds (ablation, scenario tables with mask precision /
#             recall), on bent and graded generator streets, on varied streets seen by other cameras (every fit:
#             cameras.txt), and on the real LiDAR frames of ../shared/data (KITTI, DGP) beside the ground-plane
#             prior (and centre-cropped to 16:9, 4:3, 2:1 and 5:2, every fit: real_*_16x9.txt ...; the squash: real_*_squash.txt);
#             metric depth from --camera-height 1.65 on the KITTI frames;
#   flicker   road flicker of real clips with and without the temporal fusion and the road-plane scale;
#   speed     dimde-bench at the net sizes and on a 1280x720 clip with --save color,video;
#             dimde-bench --train for the two recipe phases.
#
#   scripts/measure_default.sh CHECKPOINT [FIG_DIR]
set -euo pipefail
if [ $# -lt 1 ]; then echo "usage: $0 CHECKPOINT [FIG_DIR]" >&2; exit 2; fi
CKPT="$1"
FIG="${2:-docs/figures}"
SHARED="${SHARED:-../shared/data}"
SEEDS="${SEEDS:-10000,10001,10002}"
BUNDLE=dimde_infer/default_bundle
TMP="${TMPDIR:-/tmp}/dimde_measure"
mkdir -p "$FIG" "$TMP"

dimde-export "$CKPT" --out "$BUNDLE" --height "${NET_H:-96}" --width "${NET_W:-320}" --dynamic-size \
  --name dimde-default-cpu --force | tee "$FIG/export.txt"
cp docs/MODEL_CARD.md "$BUNDLE/MODEL_CARD.md"

EVAL=(--bundle "$BUNDLE" --seed "$SEEDS" --frames 8 --size 640x192 --markdown --no-progress)
dimde-eval "${EVAL[@]}" --ablation --json "$FIG/ablation.json" | tee "$FIG/ablation.md"
dimde-eval "${EVAL[@]}" --ablation --motion-depth --json "$FIG/ablation_motion_depth.json" | tee "$FIG/ablation_motion_depth.md"
dimde-eval "${EVAL[@]}" --ablation --motion-depth --no-grow --json "$FIG/ablation_motion_depth_no_grow.json" \
  | tee "$FIG/ablation_motion_depth_no_grow.md"
dimde-eval "${EVAL[@]}" --ablation --no-grow --json "$FIG/ablation_no_grow.json" | tee "$FIG/ablation_no_grow.md"
dimde-eval "${EVAL[@]}" --ablation --no-contact --json "$FIG/ablation_no_contact.json" | tee "$FIG/ablation_no_contact.md"
dimde-eval "${EVAL[@]}" --ablation --no-nearer --json "$FIG/ablation_no_nearer.json" | tee "$FIG/ablation_no_nearer.md"
dimde-eval "${EVAL[@]}" --ablation --no-join-flow --json "$FIG/ablation_no_join_flow.json" | tee "$FIG/ablation_no_join_flow.md"
dimde-eval "${EVAL[@]}" --ablation --no-persist --json "$FIG/ablation_no_persist.json" | tee "$FIG/ablation_no_persist.md"
dimde-eval "${EVAL[@]}" --ablation --no-road-bound --json "$FIG/ablation_no_road_bound.json" | tee "$FIG/ablation_no_road_bound.md"
dimde-eval "${EVAL[@]}" --ablation --no-trim --json "$FIG/ablation_no_trim.json" | tee "$FIG/ablation_no_trim.md"
dimde-eval "${EVAL[@]}" --ablation --mask-gap 1 --json "$FIG/ablation_mask_gap1.json" | tee "$FIG/ablation_mask_gap1.md"
dimde-eval "${EVAL[@]}" --ablation --no-depth-gate --json "$FIG/ablation_no_depth_gate.json" \
  | tee "$FIG/ablation_no_depth_gate.md"
dimde-eval "${EVAL[@]}" --scenarios --no-depth-gate --json "$FIG/scenarios_no_depth_gate.json" \
  | tee "$FIG/scenarios_no_depth_gate.md"
# the masks of three versions ago: the last pair of frames, no trim, no depth gate, no growth
dimde-eval "${EVAL[@]}" --ablation --mask-gap 1 --no-trim --no-grow --no-depth-gate --json "$FIG/ablation_mask_gap1_no_trim.json" \
  | tee "$FIG/ablation_mask_gap1_no_trim.md"
dimde-eval "${EVAL[@]}" --scenarios --no-road-bound --json "$FIG/scenarios_no_road_bound.json" \
  | tee "$FIG/scenarios_no_road_bound.md"
dimde-eval "${EVAL[@]}" --scenarios --no-nearer --json "$FIG/scenarios_no_nearer.json" | tee "$FIG/scenarios_no_nearer.md"
dimde-eval "${EVAL[@]}" --scenarios --no-join-flow --json "$FIG/scenarios_no_join_flow.json" \
  | tee "$FIG/scenarios_no_join_flow.md"
dimde-eval "${EVAL[@]}" --scenarios --motion-depth --json "$FIG/scenarios_motion_depth.json" \
  | tee "$FIG/scenarios_motion_depth.md"
dimde-eval "${EVAL[@]}" --ablation --motion-depth --no-persist --json "$FIG/ablation_motion_depth_no_persist.json" \
  | tee "$FIG/ablation_motion_depth_no_persist.md"
dimde-eval "${EVAL[@]}" --ablation --no-temporal --json "$FIG/ablation_no_temporal.json" | tee "$FIG/ablation_no_temporal.md"
dimde-eval "${EVAL[@]}" --ablation --masks gt --json "$FIG/ablation_oracle_masks.json" | tee "$FIG/ablation_oracle_masks.md"
# DSA's composite on every aligned object (the paper's rule) and no dynamic net at all, beside the default's
# hole rule; with the engine's masks and with oracle masks
dimde-eval "${EVAL[@]}" --ablation --dsa-everywhere --json "$FIG/ablation_dsa_everywhere.json" | tee "$FIG/ablation_dsa_everywhere.md"
dimde-eval "${EVAL[@]}" --ablation --masks gt --dsa-everywhere --json "$FIG/ablation_oracle_masks_dsa_everywhere.json" \
  | tee "$FIG/ablation_oracle_masks_dsa_everywhere.md"
dimde-eval "${EVAL[@]}" --ablation --no-dynamic --json "$FIG/ablation_no_dynamic.json" | tee "$FIG/ablation_no_dynamic.md"
dimde-eval "${EVAL[@]}" --ablation --masks gt --no-dynamic --json "$FIG/ablation_oracle_masks_no_dynamic.json" \
  | tee "$FIG/ablation_oracle_masks_no_dynamic.md"
dimde-eval "${EVAL[@]}" --scenarios --dsa-everywhere --json "$FIG/scenarios_dsa_everywhere.json" | tee "$FIG/scenarios_dsa_everywhere.md"
dimde-eval "${EVAL[@]}" --scenarios --no-dynamic --json "$FIG/scenarios_no_dynamic.json" | tee "$FIG/scenarios_no_dynamic.md"
dimde-eval "${EVAL[@]}" --scenarios --json "$FIG/scenarios.json" | tee "$FIG/scenarios.md"

# other cameras: varied-layout streets at the training camera's shape, 16:9 (70 and 90 degrees) and 4:3
# (60 degrees), held-out seeds 30001-30003, each fit (docs/figures/cameras.txt; the mean per camera last)
: > "$FIG/cameras.txt"
"$(dirname "$0")/render_camera_tune.sh" "$TMP/cams" 30001
for seq in "$TMP"/cams/*; do
  for fit in squash aspect focal; do
    echo "$(basename "$seq") --fit $fit: $(dimde-eval --bundle "$BUNDLE" --data "$seq" --fit "$fit" --no-progress | head -1)" \
      | tee -a "$FIG/cameras.txt"
  done
done
python - "$FIG/cameras.txt" <<'PY' | tee -a "$FIG/cameras.txt"
import re, sys
rows = {}
for line in open(sys.argv[1]):
    m = re.match(r"(\S+)_\d+ --fit (\w+): synthetic: AbsRel ([0-9.]+)", line)
    if m:
        rows.setdefault((m.group(1), m.group(2)), []).append(float(m.group(3)))
for (cam, fit), v in sorted(rows.items()):
    print(f"mean {cam} --fit {fit}: Abs Rel {sum(v) / len(v):.3f} over {len(v)} sequences")
PY

# bent and graded generator streets (the tune seeds scripts/compare_checkpoints.sh scores, never trained on)
: > "$FIG/bent.txt"
"$(dirname "$0")/render_bent_tune.sh" "$TMP/bent"
for seq in "$TMP"/bent/*; do
  echo "seed $(basename "$seq") ($(python -c "import json,sys; m=json.load(open(sys.argv[1])); print(f\"{m['scenario']}, curvature {m['road_curvature_per_m']:+.4f}/m, grade {m['road_grade']['grade']:+.3f}\")" "$seq/meta.json")): $(dimde-eval --bundle "$BUNDLE" --data "$seq" --no-progress | head -1)" \
    | tee -a "$FIG/bent.txt"
done

for fmt in kitti:kitti_object dgp:tri_dgp stereo:real_video/kitti_odom_06_pyslam; do
  f="${fmt%%:*}"; d="${fmt#*:}"
  if [ -d "$SHARED/$d" ]; then
    dimde-eval --bundle "$BUNDLE" --data "$SHARED/$d" --format "$f" --markdown --json "$FIG/real_$f.json" \
      --no-progress | tee "$FIG/real_$f.md"
    dimde-eval --bundle "$BUNDLE" --data "$SHARED/$d" --format "$f" --camera-height 1.65 --no-progress \
      --json "$FIG/real_${f}_metric.json" | tee "$FIG/real_${f}_metric.txt"
    dimde-eval --bundle "$BUNDLE" --data "$SHARED/$d" --format "$f" --fit aspect --no-progress \
      | tee "$FIG/real_${f}_aspect.txt"
    dimde-eval --bundle "$BUNDLE" --data "$SHARED/$d" --format "$f" --fit squash --no-progress \
      | tee "$FIG/real_${f}_squash.txt"
    if [ "$f" != stereo ]; then   # what other camera shapes see of the scene: centre crops, every fit
      for a in 16:9 4:3 2:1 5:2; do
        for fit in squash aspect focal; do
          dimde-eval --bundle "$BUNDLE" --data "$SHARED/$d" --format "$f" --aspect "$a" --fit "$fit" --no-progress \
            | head -1 | sed "s/^/$fit: /"
        done | tee "$FIG/real_${f}_${a/:/x}.txt"
      done
    fi
  fi
done

# flicker on real clips: the temporal fusion (default) and the road-plane scale on and off
KITTI_RAW="$SHARED/real_video/kitti_raw_2011_09_26_sfnd/image_02/data"
UDACITY="$SHARED/udacity_carnd_lanelines/solidWhiteRight.mp4"
: > "$FIG/flicker.txt"
for clip in "$KITTI_RAW" "$UDACITY"; do
  [ -e "$clip" ] || continue
  name="$(basename "$(dirname "$(dirname "$clip")")")"; [ -f "$clip" ] && name="$(basename "$clip" .mp4)"
  k=(); [ -d "$clip" ] && k=(--intrinsics 721.5377,721.5377,609.5593,172.854)
  for g in no-temporal no-ground-scale ground-scale; do
    rm -rf "$TMP/$name-$g"
    dimde-infer "$clip" --out "$TMP/$name-$g" --$g "${k[@]}" --save mask --threads 1 --quiet
    echo "$name --$g: $(dimde-eval --flicker "$TMP/$name-$g")" | tee -a "$FIG/flicker.txt"
  done
done
# moving cars on the Udacity clip against the hand-labelled boxes shipped with the tests
if [ -e "$UDACITY" ]; then
  dimde-eval --boxes tests/data/udacity_solidWhiteRight_boxes.json --run "$TMP/solidWhiteRight-no-ground-scale" \
    --json "$FIG/udacity_boxes.json" | tee "$FIG/udacity_boxes.txt"
  for v in "--no-persist" "--no-road-bound" "--no-contact" "--no-grow" "--no-trim" "--mask-gap 1" "--mask-gap 1 --no-trim --no-grow" \
           "--motion-depth" "--motion-depth --no-grow" "--motion-depth --no-persist" "--fit aspect" "--fit squash"; do
    name="ud$(echo "$v" | tr -d ' ' | sed 's/--/-/g')"
    rm -rf "$TMP/$name"
    # shellcheck disable=SC2086  # the variant's flags, split on purpose
    dimde-infer "$UDACITY" --out "$TMP/$name" $v --save mask --threads 1 --quiet
    dimde-eval --boxes tests/data/udacity_solidWhiteRight_boxes.json --run "$TMP/$name" | tee -a "$FIG/udacity_boxes.txt"
  done
  echo "solidWhiteRight --fit aspect: $(dimde-eval --flicker "$TMP/ud-fitaspect")" | tee -a "$FIG/flicker.txt"
  echo "solidWhiteRight --fit squash: $(dimde-eval --flicker "$TMP/ud-fitsquash")" | tee -a "$FIG/flicker.txt"
  rm -rf "$TMP/ud-motion-fit-squash"
  dimde-infer "$UDACITY" --out "$TMP/ud-motion-fit-squash" --motion-fit squash --save mask --threads 1 --quiet
  dimde-eval --boxes tests/data/udacity_solidWhiteRight_boxes.json --run "$TMP/ud-motion-fit-squash" \
    | tee -a "$FIG/udacity_boxes.txt"
fi
# lorries and cars queueing beside and ahead (the KITTI raw drive, its intrinsics) against the boxes shipped with the tests
if [ -e "$KITTI_RAW" ]; then
  : > "$FIG/kitti_raw_boxes.txt"
  for v in "" "--no-contact" "--no-grow" "--no-trim" "--mask-gap 1 --no-trim --no-grow" "--motion-depth"; do
    name="kraw$(echo "${v:---default}" | tr -d ' ' | sed 's/--/-/g')"
    rm -rf "$TMP/$name"
    # shellcheck disable=SC2086  # the variant's flags, split on purpose
    dimde-infer "$KITTI_RAW" --out "$TMP/$name" $v --intrinsics 721.5377,721.5377,609.5593,172.854 \
      --save mask --threads 1 --quiet
    dimde-eval --boxes tests/data/kitti_raw_sfnd_boxes.json --run "$TMP/$name" | tee -a "$FIG/kitti_raw_boxes.txt"
  done
fi
# cars queueing ahead in city traffic (YOLOP's sample clip, 320x240) against the boxes shipped with the tests
YOLOP="$SHARED/yolop/input1.gif"
if [ -e "$YOLOP" ]; then
  : > "$FIG/yolop_boxes.txt"
  for m in aspect squash; do
    rm -rf "$TMP/yolop-$m"
    dimde-infer "$YOLOP" --out "$TMP/yolop-$m" --motion-fit $m --save mask --threads 1 --quiet
    dimde-eval --boxes tests/data/yolop_input1_boxes.json --run "$TMP/yolop-$m" | tee -a "$FIG/yolop_boxes.txt"
  done
  for v in "--no-contact" "--no-grow" "--mask-gap 1 --no-trim --no-grow"; do
    name="yolop$(echo "$v" | tr -d ' ' | sed 's/--/-/g')"
    rm -rf "$TMP/$name"
    # shellcheck disable=SC2086  # the variant's flags, split on purpose
    dimde-infer "$YOLOP" --out "$TMP/$name" $v --save mask --threads 1 --quiet
    dimde-eval --boxes tests/data/yolop_input1_boxes.json --run "$TMP/$name" | tee -a "$FIG/yolop_boxes.txt"
  done
fi

# speed on this machine (its own script, so another machine can be timed alone)
BUNDLE="$BUNDLE" SHARED="$SHARED" bash scripts/measure_speed.sh "$FIG"

rm -rf "$TMP/sample"
dimde-infer samples/udacity_solidWhiteRight_48f.mp4 --out "$TMP/sample" --save color,video --side-by-side --quiet
cp "$TMP/sample/color/000024.png" "$FIG/sample_preview.png"
cp "$TMP/sample/summary.json" "$FIG/sample_summary.json"
