#!/usr/bin/env bash
# Recipe for the shipped default model, in two runs (both seeded, both resumable):
#   A "prior": the static net, the IEBins head (T = 5, as the runtime runs it) and the dynamic net learn
#     depth from the generator's exact ground truth (scale-invariant log loss), on N_SEQ sequences with
#     randomised cameras (scripts/render_training_set.sh);
#   B "mixed": from A's weights, the self-supervised losses (photometric, smoothness, dynamic, DSA scale,
#     IEBins) on generator and real video together (half of each batch real), plus the supervised terms
#     on the generator items; a weights-only snapshot every 200 steps;
#   then the average of B's snapshots from step SNAP_FROM to the end (SWA);
#   C "mixed2": from that average, the same mixed recipe with the trainer's faster settings (pose net at
#     half size, photometric term at full resolution only; 1.5-1.75x the step rate) and a new seed;
#   D "mixed3": from C's average, the same again with a new seed (each continued round + average lowered
#     the real LiDAR error: docs/figures/snapshots.md), then its average;
#   E "mixed4": from D's average, the same at a lower learning rate (3e-5) and a new seed, then its average;
#   F "stream5": from E's average, the same low-lr recipe with a new seed and the generator half of every
#     batch streamed (models/stream.py: a fresh sequence with ground shadows for each generator item, no
#     pre-rendered sequence; the real clips as before; the shipped run started from the float16
#     weights-only copy of E's average that was models/weights/dimde-default-cpu.pt then);
#   G "stream6": from F's average, the same streamed low-lr recipe with a new seed and the camera
#     exposure augmentation (half the items: a gain in [1/2, 2] clipped at white, then a gamma in
#     [1/1.5, 1.5], on the nets' inputs only; the shipped run started from the float16 weights-only copy
#     of F's average);
#   H "stream7": from G's last snapshot (step STEPS_G), the same with every streamed street bent (a
#     curvature in -0.0066..0.0066 1/m, dimde-synth --curve) and a new seed (the shipped run started from
#     the float16 weights-only copy of G's last snapshot, then the shipped model); then the average of H's
#     snapshots from SNAP_FROM_H on (docs/figures/snapshots.md, run R);
#   I "object8": from H's average, the same with SSIM on luma and a moving object's pixels weighted 8x in the
#     static and IEBins SILog (LossConfig.sup_object_weight; run W's recipe and seed with that weight),
#     then the average of its snapshots from SNAP_FROM_I on: the shipped weights (docs/figures/snapshots.md,
#     run Z).
#
#   scripts/train_default.sh [WORK_DIR]
#
# Environment: STEPS_A (2400), STEPS_B (1600), STEPS_C (2200), STEPS_D (1800), STEPS_E (1400), STEPS_F (1273), STEPS_G (2400),
# STEPS_H (1941), STEPS_I (1000), SNAP_FROM (600), SNAP_FROM_E (200), SNAP_FROM_F (200), SNAP_FROM_H (200),
# SNAP_FROM_I (200), N_SEQ (480), THREADS (2),
# SHARED (../shared/data), SEED (42), DEVICE (cpu). Real video used in B (when present): the KITTI raw drive in
# $SHARED/real_video (CC BY-NC-SA 3.0: non-commercial) and the Udacity dash-cam clip (MIT).
set -euo pipefail
WORK="${1:-work_data/default_model}"
STEPS_A="${STEPS_A:-2400}"; STEPS_B="${STEPS_B:-1600}"; STEPS_C="${STEPS_C:-2200}"; STEPS_D="${STEPS_D:-1800}"; STEPS_E="${STEPS_E:-1400}"; STEPS_F="${STEPS_F:-1273}"; STEPS_G="${STEPS_G:-2400}"; STEPS_H="${STEPS_H:-1941}"; STEPS_I="${STEPS_I:-1000}"; SNAP_FROM_H="${SNAP_FROM_H:-200}"; SNAP_FROM_I="${SNAP_FROM_I:-200}"; SNAP_FROM_E="${SNAP_FROM_E:-200}"; SNAP_FROM_F="${SNAP_FROM_F:-200}"; SNAP_FROM="${SNAP_FROM:-600}"; N_SEQ="${N_SEQ:-480}"; THREADS="${THREADS:-2}"
SHARED="${SHARED:-../shared/data}"; SEED="${SEED:-42}"; DEVICE="${DEVICE:-cpu}"
here="$(cd "$(dirname "$0")" && pwd)"
mkdir -p "$WORK"
N_SEQ="$N_SEQ" "$here/render_training_set.sh" "$WORK/sequences" >/dev/null
synth=()
for d in "$WORK"/sequences/*/; do synth+=(--data "${d%/}"); done
real=()
for r in "$SHARED/real_video/kitti_raw_2011_09_26_sfnd" "$SHARED/udacity_carnd_lanelines/solidWhiteRight.mp4"; do
  [ -e "$r" ] && real+=(--data "$r")
done

# the rounds A to H scored SSIM per colour channel (loss.ssim_grey false, pinned: the trainer's default
# is SSIM on luma since); round I trains with SSIM on luma, as run W did (docs/figures/snapshots.md)
# every round trained the paper's per-pixel L_scale with the contact samples as they are
# (loss.scale_keeps_shape and loss.scale_align.foot_horizon false, pinned: the trainer's default keeps each
# object's shape since; the foot horizon is an option, off by default)
# the runs made their training motion masks with the pose of the time (every point of a 16-px grid,
# before MotionConfig's corner-only default): pinned, so a rerun trains on the same masks
OLD_MOTION='"motion": {"grid_step": 16, "corner_texture": 0.0},'
cat > "$WORK/config_a.json" <<JSON
{"train": {$OLD_MOTION "seed": $SEED, "batch_size": 8, "lr": 3e-4, "lr_decay_epochs": 3, "prior_steps": $STEPS_A,
           "iebins_steps": 5, "num_workers": 1, "ckpt_every": 100, "log_every": 10, "pose_scale": 1.0,
           "augment": {"blur_prob": 0.3, "noise_prob": 0.3},
           "loss": {"sky_depth": 80.0, "photo_scales": 4, "ssim_grey": false, "scale_keeps_shape": false,
                    "scale_align": {"foot_horizon": false}}}}
JSON
mixed_config() {  # mixed_config FILE SEED POSE_SCALE PHOTO_SCALES [LR] [STREAM_JSON] [AUGMENT_JSON] [LOSS_JSON]: the mixed
                  # recipe (B to I); LOSS_JSON replaces the pinned '"ssim_grey": false' loss entry
  cat > "$1" <<JSON
{"train": {$OLD_MOTION "seed": $2, "batch_size": 8, "lr": ${5:-1e-4}, "prior_steps": 0, "supervised_weight": 0.5,
           "real_fraction": 0.5, "iebins_steps": 5, "iebins_photo_stages": 1, "num_workers": 1,
           "ckpt_every": 50, "snapshot_every": 200, "log_every": 10, "pose_scale": $3,
           "augment": {"blur_prob": 0.3, "noise_prob": 0.3${7:+, $7}}, "loss": {"sky_depth": 80.0, "photo_scales": $4, "scale_keeps_shape": false, "scale_align": {"foot_horizon": false}, ${8:-\"ssim_grey\": false}}${6:+, $6}}}
JSON
}
mixed_config "$WORK/config_b.json" $((SEED + 1)) 1.0 4      # the paper's pose size and loss scales
mixed_config "$WORK/config_c.json" $((SEED + 2)) 0.5 1      # the faster trainer settings
mixed_config "$WORK/config_d.json" $((SEED + 3)) 0.5 1
mixed_config "$WORK/config_e.json" $((SEED + 4)) 0.5 1 3e-5
mixed_config "$WORK/config_f.json" $((SEED + 5)) 0.5 1 3e-5 \
  '"stream": {"slots": 4800, "synth": {"frames": 12, "shadows": true}}'
# seeds 48-51 went to rounds that were not shipped (docs/figures/snapshots.md)
mixed_config "$WORK/config_g.json" $((SEED + 10)) 0.5 1 3e-5 \
  '"stream": {"slots": 4800, "synth": {"frames": 12, "shadows": true}}' \
  '"exposure_prob": 0.5, "max_exposure": 2.0, "max_gamma": 1.5'
# seeds 53 and 54 went to rounds that were not shipped (P, Q), 56 to the graded run S
mixed_config "$WORK/config_h.json" $((SEED + 13)) 0.5 1 3e-5 \
  '"stream": {"slots": 4800, "synth": {"frames": 12, "shadows": true, "curve": 0.0066}}' \
  '"exposure_prob": 0.5, "max_exposure": 2.0, "max_gamma": 1.5'
# seed 60 is run W's (the same recipe with every pixel weighted alike, not shipped)
mixed_config "$WORK/config_i.json" $((SEED + 18)) 0.5 1 3e-5 \
  '"stream": {"slots": 4800, "synth": {"frames": 12, "shadows": true, "curve": 0.0066}}' \
  '"exposure_prob": 0.5, "max_exposure": 2.0, "max_gamma": 1.5' '"ssim_grey": true, "sup_object_weight": 8.0'

run() {  # run NAME CONFIG STEPS [extra args]
  local name="$1" cfg="$2" steps="$3"; shift 3
  local args=(--out "$WORK/$name" --config "$cfg" --steps "$steps" --device "$DEVICE" --threads "$THREADS" --quiet)
  local resuming=0 skip=0 a
  if [ -f "$WORK/$name/ckpt_last.pt" ]; then args+=(--resume); resuming=1; fi
  for a in "$@"; do          # a resumed run keeps its own weights: drop --init PATH
    if [ "$skip" -eq 1 ]; then skip=0; continue; fi
    if [ "$resuming" -eq 1 ] && [ "$a" = "--init" ]; then skip=1; continue; fi
    args+=("$a")
  done
  dimde-train "${RUN_SYNTH[@]}" "${real[@]}" "${args[@]}"
}
RUN_SYNTH=("${synth[@]}")   # the pre-rendered sequences a run trains on (none for F: it streams)
# EXTRA_A / EXTRA_B: more dimde-train options per run (scripts/train_gpu.sh passes --minutes)
if [ "$STEPS_A" -gt 0 ]; then
  run prior "$WORK/config_a.json" "$STEPS_A" ${EXTRA_A:-}
fi
if [ "$STEPS_B" -gt 0 ]; then
  run mixed "$WORK/config_b.json" "$STEPS_B" --init "$WORK/prior/ckpt_last.pt" ${EXTRA_B:-}
fi
average() {  # average RUN OUT [FROM]: the SWA of RUN's snapshots from FROM (SNAP_FROM) on (at least two)
  local snaps=() f n from="${3:-$SNAP_FROM}"
  for f in "$WORK/$1"/snap_*.pt; do
    [ -e "$f" ] || continue
    n="$(basename "$f" .pt)"; n="$((10#${n#snap_}))"
    [ "$n" -ge "$from" ] && snaps+=("$f")
  done
  if [ "${#snaps[@]}" -ge 2 ]; then
    python -m dimde_models.checkpoint --average "${snaps[@]}" "$2"
  fi
}
average mixed "$WORK/averaged.pt"
if [ "$STEPS_C" -gt 0 ] && [ -f "$WORK/averaged.pt" ]; then
  run mixed2 "$WORK/config_c.json" "$STEPS_C" --init "$WORK/averaged.pt" ${EXTRA_C:-}
  average mixed2 "$WORK/averaged2.pt"
fi
if [ "$STEPS_D" -gt 0 ] && [ -f "$WORK/averaged2.pt" ]; then
  run mixed3 "$WORK/config_d.json" "$STEPS_D" --init "$WORK/averaged2.pt" ${EXTRA_D:-}
  average mixed3 "$WORK/averaged3.pt"
fi
if [ "$STEPS_E" -gt 0 ] && [ -f "$WORK/averaged3.pt" ]; then
  run mixed4 "$WORK/config_e.json" "$STEPS_E" --init "$WORK/averaged3.pt" ${EXTRA_E:-}
  average mixed4 "$WORK/averaged4.pt" "$SNAP_FROM_E"
fi
if [ "$STEPS_F" -gt 0 ] && [ -f "$WORK/averaged4.pt" ]; then
  RUN_SYNTH=()
  run stream5 "$WORK/config_f.json" "$STEPS_F" --init "$WORK/averaged4.pt" ${EXTRA_F:-}
  average stream5 "$WORK/averaged5.pt" "$SNAP_FROM_F"
fi
if [ "$STEPS_G" -gt 0 ] && [ -f "$WORK/averaged5.pt" ]; then
  RUN_SYNTH=()
  run stream6 "$WORK/config_g.json" "$STEPS_G" --init "$WORK/averaged5.pt" ${EXTRA_G:-}
fi
G_LAST="$WORK/stream6/snap_$(printf %06d "$STEPS_G").pt"
if [ "$STEPS_H" -gt 0 ] && [ -f "$G_LAST" ]; then
  RUN_SYNTH=()
  run stream7 "$WORK/config_h.json" "$STEPS_H" --init "$G_LAST" ${EXTRA_H:-}
  average stream7 "$WORK/averaged7.pt" "$SNAP_FROM_H"
fi
if [ "$STEPS_I" -gt 0 ] && [ -f "$WORK/averaged7.pt" ]; then
  RUN_SYNTH=()
  run object8 "$WORK/config_i.json" "$STEPS_I" --init "$WORK/averaged7.pt" ${EXTRA_I:-}
  average object8 "$WORK/averaged8.pt" "$SNAP_FROM_I"
fi
for f in "$WORK/averaged8.pt" "$WORK/averaged7.pt" "$G_LAST" "$WORK/averaged5.pt" "$WORK/averaged4.pt" "$WORK/averaged3.pt" "$WORK/averaged2.pt" "$WORK/averaged.pt"; do
  if [ -f "$f" ]; then echo "weights to ship: $f (export with dimde-export)"; break; fi
done
echo "checkpoints: $WORK/prior/ckpt_last.pt, $WORK/mixed/ckpt_last.pt, $WORK/mixed2/ckpt_last.pt, $WORK/mixed3/ckpt_last.pt, $WORK/mixed4/ckpt_last.pt, $WORK/stream5/ckpt_last.pt, $WORK/stream6/ckpt_last.pt, $WORK/stream7/ckpt_last.pt, $WORK/object8/ckpt_last.pt"
