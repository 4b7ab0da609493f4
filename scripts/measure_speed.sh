#!/usr/bin/env bash
# Speed on this machine (scripts/measure_default.sh runs it after the accuracy figures; run it alone to
# time another machine without re-measuring accuracy):
#   dimde-bench at the net sizes (320x96, 640x192) on the bundle's graphs;
#   dimde-infer on the Udacity clip upscaled to 1280x720 and 1920x1080 with --save color,video (the
#   whole pipeline: decode, nets, masks, finish, writer), and 720p with two other mask settings;
#   dimde-bench --train for the recipe phases, one process and data-parallel.
# The CPU it ran on is written first (speed_machine.txt): the figures hold for that CPU only.
#
#   scripts/measure_speed.sh [FIG_DIR]      (BUNDLE, SHARED, TMPDIR from the environment)
set -euo pipefail
FIG="${1:-docs/figures}"
SHARED="${SHARED:-../shared/data}"
BUNDLE="${BUNDLE:-dimde_infer/default_bundle}"
TMP="${TMPDIR:-/tmp}/dimde_measure"
UDACITY="$SHARED/udacity_carnd_lanelines/solidWhiteRight.mp4"
if [ ! -e "$UDACITY" ]; then echo "$0: needs the Udacity clip ($UDACITY); set SHARED" >&2; exit 2; fi
mkdir -p "$FIG" "$TMP"
python - <<'PY' | tee "$FIG/speed_machine.txt"
import os, platform, re
model = ""
try:
    model = next((m.group(1).strip() for m in map(re.compile(r"model name\s*:\s*(.*)").match,
                                                   open("/proc/cpuinfo")) if m), "")
except OSError:
    pass
print(f"CPU: {model or platform.processor() or platform.machine()}; {os.cpu_count()} logical cores visible; "
      f"{platform.system()} {platform.release()}")
PY

# the net sizes, a 1280x720 clip with colour previews and the preview video
dimde-bench --bundle "$BUNDLE" --frames 40 --warmup 5 --threads 1 --no-pytorch --markdown \
  --json "$FIG/bench.json" --no-progress | tee "$FIG/bench.md"
dimde-bench --bundle "$BUNDLE" --size 640x192 --frames 40 --warmup 5 --threads 1 --no-pytorch --markdown \
  --json "$FIG/bench_640x192.json" --no-progress | tee "$FIG/bench_640x192.md"
upscale() {  # upscale OUT W H: the Udacity clip's first 120 frames resized to W x H (mp4v)
python - "$UDACITY" "$1" "$2" "$3" <<'PY'
import sys, cv2
cap = cv2.VideoCapture(sys.argv[1]); fps = cap.get(cv2.CAP_PROP_FPS) or 25.0
size = (int(sys.argv[3]), int(sys.argv[4]))
out = cv2.VideoWriter(sys.argv[2], cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
n = 0
while n < 120:
    ok, f = cap.read()
    if not ok:
        break
    out.write(cv2.resize(f, size, interpolation=cv2.INTER_LINEAR)); n += 1
out.release(); print("wrote", n, "frames at %dx%d" % size)
PY
}
upscale "$TMP/clip720.mp4" 1280 720
rm -rf "$TMP/out720"
dimde-infer "$TMP/clip720.mp4" --bundle "$BUNDLE" --out "$TMP/out720" --save color,video --quiet
python -c "import json; s=json.load(open('$TMP/out720/summary.json')); print('1280x720 --save color,video:', s['fps'], 'frames/s;', 'write p50', s['latency_ms']['write']['p50'], 'ms; K', s['intrinsics']['K'][0][0], s['intrinsics']['K'][1][1])" | tee "$FIG/speed_720p.txt"
# the same with the masks of three versions ago (the last pair of frames, no colour trim, no growth)
rm -rf "$TMP/out720g1"
dimde-infer "$TMP/clip720.mp4" --bundle "$BUNDLE" --out "$TMP/out720g1" --save color,video --mask-gap 1 --no-trim --no-grow --quiet
python -c "import json; s=json.load(open('$TMP/out720g1/summary.json')); l=s['latency_ms']; print('1280x720 --save color,video --mask-gap 1 --no-trim --no-grow:', s['fps'], 'frames/s;', 'flow p50', l['flow']['p50'], 'ms; upsample p50', l['upsample']['p50'], 'ms')" | tee -a "$FIG/speed_720p.txt"
# the same with the depth-aware masks (the mask test waits for the static net, more objects to composite)
rm -rf "$TMP/out720md"
dimde-infer "$TMP/clip720.mp4" --bundle "$BUNDLE" --out "$TMP/out720md" --save color,video --motion-depth --quiet
python -c "import json; s=json.load(open('$TMP/out720md/summary.json')); l=s['latency_ms']; print('1280x720 --save color,video --motion-depth:', s['fps'], 'frames/s;', 'mask p50', l['mask']['p50'], 'ms; upsample p50', l['upsample']['p50'], 'ms')" | tee -a "$FIG/speed_720p.txt"
# the same with the squash (the default fit before the capped focal fit: the bundle's 320x96 whatever the camera)
rm -rf "$TMP/out720squash"
dimde-infer "$TMP/clip720.mp4" --bundle "$BUNDLE" --out "$TMP/out720squash" --save color,video --fit squash --quiet
python -c "import json; s=json.load(open('$TMP/out720squash/summary.json')); l=s['latency_ms']; print('1280x720 --save color,video --fit squash:', s['fps'], 'frames/s; net', s['engine']['net_size'], '; static p50', l['static']['p50'], 'ms')" | tee -a "$FIG/speed_720p.txt"
# 1920x1080 (the issue names it beside 720p; no target there)
upscale "$TMP/clip1080.mp4" 1920 1080
rm -rf "$TMP/out1080"
dimde-infer "$TMP/clip1080.mp4" --bundle "$BUNDLE" --out "$TMP/out1080" --save color,video --quiet
python -c "import json; s=json.load(open('$TMP/out1080/summary.json')); l=s['latency_ms']; print('1920x1080 --save color,video:', s['fps'], 'frames/s;', 'write p50', l['write']['p50'], 'ms; decode p50', l.get('decode', {}).get('p50'), 'ms')" | tee "$FIG/speed_1080p.txt"
dimde-bench --train --phase prior --steps 8 --json "$FIG/train_bench_prior.json" | tee "$FIG/train_bench.txt"
dimde-bench --train --phase mixed --steps 6 --json "$FIG/train_bench_mixed.json" | tee -a "$FIG/train_bench.txt"
# the same steps data-parallel, two processes of one thread each (dimde-train --nproc 2 --threads 1), right
# after a 2-thread mixed step for comparison
{ dimde-bench --train --phase mixed --steps 6
  dimde-bench --train --phase mixed --steps 6 --nproc 2 --threads 1 --json "$FIG/train_bench_mixed_nproc2.json"
  dimde-bench --train --phase prior --steps 8 --nproc 2 --threads 1 --json "$FIG/train_bench_prior_nproc2.json"
} | tee "$FIG/train_bench_nproc2.txt"
# the mixed step without and with streamed generator items, back to back (the stream's triplets are
# rendered in the step's data part: no worker process, so its whole cost shows)
{ dimde-bench --train --phase mixed --steps 6
  dimde-bench --train --phase mixed --steps 6 --stream-synth 3000 --json "$FIG/train_bench_stream.json"
} | tee "$FIG/train_bench_stream.txt"

