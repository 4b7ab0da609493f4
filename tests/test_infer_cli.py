"""`dimde-infer` end to end: output contract, summary, every user error, resume, broken streams, Ctrl-C."""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from dimde_cli.infer import main
from dimde_infer import DepthEngine, EngineConfig, InferOptions, run_video
from dimde_infer.ground import GroundConfig

from conftest import assert_one_line_error, proc_result

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"


def _cli(*args: Any) -> Any:
    """Run dimde-infer in-process; returns click's Result (exit_code, stdout, stderr)."""
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def _temp_leftovers(folder: Path) -> list[str]:
    """Temp files of atomic writes (hidden .NAME.xxx.tmp*) left anywhere under folder."""
    return [str(p) for p in folder.rglob(".*") if ".tmp" in p.name]


def _jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_end_to_end_on_generator_video(tiny_bundle: Path, synth_seq: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    res = _cli(synth_seq / "video.mp4", "--out", out, "--bundle", tiny_bundle, "--threads", "1",
               "--save", "npy,color,video,mask,ply", "--side-by-side")
    assert res.exit_code == 0, res.stderr
    lines = res.stderr.strip().splitlines()
    assert lines[0].startswith("wrote 6 frames to") and len(lines) == 2
    assert ", net 192x64 (the bundle's fixed size), provider" in lines[0]   # what the net saw, for every fit
    assert lines[1].startswith("intrinsics assumed: square pixels, horizontal field of view 70 degrees")
    gt = np.load(synth_seq / "gt.npz")
    n, h, w = gt["depth"].shape
    pngs = sorted((out / "depth").glob("*.png"))
    assert [p.name for p in pngs] == [f"{k:06d}.png" for k in range(n)]
    for k, p in enumerate(pngs):
        png = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        assert png.dtype == np.uint16 and png.shape == (h, w)
        depth = np.load(out / "npy" / f"{k:06d}.npy")
        assert depth.shape == (h, w) and depth.dtype == np.float32
        assert np.array_equal(png, np.clip(np.rint(depth * 256), 0, 65535).astype(np.uint16))
        colour = cv2.imread(str(out / "color" / f"{k:06d}.png"))
        assert colour.shape == (h, 2 * w, 3)
        assert cv2.imread(str(out / "mask" / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED).shape == (h, w)
        head = (out / "ply" / f"{k:06d}.ply").read_bytes()[:200]
        assert head.startswith(b"ply\nformat binary_little_endian 1.0\n") and f"element vertex {h * w}".encode() in head
    cap = cv2.VideoCapture(str(out / "preview.mp4"))
    assert cap.get(cv2.CAP_PROP_FRAME_COUNT) == n and int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == 2 * w
    cap.release()

    lines = _jsonl(out / "frames.jsonl")
    assert [r["index"] for r in lines] == list(range(n))
    for r in lines:
        assert {"time_s", "objects", "beta", "mean_sigma", "ms", "flags"} <= set(r)
        assert {"preprocess", "static", "iebins_5", "upsample", "total", "write", "end_to_end"} <= set(r["ms"])
        assert len(r["beta"]) == len(r["objects"]) and r["mean_sigma"] > 0
    assert lines[1]["time_s"] == pytest.approx(0.1, abs=1e-3)  # the generator writes 10 fps

    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "complete" and s["frames"]["written"] == n and s["frames"]["skipped_complete"] == 0
    assert s["input"]["width"] == w and s["input"]["height"] == h and s["input"]["kind"] == "video"
    manifest = (tiny_bundle / "manifest.json").read_bytes()
    assert s["bundle"]["manifest_sha256"] == hashlib.sha256(manifest).hexdigest()
    assert s["provider"]["static_net"] == "CPUExecutionProvider" and s["fps"] > 0
    for stage in ("static", "total", "end_to_end"):
        lat = s["latency_ms"][stage]
        assert lat["n"] == n and 0 < lat["p50"] <= lat["p90"] <= lat["p99"] <= lat["max"] * 1.0001
    assert s["intrinsics"]["source"].startswith("assumed: square pixels, horizontal field of view 70 degrees")
    K = s["intrinsics"]["K"]
    assert K[0][0] == K[1][1] == pytest.approx(0.5 * w / np.tan(np.radians(35.0)))   # fx = fy
    assert s["engine"]["fit"] == "focal" and s["engine"]["net_size"][0] % 32 == 0
    measured = [r["depth_flow_error"] for r in lines if "depth_flow_error" in r]
    df = s["depth_flow"]      # how well the (random) depth explained the flow: measured, never gated
    assert df["frames_measured"] == len(measured) and df["depth_aware_frames"] == 0
    assert measured and df["median_error"] == pytest.approx(float(np.median(measured)), abs=1e-6)
    assert _temp_leftovers(out) == []


def test_intrinsics_option_and_json(tiny_bundle: Path, synth_seq: Path, tmp_path: Path) -> None:
    res = _cli(synth_seq / "frames", "--out", tmp_path / "a", "--bundle", tiny_bundle, "--max-frames", "2",
               "--intrinsics", "100,110,99.5,29.5", "--quiet")
    assert res.exit_code == 0 and res.stderr == ""
    s = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert s["intrinsics"]["K"] == [[100.0, 0.0, 99.5], [0.0, 110.0, 29.5], [0.0, 0.0, 1.0]]
    assert s["frames"]["written"] == 2 and s["input"]["kind"] == "folder"
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"width": 200, "height": 60, "intrinsic_matrix": [90, 0, 0, 0, 91, 0, 100, 30, 1]}))
    res = _cli(synth_seq / "frames", "--out", tmp_path / "b", "--bundle", tiny_bundle, "--max-frames", "1",
               "--intrinsics", cam, "--quiet")
    assert res.exit_code == 0
    k = json.loads((tmp_path / "b" / "summary.json").read_text())["intrinsics"]
    assert k["K"][0] == [90.0, 0.0, 100.0] and k["K"][1] == [0.0, 91.0, 30.0] and "cam.json" in k["source"]
    # calibrated at twice the size: rescaled (f x 0.5, c -> (c + 0.5) 0.5 - 0.5), and said so
    cam.write_text(json.dumps({"width": 400, "height": 120, "fx": 180, "fy": 182, "cx": 199.5, "cy": 59.5}))
    res = _cli(synth_seq / "frames", "--out", tmp_path / "c", "--bundle", tiny_bundle, "--max-frames", "1",
               "--intrinsics", cam, "--quiet")
    assert res.exit_code == 0
    k = json.loads((tmp_path / "c" / "summary.json").read_text())["intrinsics"]
    assert k["K"][0] == [90.0, 0.0, 99.5] and k["K"][1] == [0.0, 91.0, 29.5] and "scaled from 400x120" in k["source"]


def test_intrinsics_from_a_kitti_calib_cam_to_cam_file(tiny_bundle: Path, synth_seq: Path, tmp_path: Path) -> None:
    """KITTI raw's calib_cam_to_cam.txt: P_rect_02 for the S_rect_02 image (here twice the video's size,
    so rescaled); one without P_rect_02 is a one-line error."""
    calib = tmp_path / "calib_cam_to_cam.txt"
    calib.write_text("calib_time: 09-Jan-2012 13:57:47\nS_rect_02: 4.000000e+02 1.200000e+02\n"
                     "P_rect_02: 1.8e+02 0.0e+00 1.995e+02 4.4e+01 0.0e+00 1.82e+02 5.95e+01 2.1e-01 "
                     "0.0e+00 0.0e+00 1.0e+00 2.7e-03\n")
    res = _cli(synth_seq / "frames", "--out", tmp_path / "a", "--bundle", tiny_bundle, "--max-frames", "1",
               "--intrinsics", calib, "--quiet")
    assert res.exit_code == 0, res.stderr
    k = json.loads((tmp_path / "a" / "summary.json").read_text())["intrinsics"]
    assert k["K"][0] == [90.0, 0.0, 99.5] and k["K"][1] == [0.0, 91.0, 29.5]
    assert "P_rect_02" in k["source"] and "scaled from 400x120" in k["source"]
    calib.write_text("S_rect_02: 4.0e+02 1.2e+02\n")
    assert_one_line_error(_cli(synth_seq / "frames", "--out", tmp_path / "b", "--bundle", tiny_bundle,
                               "--intrinsics", calib), "no P_rect_02 line")


def test_intrinsics_for_another_aspect_ratio_are_refused(tiny_bundle: Path, synth_seq: Path, tmp_path: Path) -> None:
    """A JSON calibrated for a 640x480 image on a 200x60 video (a crop or another camera): one line, exit 2."""
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"width": 640, "height": 480, "fx": 500, "fy": 500, "cx": 100, "cy": 30}))
    out = tmp_path / "out"
    res = _cli(synth_seq / "frames", "--out", out, "--bundle", tiny_bundle, "--intrinsics", cam)
    assert_one_line_error(res, "calibrated for a 640x480 image, the video is 200x60")
    assert not out.exists()
    for size in ({"width": 640}, {"width": True, "height": 60}, {"width": 200.5, "height": 60}):
        cam.write_text(json.dumps({**size, "fx": 500, "fy": 500, "cx": 100, "cy": 30}))
        assert_one_line_error(_cli(synth_seq / "frames", "--out", out, "--bundle", tiny_bundle, "--intrinsics", cam),
                              "must both be positive whole pixel counts")
    # a decoder's padding (200x60 calibrated, 200x64 decoded) is not a resize: refused, not rescaled
    from dimde_infer.camera import UserIntrinsics, for_image
    from dimde_infer.errors import InputError
    with pytest.raises(InputError, match="another aspect ratio"):
        for_image(UserIntrinsics((90.0, 91.0, 100.0, 30.0), "file c.json", (200, 60)), (64, 200))
    k, where = for_image(UserIntrinsics((720.0, 720.0, 620.5, 187.0), "file c.json", (1242, 375)), (188, 621))
    assert "scaled from 1242x375" in where and k[0, 0] == pytest.approx(360.0) and k[1, 1] == pytest.approx(360.96)
    k, where = for_image(UserIntrinsics((90.0, 91.0, 100.0, 30.0), "file c.json", (200, 60)), (60, 200))
    assert where == "file c.json" and k[0, 0] == 90.0 and k[1, 2] == 30.0           # its own size: as given
    cam.write_text(json.dumps({"width": None, "height": None, "fx": 90, "fy": 91, "cx": 100, "cy": 30}))
    assert _cli(synth_seq / "frames", "--out", tmp_path / "n", "--bundle", tiny_bundle, "--max-frames", "1",
                "--intrinsics", cam, "--quiet").exit_code == 0                         # null: no size stated


@pytest.mark.parametrize("flags,check", [
    (["--no-dsa"], lambda e: e["use_dsa"] is False),
    (["--no-dynamic"], lambda e: e["use_dynamic"] is False),
    (["--iterations", "0"], lambda e: e["iterations"] == 0),
    (["--no-temporal", "--stride", "2"], lambda e: e["temporal"]["enabled"] is False),
    (["--stride", "2"], lambda e: e["temporal"]["enabled"] is True and e["temporal"]["frames"] == 3),
])
def test_engine_switches_run(tiny_bundle: Path, synth_seq: Path, tmp_path: Path, flags: list, check: Any) -> None:
    res = _cli(synth_seq / "video.mp4", "--out", tmp_path / "o", "--bundle", tiny_bundle, "--quiet", *flags)
    assert res.exit_code == 0, res.stderr
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert check(s["engine"])
    expected = [0, 2, 4] if "--stride" in flags else list(range(6))
    assert [p.name for p in sorted((tmp_path / "o" / "depth").iterdir())] == [f"{k:06d}.png" for k in expected]
    if "--iterations" in flags:
        assert all(r["mean_sigma"] is None and "iebins_1" not in r["ms"] for r in _jsonl(tmp_path / "o" / "frames.jsonl"))


def _bad_input(tmp_path: Path, case: str, synth_seq: Path) -> Path:
    """Create the input for one bad-input case."""
    if case == "missing":
        return tmp_path / "nope.mp4"
    if case == "text_as_mp4":
        p = tmp_path / "clip.mp4"
        p.write_text("hello\n" * 50)
        return p
    if case == "no_frames":
        p = tmp_path / "empty.avi"
        cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48)).release()
        return p
    if case == "empty_folder":
        p = tmp_path / "empty"
        p.mkdir()
        return p
    p = tmp_path / "mixed"
    p.mkdir()
    shutil.copy(synth_seq / "frames" / "000000.png", p / "000000.png")
    cv2.imwrite(str(p / "000001.png"), np.zeros((61, 200, 3), np.uint8))
    return p


@pytest.mark.parametrize("case,needle", [("missing", "no such file"), ("text_as_mp4", "not a video"),
                                         ("no_frames", "no decodable frames"), ("empty_folder", "no images"),
                                         ("mixed", "mixed image sizes")])
def test_bad_inputs(tiny_bundle: Path, synth_seq: Path, tmp_path: Path, case: str, needle: str) -> None:
    out = tmp_path / "out"
    res = _cli(_bad_input(tmp_path, case, synth_seq), "--out", out, "--bundle", tiny_bundle)
    assert_one_line_error(res, needle)
    assert not out.exists()          # nothing written for an input that cannot be read


def test_bad_output_paths(tiny_bundle: Path, synth_seq: Path, tmp_path: Path) -> None:
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    assert_one_line_error(_cli(synth_seq / "video.mp4", "--out", a_file, "--bundle", tiny_bundle), "is a file")
    assert_one_line_error(_cli(synth_seq / "video.mp4", "--out", a_file / "sub", "--bundle", tiny_bundle),
                           "not writable")
    assert a_file.read_text() == "x"
    if os.geteuid() != 0:            # root ignores permission bits
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        assert_one_line_error(_cli(synth_seq / "video.mp4", "--out", ro / "x", "--bundle", tiny_bundle),
                               "not writable")


def test_missing_and_tampered_bundle(tiny_bundle: Path, synth_seq: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert_one_line_error(_cli(synth_seq / "video.mp4", "--out", out, "--bundle", tmp_path / "nobundle"),
                           "nobundle")
    bad = tmp_path / "tampered"
    shutil.copytree(tiny_bundle, bad)
    blob = bytearray((bad / "iebins_step.onnx").read_bytes())
    blob[-10] ^= 0xFF
    (bad / "iebins_step.onnx").write_bytes(bytes(blob))
    assert_one_line_error(_cli(synth_seq / "video.mp4", "--out", out, "--bundle", bad), "iebins_step.onnx", "sha256")
    assert not out.exists()


@pytest.mark.parametrize("args,needle", [
    (["--iterations", "9"], "iterations must be in 0..8"),
    (["--save", "npy,gif"], "unknown --save kind(s) gif"),
    (["--intrinsics", "1,2,3"], "expected 4 numbers"),
    (["--intrinsics", "-1,2,3,4"], "fx, fy must be positive"),
    (["--intrinsics", "missing.json"], "does not exist"),
    (["--intrinsics", "calib_cam_to_cam.txt"], "does not exist"),
    (["--intrinsics", "100,100,50,30", "--fov", "60"], "give one of them"),
    (["--fov", "nan"], "--fov must be a horizontal field of view in 5..170 degrees"),
    (["--stride", "0"], "stride must be >= 1"),
    # --mask-gap sets the road-bounded flow-only masks' pair: refused where it would be ignored
    (["--motion-depth", "--mask-gap", "2"], "does not combine with --motion-depth"),
    (["--no-road-bound", "--mask-gap", "2"], "does not combine with --no-road-bound"),
    (["--camera-height", "-1"], "--camera-height: camera height must be in"),
])
def test_bad_options(tiny_bundle: Path, synth_seq: Path, tmp_path: Path, args: list, needle: str) -> None:
    res = _cli(synth_seq / "video.mp4", "--out", tmp_path / "out", "--bundle", tiny_bundle, *args)
    assert_one_line_error(res, needle)


def test_existing_run_needs_resume_or_overwrite(tiny_bundle: Path, synth_seq: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert _cli(synth_seq / "video.mp4", "--out", out, "--bundle", tiny_bundle, "--quiet",
                "--max-frames", "4").exit_code == 0
    assert_one_line_error(_cli(synth_seq / "video.mp4", "--out", out, "--bundle", tiny_bundle),
                           "already holds a dimde-infer run")
    (out / "depth" / ".000009.png.k1ll3d.tmp.png").write_bytes(b"half")   # a killed run's temp file
    (out / "notes.txt").write_text("mine")                                 # the user's own file
    before = sorted(p.name for p in (out / "depth").iterdir())
    # a file the run did not write: refused, nothing deleted
    assert_one_line_error(_cli(synth_seq / "video.mp4", "--out", out, "--bundle", tiny_bundle, "--overwrite",
                                "--max-frames", "2"), "besides a dimde-infer run's outputs, e.g. notes.txt")
    assert sorted(p.name for p in (out / "depth").iterdir()) == before and (out / "notes.txt").read_text() == "mine"
    (out / "notes.txt").unlink()
    res = _cli(synth_seq / "video.mp4", "--out", out, "--bundle", tiny_bundle, "--quiet", "--overwrite",
               "--max-frames", "2")
    assert res.exit_code == 0
    assert sorted(p.name for p in (out / "depth").iterdir()) == ["000000.png", "000001.png"]
    assert len(_jsonl(out / "frames.jsonl")) == 2
    assert_one_line_error(_cli(synth_seq / "frames", "--out", out, "--bundle", tiny_bundle, "--resume"),
                           "different input")
    # a setting that changes the depth: --camera-height (metric from here on) and the temporal fusion
    for flag, setting in ((["--camera-height", "1.65"], "ground.camera_height: None"),
                          (["--no-temporal"], "temporal.enabled: True"),
                          (["--no-depth-gate"], "depth_gate.enabled: True")):
        before = _masks_and_depths(out)
        assert_one_line_error(_cli(synth_seq / "video.mp4", "--out", out, "--bundle", tiny_bundle, "--resume",
                                   *flag), setting)
        assert _masks_and_depths(out) == before


def test_resume_skips_complete_frames(tiny_bundle: Path, synth_seq: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    args = [synth_seq / "video.mp4", "--out", out, "--bundle", tiny_bundle, "--quiet", "--save", "npy,video"]
    assert _cli(*args, "--max-frames", "3").exit_code == 0
    first = {p.name: p.stat().st_mtime_ns for p in (out / "depth").iterdir()}
    (out / "npy" / "000001.npy").unlink()                            # frame 1 is now incomplete
    with open(out / "frames.jsonl", "a") as f:
        f.write('{"index": 4, "torn')                                 # a torn last line
    (out / "npy" / ".000004.npy.k1ll3d.tmp.npy").write_bytes(b"half")  # a killed write
    res = _cli(*args, "--resume")
    assert res.exit_code == 0, res.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["frames"]["skipped_complete"] == 2 and s["frames"]["written"] == 4
    assert s["frames"]["complete_total"] == 6
    assert (out / "depth" / "000000.png").stat().st_mtime_ns == first["000000.png"]
    assert (out / "depth" / "000002.png").stat().st_mtime_ns == first["000002.png"]
    assert (out / "npy" / "000001.npy").is_file()
    assert [r["index"] for r in _jsonl(out / "frames.jsonl")] == list(range(6))
    cap = cv2.VideoCapture(str(out / "preview.mp4"))
    assert cap.get(cv2.CAP_PROP_FRAME_COUNT) == 6                    # preview rebuilt over all frames
    cap.release()
    assert _temp_leftovers(out) == []


def _truncated_avi(src_video: Path, tmp_path: Path, n_frames: int = 10) -> Path:
    """An MJPG AVI of n frames from src_video, cut in the middle (the index says n frames)."""
    cap = cv2.VideoCapture(str(src_video))
    frames = [cap.read()[1] for _ in range(6)]
    cap.release()
    frames = (frames * 2)[:n_frames]
    full = tmp_path / "full.avi"
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(full), cv2.VideoWriter_fourcc(*"MJPG"), 10, (w, h))
    for f in frames:
        vw.write(f)
    vw.release()
    data = full.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) * 6 // 10])
    return cut


def _decodable_frames(path: Path) -> int:
    """How many frames cv2 reads from a video before it stops."""
    cap, n = cv2.VideoCapture(str(path)), 0
    while cap.read()[0]:
        n += 1
    cap.release()
    return n


def test_broken_stream_writes_good_frames(tiny_bundle: Path, synth_seq: Path, tmp_path: Path) -> None:
    cut = _truncated_avi(synth_seq / "video.mp4", tmp_path)
    good = _decodable_frames(cut)
    assert 0 < good < 10
    out = tmp_path / "out"
    # a real process: FFmpeg's own complaints must not reach stderr either
    proc = subprocess.run([sys.executable, "-m", "dimde_cli.infer", str(cut), "--out", str(out),
                           "--bundle", str(tiny_bundle), "--save", "npy", "--threads", "1"],
                          capture_output=True, text=True, timeout=120)
    res = proc_result(proc)
    assert_one_line_error(res, f"stream broke at source frame {good} of 10")
    assert sorted(p.name for p in (out / "depth").iterdir()) == [f"{k:06d}.png" for k in range(good)]
    for p in (out / "depth").iterdir():
        assert cv2.imread(str(p), cv2.IMREAD_UNCHANGED).shape == (60, 200)
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "broken" and s["frames"]["written"] == good and s["frames"]["bad_index"] == good
    assert len(_jsonl(out / "frames.jsonl")) == good and _temp_leftovers(out) == []


def test_truncated_png_in_a_folder_is_one_line_in_a_real_process(tiny_bundle: Path, synth_seq: Path,
                                                                  tmp_path: Path) -> None:
    """A PNG cut short (no IEND chunk) ends the run at that frame with one error line: libpng's own
    complaint never reaches stderr, the good frames before it are written."""
    frames = tmp_path / "frames"
    frames.mkdir()
    src = sorted((synth_seq / "frames").iterdir())
    for k in range(4):
        shutil.copy(src[k], frames / f"{k:06d}.png")
    data = (frames / "000002.png").read_bytes()
    (frames / "000002.png").write_bytes(data[: len(data) // 2])
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "dimde_cli.infer", str(frames), "--out", str(out),
                           "--bundle", str(tiny_bundle), "--threads", "1"], capture_output=True, text=True, timeout=120)
    res = proc_result(proc)
    assert_one_line_error(res, "000002.png: cannot decode image (source frame 2)")
    assert sorted(p.name for p in (out / "depth").iterdir()) == ["000000.png", "000001.png"]


@pytest.mark.parametrize("command", ["bench", "train"])
def test_undecodable_input_is_one_line_in_a_real_process(tmp_path: Path, command: str) -> None:
    """FFmpeg's and OpenCV's own lines stay off stderr for every command, not only dimde-infer."""
    if command == "train":
        pytest.importorskip("torch")
    bad = tmp_path / "notes.mp4"
    bad.write_text("not a video")
    args = ["--input", str(bad), "--frames", "1"] if command == "bench" else \
        ["--data", str(bad), "--out", str(tmp_path / "run"), "--steps", "1"]
    proc = subprocess.run([sys.executable, "-m", f"dimde_cli.{command}", *args], capture_output=True, text=True,
                          timeout=120)
    res = proc_result(proc)
    assert_one_line_error(res, "not a video or image that OpenCV/FFmpeg can decode")


class _NanOnce:
    """Static-net stand-in returning NaN depth for the call number `bad_call` (0-based)."""

    def __init__(self, session: Any, bad_call: int) -> None:
        self.session, self.bad_call, self.calls = session, bad_call, 0

    def run(self, names: Any, feeds: dict) -> list[np.ndarray]:
        out = self.session.run(names, feeds)
        if self.calls == self.bad_call:
            out[1] = np.full_like(out[1], np.nan)
        self.calls += 1
        return out


def test_nan_frame_is_flagged_and_run_goes_on(tiny_bundle: Path, synth_seq: Path, tmp_path: Path) -> None:
    eng = DepthEngine(tiny_bundle, EngineConfig(threads=1))
    eng.sessions["static_net"] = _NanOnce(eng.sessions["static_net"], bad_call=3)  # warm-up is call 0
    s = run_video(synth_seq / "video.mp4", tmp_path / "out", eng, InferOptions())
    assert s["status"] == "complete" and s["frames"]["written"] == 6 and s["frames"]["flagged_nonfinite"] == 1
    recs = _jsonl(tmp_path / "out" / "frames.jsonl")
    assert recs[2]["flags"] == ["nonfinite:static_net"] and all(not r["flags"] for i, r in enumerate(recs) if i != 2)
    bad = cv2.imread(str(tmp_path / "out" / "depth" / "000002.png"), cv2.IMREAD_UNCHANGED)
    good = cv2.imread(str(tmp_path / "out" / "depth" / "000003.png"), cv2.IMREAD_UNCHANGED)
    assert (bad == 0).all() and (good > 0).all()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupt_stops_after_frame_in_flight(tiny_bundle: Path, synth_seq: Path, tmp_path: Path, sig: int) -> None:
    """Ctrl-C or a service manager's SIGTERM: the frame in flight is finished, the summary written."""
    frames = tmp_path / "long"
    frames.mkdir()
    src = sorted((synth_seq / "frames").iterdir())
    for k in range(400):
        shutil.copy(src[k % len(src)], frames / f"{k:06d}.png")
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "dimde_cli.infer", str(frames), "--out", str(out),
                             "--bundle", str(tiny_bundle), "--threads", "1", "--save", "npy"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while time.time() < deadline and len(list((out / "depth").glob("*.png"))) < 3:
        time.sleep(0.05)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + sig, err          # 130 after Ctrl-C, 143 after SIGTERM
    assert "Traceback" not in err
    s = json.loads((out / "summary.json").read_text())
    n = s["frames"]["written"]
    assert s["status"] == "interrupted" and 3 <= n < 400
    assert sorted(p.name for p in (out / "depth").iterdir()) == [f"{k:06d}.png" for k in range(n)]
    assert len(list((out / "npy").iterdir())) == n and len(_jsonl(out / "frames.jsonl")) == n
    assert _temp_leftovers(out) == []


@pytest.mark.parametrize("clip,size", [(REPO / "samples" / "udacity_solidWhiteRight_48f.mp4", (540, 960)),
                                       (DATA / "udacity_carnd_lanelines" / "solidWhiteRight.mp4", (540, 960)),
                                       (DATA / "yolop" / "input1.gif", (240, 320))])
def test_real_clips(tiny_bundle: Path, tmp_path: Path, clip: Path, size: tuple) -> None:
    path = clip
    if not path.is_file():
        pytest.skip(f"{path} not present")
    out = tmp_path / "out"
    res = _cli(path, "--out", out, "--bundle", tiny_bundle, "--max-frames", "3", "--quiet", "--save", "mask")
    assert res.exit_code == 0, res.stderr
    pngs = sorted((out / "depth").iterdir())
    assert [p.name for p in pngs] == ["000000.png", "000001.png", "000002.png"]
    assert all(cv2.imread(str(p), cv2.IMREAD_UNCHANGED).shape == size for p in pngs)
    s = json.loads((out / "summary.json").read_text())
    assert s["frames"]["written"] == 3 and s["input"]["height"] == size[0] and s["input"]["width"] == size[1]


def test_unavailable_provider_is_a_user_error(tiny_bundle: Path, synth_seq: Path, tmp_path: Path) -> None:
    import onnxruntime as ort

    if "CUDAExecutionProvider" in ort.get_available_providers():
        pytest.skip("this onnxruntime has CUDA")
    res = _cli(synth_seq / "video.mp4", "--out", tmp_path / "o", "--bundle", tiny_bundle, "--provider", "cuda")
    assert_one_line_error(res, "provider 'cuda' is not available")
    assert not (tmp_path / "o").exists()


def _masks_and_depths(out: Path) -> dict[str, bytes]:
    """Bytes of every depth and mask PNG of a run folder, by relative path."""
    return {f"{d}/{p.name}": p.read_bytes() for d in ("depth", "mask") for p in sorted((out / d).glob("*.png"))}


def test_road_bound_option_reaches_the_engine(tiny_bundle: Path, tmp_path: Path) -> None:
    """--no-road-bound turns the flow-only test's road bound off (summary.json records the motion
    settings); by default it is on."""
    import json as _json
    from dimde_synth import SynthConfig, generate, write_sequence

    seq_dir = tmp_path / "seq"
    write_sequence(generate(SynthConfig(height=96, width=320, frames=3, seed=7, scenario="same-speed")), seq_dir)
    args = [seq_dir / "frames", "--bundle", tiny_bundle, "--quiet", "--threads", "1"]
    bound, gap = {}, {}
    for name, extra in (("on", ()), ("off", ("--no-road-bound",)), ("gap", ("--mask-gap", "1")),
                        ("depth", ("--motion-depth",))):
        assert _cli(*args, "--out", tmp_path / name, *extra).exit_code == 0
        summary = _json.loads((tmp_path / name / "summary.json").read_text())
        bound[name] = summary["engine"]["motion"]["ground_bound"]["enabled"]
        gap[name] = summary["engine"]["mask_gap"]
    assert bound == {"on": True, "off": False, "gap": True, "depth": True}
    # the default gap (2) where the road-bounded flow-only masks run; what ran (1) on the other paths
    assert gap == {"on": 2, "off": 1, "gap": 1, "depth": 1}
    bad = _cli(*args, "--out", tmp_path / "bad", "--mask-gap", "5")
    assert bad.exit_code == 2 and not (tmp_path / "bad").exists()


def _cut_run(full: Path, out: Path, cut: int) -> Path:
    """A copy of run folder `full` at `out` as if it had stopped before output frame `cut`."""
    shutil.copytree(full, out)
    for d in ("depth", "mask"):
        for p in (out / d).glob("*.png"):
            if int(p.stem) >= cut:
                p.unlink()
    lines = (out / "frames.jsonl").read_text().splitlines()[:cut]
    (out / "frames.jsonl").write_text("\n".join(lines) + "\n")
    return out


def test_resume_with_mask_persistence_and_temporal_fusion_is_byte_identical(tiny_bundle: Path, tmp_path: Path) -> None:
    from dimde_synth import SynthConfig, generate, write_sequence

    seq_dir = tmp_path / "seq"
    write_sequence(generate(SynthConfig(height=96, width=320, frames=36, seed=7, scenario="targets10")), seq_dir)
    args = [seq_dir / "frames", "--bundle", tiny_bundle, "--quiet", "--threads", "1", "--save", "mask"]
    full = tmp_path / "full"
    assert _cli(*args, "--out", full).exit_code == 0
    ref = _masks_and_depths(full)
    # persistence changes this clip's masks (else the test would prove nothing)
    assert _cli(*args, "--out", tmp_path / "nop", "--no-persist").exit_code == 0
    assert _masks_and_depths(tmp_path / "nop") != ref
    # and so does the temporal fusion (on by default) change its depths
    assert _cli(*args, "--out", tmp_path / "not", "--no-temporal").exit_code == 0
    assert _masks_and_depths(tmp_path / "not") != ref
    from dimde_infer import DepthEngine, EngineConfig
    history = DepthEngine(tiny_bundle, EngineConfig(threads=1)).history_frames
    assert history == 12                 # bonnet window 6 - 1, persistence 2 + 1, temporal fusion 3, mask gap 2 - 1
    for cut in (7, history + 6):         # the second: frames before the replayed ones are not run again
        out = _cut_run(full, tmp_path / f"cut{cut}", cut)
        res = _cli(*args, "--out", out, "--resume")
        assert res.exit_code == 0, res.stderr
        assert _masks_and_depths(out) == ref, f"resumed at frame {cut}"
    # with --mask-gap 3 (each mask reaches one frame further back, history_frames + 1; its flow composed
    # from three pair flows, which the replay rebuilds) a resume is identical too
    gapped = [*args, "--mask-gap", "3"]
    assert _cli(*gapped, "--out", tmp_path / "g_full").exit_code == 0
    g_ref = _masks_and_depths(tmp_path / "g_full")
    assert g_ref != ref
    out = _cut_run(tmp_path / "g_full", tmp_path / "g_cut", history + 7)
    assert _cli(*gapped, "--out", out, "--resume").exit_code == 0
    assert _masks_and_depths(out) == g_ref
    # the same with every other frame (source indices 0, 2, ...: the replay steps by the stride)
    strided = [*args, "--stride", "2"]
    assert _cli(*strided, "--out", tmp_path / "s_full").exit_code == 0
    ref = _masks_and_depths(tmp_path / "s_full")
    out = tmp_path / "s_cut"
    shutil.copytree(tmp_path / "s_full", out)
    for d in ("depth", "mask"):
        for p in (out / d).glob("*.png"):
            if int(p.stem) >= 30:      # 15 of 18 outputs kept: the replay (11 strides back) starts at frame 8
                p.unlink()
    lines = (out / "frames.jsonl").read_text().splitlines()[:15]
    (out / "frames.jsonl").write_text("\n".join(lines) + "\n")
    assert _cli(*strided, "--out", out, "--resume").exit_code == 0
    assert _masks_and_depths(out) == ref


def test_ground_summary_warns_when_most_planes_are_loose_fits() -> None:
    """A run whose road planes mostly came from the looser fallback fit says the scale holds near the camera only."""
    from dimde_infer.ground import run_summary
    cfg = GroundConfig(enabled=True, camera_height=1.65)
    rec = (lambda fallback: {"found": True, "fallback": fallback, "camera_height": 1.65, "inlier_share": 0.2,
                             "height": 3.0})
    loose = run_summary(cfg, [rec(True), rec(True), rec(True), rec(False), {"found": False}])
    assert loose["frames_with_fallback_plane"] == 3 and "looser tolerance on 3 of 4 frames" in loose["warning"]
    assert "warning" not in run_summary(cfg, [rec(True), rec(False), rec(False)])


@pytest.mark.parametrize("stride", [1, 2])
def test_resume_with_the_road_plane_scale_is_byte_identical(tmp_path: Path, stride: int) -> None:
    """--camera-height keeps a running scale over the clip: a resumed run continues from the scale the
    frame before had (frames.jsonl), so it writes the same bytes as an uninterrupted one."""
    clip = REPO / "samples" / "udacity_solidWhiteRight_48f.mp4"
    args = [clip, "--quiet", "--threads", "1", "--max-frames", "20", "--camera-height", "1.4", "--stride", str(stride)]
    full = tmp_path / "full"
    assert _cli(*args, "--out", full).exit_code == 0
    ref = _masks_and_depths(full)
    records = _jsonl(full / "frames.jsonl")
    scales = [r["ground"]["scale"] for r in records]
    assert sum(r["ground"]["found"] for r in records) >= 5 and len(set(scales)) >= 5, scales  # a moving scale
    summary = json.loads((full / "summary.json").read_text())["ground"]
    assert summary["frames_with_fallback_plane"] == sum(bool(r["ground"].get("fallback")) for r in records)
    travel = sum(bool(r["ground"].get("travel")) for r in records)
    assert summary["frames_with_travel_plane"] == travel and travel >= 1   # held to the road's direction
    cut = 15                 # later than the frames a resume replays (bonnet, persistence, fusion: 11)
    out = tmp_path / "cut"
    shutil.copytree(full, out)
    for p in (out / "depth").glob("*.png"):
        if int(p.stem) >= cut * stride:
            p.unlink()
    (out / "frames.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records[:cut]))
    res = _cli(*args, "--out", out, "--resume")
    assert res.exit_code == 0, res.stderr
    assert _masks_and_depths(out) == ref
    assert [r["ground"]["scale"] for r in _jsonl(out / "frames.jsonl")] == scales


def test_a_refused_resume_names_one_number_not_two_matrices() -> None:
    from dimde_infer.runfolder import setting_difference

    then = {"intrinsics": {"K": [[480.00000000000006, 0.0, 160.0], [0.0, 480.0, 48.0], [0.0, 0.0, 1.0]]}}
    now = {"intrinsics": {"K": [[320.0, 0.0, 160.0], [0.0, 320.0, 48.0], [0.0, 0.0, 1.0]]}}
    assert setting_difference(then, now) == ("intrinsics.K.0.0: 480 in the folder, 320 now; "
                                             "intrinsics.K.1.1: 480 in the folder, 320 now")
    # a setting the folder's version did not record, even where its value now is None
    assert setting_difference({"engine": {"fit": "squash"}}, {"engine": {"fit": "squash", "dsa_hole_tol": None}}) \
        == "engine.dsa_hole_tol: absent in the folder (a run folder of another version: start a new folder)"


def test_the_scale_state_comes_from_the_last_frame_that_has_one() -> None:
    """A frame whose net gave NaN wrote no road-plane record and did not move the scale: the resume
    walks back over it; without complete frames before, nothing is restored."""
    from dimde_infer.pipeline import _clip_record

    state = {"ground": {"found": True, "state": {"log_scale": 0.1, "ref_height": None}}}
    resumed = {0: state, 2: {"flags": ["nonfinite:static_net"]}, 4: {"ground": {"found": False}}}
    assert _clip_record(resumed, 6, 2) is state
    assert _clip_record(resumed, 1, 2) is None and _clip_record({}, 6, 2) is None


def _upscaled_frames(frames: list, folder: Path) -> list:
    """The moving-block frames at twice their size (the net's), written as PNGs into folder: BGR [2H, 2W, 3]."""
    folder.mkdir()
    up = [cv2.resize(f, (2 * f.shape[1], 2 * f.shape[0]), interpolation=cv2.INTER_CUBIC) for f in frames]
    for k, f in enumerate(up):
        cv2.imwrite(str(folder / f"{k:06d}.png"), f)
    return up


def test_threaded_pipeline_equals_the_engine_frame_by_frame(tiny_bundle: Path, moving_frames: list,
                                                             tmp_path: Path) -> None:
    """Decode, prepare, graphs, finish (source-size mask and composite) and writer on their own threads
    write what `DepthEngine.run` gives frame after frame: the same depth and mask bytes."""
    from dimde_infer import writers
    up = _upscaled_frames(moving_frames, tmp_path / "frames")
    eng = DepthEngine(tiny_bundle, EngineConfig(threads=1))
    run_video(tmp_path / "frames", tmp_path / "out", eng, InferOptions(save=("mask",)))
    serial = DepthEngine(tiny_bundle, EngineConfig(threads=1))
    h, w = up[0].shape[:2]
    K = np.array(json.loads((tmp_path / "out" / "summary.json").read_text())["intrinsics"]["K"])
    objects = 0
    for k, f in enumerate(up):
        r = serial.run(f, prev_bgr=up[1] if k == 0 else None, K=K)
        objects += len(r.objects)
        assert (tmp_path / "out" / "depth" / f"{k:06d}.png").read_bytes() == writers.encode_depth_png(r.depth)
        mask = cv2.imread(str(tmp_path / "out" / "mask" / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(mask > 0, r.labels > 0)
    assert objects > 0 and (h, w) == (2 * moving_frames[0].shape[0], 2 * moving_frames[0].shape[1])


def test_an_error_in_the_finish_thread_ends_the_run_cleanly(tiny_bundle: Path, synth_seq: Path, tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """The source-size stage fails on the third frame: the run stops, the error is raised, the summary
    says 'error', and the two frames before it, still queued for a slow writer, have their files and
    frames.jsonl lines; nothing after it is written."""
    import dimde_infer.pipeline as pipeline
    from dimde_infer import writers
    calls = {"n": 0}
    real = pipeline.finish
    encode = writers.encode_depth_png

    def slow_encode(depth: Any) -> bytes:
        time.sleep(0.3)                       # the writer lags: frames 0 and 1 wait in its queue
        return encode(depth)

    monkeypatch.setattr(writers, "encode_depth_png", slow_encode)

    def failing(nets: Any, cfg: Any) -> Any:
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("finish failed")
        return real(nets, cfg)

    monkeypatch.setattr(pipeline, "finish", failing)
    eng = DepthEngine(tiny_bundle, EngineConfig(threads=1))
    with pytest.raises(RuntimeError, match="finish failed"):
        run_video(synth_seq / "video.mp4", tmp_path / "out", eng, InferOptions(save=("npy",)))
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["status"] == "error" and "finish failed" in s["error"] and s["frames"]["written"] == 2
    assert sorted(p.name for p in (tmp_path / "out" / "depth").iterdir()) == ["000000.png", "000001.png"]
    assert len(_jsonl(tmp_path / "out" / "frames.jsonl")) == 2 and _temp_leftovers(tmp_path / "out") == []


def test_run_json_records_every_engine_setting_that_shapes_the_output(tiny_bundle: Path, synth_seq: Path,
                                                                     tmp_path: Path) -> None:
    """run.json's engine record (what --resume compares) names every EngineConfig field but how the
    graphs execute (provider, threads): a new setting left out would let a resume mix two settings."""
    from dataclasses import fields
    out = tmp_path / "out"
    assert _cli(synth_seq / "frames", "--out", out, "--bundle", tiny_bundle, "--max-frames", "1",
                "--quiet").exit_code == 0
    engine = json.loads((out / "run.json").read_text())["engine"]
    wanted = {f.name for f in fields(EngineConfig)} - {"provider", "threads"}
    assert wanted <= set(engine), sorted(wanted - set(engine))


def test_the_pipeline_processes_tune_the_gil_switch_interval_and_blas_and_importing_does_not(
        tiny_bundle: Path, synth_seq: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """dimde-infer's process runs with GIL_SWITCH_S and BLAS_THREADS BLAS threads (the child is started
    with two, as on this 2-core machine); importing the library leaves both alone (a library must not
    change its host process)."""
    code = ("import sys, threading; from threadpoolctl import threadpool_info as info; "
            "d = sys.getswitchinterval(); import dimde_infer, dimde_infer.pipeline as p; "
            "blas = lambda: {i['num_threads'] for i in info() if i['user_api'] == 'blas'}; b = blas(); "
            "b or print('no BLAS') or sys.exit(); b == {p.BLAS_THREADS} and (print('BLAS already at', b) or sys.exit()); "
            "assert sys.getswitchinterval() == d, 'import changed it'; "
            "p.tune_process_for_pipeline(); seen = []; "
            "t = threading.Thread(target=lambda: seen.append(blas())); t.start(); t.join(); "   # a pipeline thread's view
            "print(sys.getswitchinterval() == p.GIL_SWITCH_S, blas() == seen[0] == {p.BLAS_THREADS})")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "OPENBLAS_NUM_THREADS": "2", "OMP_NUM_THREADS": "2"})
    assert proc.returncode == 0, proc.stderr
    if proc.stdout.startswith(("no BLAS", "BLAS already")):
        pytest.skip(f"this NumPy's BLAS cannot show the limit: {proc.stdout.strip()}")
    assert proc.stdout.strip() == "True True", proc.stdout
    from dimde_cli import infer as infer_cli
    calls: list[int] = []
    monkeypatch.setattr(infer_cli, "tune_process_for_pipeline", lambda: calls.append(1))
    res = _cli(synth_seq / "frames", "--out", tmp_path / "o", "--bundle", tiny_bundle, "--max-frames", "1", "--quiet")
    assert res.exit_code == 0 and calls == [1]


def test_depth_flow_summary_says_which_masks_the_frames_got() -> None:
    """summary.json depth_flow: the median of the measured errors; with --motion-depth every frame
    counts as depth-aware; the note names the rule that was in force."""
    import dataclasses
    from dimde_infer.motion.config import DepthGateConfig
    from dimde_infer.run_summary import depth_flow_summary
    gated = depth_flow_summary([0.1, 0.3, 0.2], 2, 5, EngineConfig())
    assert gated["median_error"] == pytest.approx(0.2) and gated["frames_measured"] == 3
    assert gated["depth_aware_frames"] == 2 and "1.5 x error <= 0.3" in gated["note"]
    md = depth_flow_summary([0.4], 0, 5, EngineConfig(motion_depth=True))
    assert md["depth_aware_frames"] == 5 and "--motion-depth" in md["note"]
    off = depth_flow_summary([], 0, 5, EngineConfig(depth_gate=DepthGateConfig(enabled=False)))
    assert off["median_error"] is None and "--no-depth-gate" in off["note"]
    unbounded = EngineConfig()
    unbounded = dataclasses.replace(unbounded, motion=dataclasses.replace(
        unbounded.motion, ground_bound=dataclasses.replace(unbounded.motion.ground_bound, enabled=False)))
    assert "no frame is gated" in depth_flow_summary([], 0, 5, unbounded)["note"]


def test_fit_focal_sizes_the_net_by_the_camera_and_keeps_square_pixels(synth_seq: Path, tmp_path: Path) -> None:
    """--fit focal (the shipped bundle: dynamic-size): the net size follows the camera (a wider lens, fewer
    net pixels per degree: a bigger net for the same frame), square pixels, recorded in run.json, and no
    squash note."""
    import json
    frames = sorted((synth_seq / "frames").glob("*.png"))[:3]
    video = tmp_path / "wide.mp4"
    out = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10, (320, 180))
    for f in frames:
        out.write(cv2.resize(cv2.imread(str(f)), (320, 180)))
    out.release()
    sizes = {}
    for fov in (50, 90):
        res = _cli(video, "--out", tmp_path / f"fov{fov}", "--threads", "1", "--fit", "focal", "--fov", str(fov))
        assert res.exit_code == 0, res.stderr
        notes = [line for line in res.stderr.splitlines() if line.startswith("fit:")]
        # 90 degrees: the row cap keeps the net at 128 rows (0.61x the training focal, by design: no note)
        assert notes == [], notes
        run = json.loads((tmp_path / f"fov{fov}" / "run.json").read_text())
        assert run["engine"]["fit"] == "focal"
        sizes[fov] = tuple(run["engine"]["net_size"])
        assert len(list((tmp_path / f"fov{fov}" / "depth").glob("*.png"))) == 3
    # 320x180 at 50 degrees: fy 343 px, 97 x 173 at the training focal; at 90: 209 x 371, capped to 128 rows
    assert sizes == {50: (96, 160), 90: (128, 224)}
    # a fish-eye-wide view past the pixel cap: the net sees it far under the training focal, and says so
    res = _cli(video, "--out", tmp_path / "fov170", "--threads", "1", "--fit", "focal", "--fov", "170")
    assert res.exit_code == 0, res.stderr
    notes = [line for line in res.stderr.splitlines() if line.startswith("fit:")]
    assert len(notes) == 1 and "0.05x the training camera's focal length (at most 128 rows" in notes[0], notes


def test_a_squashed_wide_video_gets_a_one_line_fit_note(tiny_bundle: Path, synth_seq: Path, tmp_path: Path) -> None:
    frames = sorted((synth_seq / "frames").glob("*.png"))[:4]
    video = tmp_path / "wide.mp4"                                     # 16:9, into the tiny bundle's 3:1 net
    out = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10, (320, 180))
    for f in frames:
        out.write(cv2.resize(cv2.imread(str(f)), (320, 180)))
    out.release()
    res = _cli(video, "--out", tmp_path / "squash", "--bundle", tiny_bundle, "--threads", "1")
    assert res.exit_code == 0, res.stderr
    notes = [line for line in res.stderr.splitlines() if line.startswith("fit:")]
    fixed = ['fit: the 320x180 frames are squashed into the bundle\'s fixed 192x64 net (a 1.69x stretch); a '
             'bundle exported with --dynamic-size keeps square pixels (README, "Aspect ratio")']
    assert notes == fixed
    # the tiny bundle has one input size: --fit aspect cannot keep the shape there, and says so
    res = _cli(video, "--out", tmp_path / "aspect", "--bundle", tiny_bundle, "--threads", "1", "--fit", "aspect")
    assert res.exit_code == 0, res.stderr
    assert [line for line in res.stderr.splitlines() if line.startswith("fit:")] == fixed
    # the shipped bundle is dynamic-size: the aspect fit keeps the shape, no note
    res = _cli(video, "--out", tmp_path / "aspect-default", "--threads", "1", "--fit", "aspect")
    assert res.exit_code == 0, res.stderr
    assert not [line for line in res.stderr.splitlines() if line.startswith("fit:")]
    # the squash on the shipped bundle: the stretch named, the square-pixel fits offered
    res = _cli(video, "--out", tmp_path / "squash-default", "--threads", "1", "--fit", "squash")
    assert res.exit_code == 0, res.stderr
    assert [line for line in res.stderr.splitlines() if line.startswith("fit:")] == [
        'fit: the 320x180 frames are squashed into the 320x96 net (a 1.88x stretch); --fit focal (the default) or '
        '--fit aspect keep square pixels (README, "Aspect ratio")']


def test_the_fit_note_names_the_side_floor_on_a_dynamic_bundle(tmp_path: Path) -> None:
    """A frame too thin for the net's 64-pixel shortest side: the note says so, not that the bundle is fixed."""
    img = tmp_path / "tall.png"
    cv2.imwrite(str(img), np.random.default_rng(0).integers(0, 255, (1000, 50, 3), dtype=np.uint8))
    res = _cli(img, "--out", tmp_path / "out", "--threads", "1", "--fit", "aspect")
    assert res.exit_code == 0, res.stderr
    notes = [line for line in res.stderr.splitlines() if line.startswith("fit:")]
    assert len(notes) == 1 and "at least 64 pixels" in notes[0] and "--dynamic-size" not in notes[0]


def test_a_refused_resume_names_every_setting_that_differs() -> None:
    """--motion-depth changes mask_gap too; the first key in order alone (mask_gap) pointed the user at a
    flag they never typed, so the message lists the differences (at most three, then a count)."""
    from dimde_infer.runfolder import setting_difference

    then = {"engine": {"mask_gap": 1, "motion_depth": True, "fit": "focal"}}
    now = {"engine": {"mask_gap": 2, "motion_depth": False, "fit": "focal"}}
    msg = setting_difference(then, now)
    assert msg == "engine.mask_gap: 1 in the folder, 2 now; engine.motion_depth: True in the folder, False now"
    many = setting_difference({k: 0 for k in "abcde"}, {k: 1 for k in "abcde"})
    assert many.count(" in the folder") == 3 and many.endswith("; and 2 more")
