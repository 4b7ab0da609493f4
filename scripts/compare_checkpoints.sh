#!/usr/bin/env bash
# Pick among training checkpoints: export each to a temporary bundle and print one row per checkpoint
# with Abs Rel (median scaling) on generator tune seeds (12000,12001: neither training seeds, 20000+, nor
# the seeds the README reports, 10000-10002), on the real LiDAR frames of ../shared/data (KITTI, DGP) and
# on the KITTI odometry stereo pair (SGBM pseudo ground truth, a held-out frame of another drive). The
# "bent" column: generator tune seeds 12100-12105 with curved roads and grade changes (dimde-synth --curve
# 0.0066 --grade 0.08, random cameras, shadows; mixed and targets5), the mean over the six sequences.
# The "16:9" column: the KITTI and DGP LiDAR frames centre-cropped to 16:9 (`dimde-eval --aspect 16:9`, the
# runtime's default fit), what a 16:9 camera sees of those scenes. The "cars" column: labelled cars of the
# real clips (Udacity, KITTI raw drive, YOLOP; the boxes in tests/data) that stand out in the depth the
# runtime writes (`dimde-eval --boxes`: the upper body within at most 1.25x its foot's depth and 1.25x
# nearer than what is above the box), out of those with a profile. The "cameras" column: generator tune
# streets of the varied layout seen by four cameras (scripts/render_camera_tune.sh, seeds 12200-12202),
# the runtime's default fit, the mean over the twelve sequences (the training camera's shape / the 16:9
# and 4:3 cameras).
#
#   scripts/compare_checkpoints.sh CKPT [CKPT...]      (PARITY_TOL: dimde-export --parity-tol, default 1e-4)
set -euo pipefail
if [ $# -lt 1 ]; then echo "usage: $0 CKPT [CKPT...]" >&2; exit 2; fi
SHARED="${SHARED:-../shared/data}"
TMP="$(mktemp -d)"; trap 'rm -rf "$TMP"' EXIT
HERE="$(cd "$(dirname "$0")" && pwd)"
absrel() {  # absrel JSON FORMAT: the model's all-pixel frame-mean Abs Rel (not the prior's row)
  python -c "import json,sys; m=json.load(open(sys.argv[1]))['results'][sys.argv[2]]['metrics']; print(f\"{m['scalings']['median']['all']['frame_mean']['abs_rel']:.3f}\")" "$1" "$2"
}
"$(dirname "$0")/render_bent_tune.sh" "$TMP/bent"
"$(dirname "$0")/render_camera_tune.sh" "$TMP/cams"
printf "| checkpoint | step | generator tune Abs Rel | bent | cameras | KITTI | DGP | 16:9 (KITTI / DGP) | stereo | cars |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n"
for ck in "$@"; do
  b="$TMP/bundle"; rm -rf "$b"
  dimde-export "$ck" --out "$b" --height 96 --width 320 --dynamic-size --force --parity-tol "${PARITY_TOL:-1e-4}" >/dev/null
  step="$(python -c "import torch,sys; print(torch.load(sys.argv[1], map_location='cpu', weights_only=True).get('step', '?'))" "$ck")"
  dimde-eval --bundle "$b" --seed 12000,12001 --frames 8 --size 640x192 --ablation --no-progress --json "$TMP/g.json" >/dev/null
  g="$(python -c "import json,sys; r=json.load(open(sys.argv[1]))['ablation']; rows=r['rows']; v=[rows[gr][s]['full']['abs_rel'] for gr in rows for s in rows[gr]]; print(f'{sum(v)/len(v):.3f}')" "$TMP/g.json")"
  bent=()
  for seq in "$TMP"/bent/*; do
    dimde-eval --bundle "$b" --data "$seq" --no-progress --json "$TMP/bent.json" >/dev/null
    bent+=("$(absrel "$TMP/bent.json" synthetic)")
  done
  bt="$(python -c "import sys; v=[float(x) for x in sys.argv[1:]]; print(f'{sum(v)/len(v):.3f}')" "${bent[@]}")"
  cams=()
  for seq in "$TMP"/cams/*; do
    dimde-eval --bundle "$b" --data "$seq" --no-progress --json "$TMP/cam.json" >/dev/null
    cams+=("$(basename "$seq"):$(absrel "$TMP/cam.json" synthetic)")
  done
  cm="$(python -c "
import sys
v = [(a.startswith('640x192_'), float(x)) for a, x in (s.rsplit(':', 1) for s in sys.argv[1:])]
mean = lambda xs: sum(xs) / len(xs)
print(f'{mean([x for _, x in v]):.3f} ({mean([x for own, x in v if own]):.3f} / {mean([x for own, x in v if not own]):.3f})')" "${cams[@]}")"
  k=-; d=-; s=-
  if [ -d "$SHARED/kitti_object" ]; then
    dimde-eval --bundle "$b" --data "$SHARED/kitti_object" --format kitti --no-progress --json "$TMP/k.json" >/dev/null
    k="$(absrel "$TMP/k.json" kitti)"
  fi
  if [ -d "$SHARED/tri_dgp" ]; then
    dimde-eval --bundle "$b" --data "$SHARED/tri_dgp" --format dgp --no-progress --json "$TMP/d.json" >/dev/null
    d="$(absrel "$TMP/d.json" dgp)"
  fi
  wide=()
  for fmt in kitti:kitti_object dgp:tri_dgp; do
    f="${fmt%%:*}"; dir="$SHARED/${fmt#*:}"
    [ -d "$dir" ] || { wide+=(-); continue; }
    dimde-eval --bundle "$b" --data "$dir" --format "$f" --aspect 16:9 --no-progress --json "$TMP/w.json" >/dev/null
    wide+=("$(absrel "$TMP/w.json" "$f")")
  done
  if [ -d "$SHARED/real_video/kitti_odom_06_pyslam" ]; then
    dimde-eval --bundle "$b" --data "$SHARED/real_video/kitti_odom_06_pyslam" --format stereo --no-progress \
      --json "$TMP/s.json" >/dev/null
    s="$(absrel "$TMP/s.json" stereo)"
  fi
  cars=(0 0)
  for clip in "udacity_carnd_lanelines/solidWhiteRight.mp4|udacity_solidWhiteRight_boxes.json|" \
              "real_video/kitti_raw_2011_09_26_sfnd/image_02/data|kitti_raw_sfnd_boxes.json|--intrinsics 721.5377,721.5377,609.5593,172.854" \
              "yolop/input1.gif|yolop_input1_boxes.json|"; do
    IFS='|' read -r src labels extra <<< "$clip"
    [ -e "$SHARED/$src" ] || continue
    rm -rf "$TMP/run"
    # shellcheck disable=SC2086  # the clip's extra flags, split on purpose
    dimde-infer "$SHARED/$src" --bundle "$b" --out "$TMP/run" $extra --save mask --threads 1 --quiet
    dimde-eval --boxes "$HERE/../tests/data/$labels" --run "$TMP/run" --json "$TMP/box.json" >/dev/null
    counts="$(python -c "import json,sys; r=json.load(open(sys.argv[1]))['boxes']; print(r['stand_out'], r['depth_boxes'])" "$TMP/box.json")"
    read -r a n <<< "$counts"
    cars=($((cars[0] + a)) $((cars[1] + n)))
  done
  c=-
  [ "${cars[1]}" -gt 0 ] && c="${cars[0]} / ${cars[1]}"
  printf "| %s | %s | %s | %s | %s | %s | %s | %s | %s | %s |\n" "$ck" "$step" "$g" "$bt" "$cm" "$k" "$d" "${wide[0]} / ${wide[1]}" "$s" "$c"
done
