"""Frame sources: videos, folders, single images, conversions and every bad-input path."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from dimde_infer.errors import InputError
from dimde_infer.sources import (SourceOptions, StreamBrokenError, natural_key, open_source,
                                 probe_image_size, to_bgr_uint8)


def _write_video(path: Path, frames: list[np.ndarray], fps: float = 10.0, fourcc: str = "MJPG") -> Path:
    """Write BGR frames to a video file with OpenCV."""
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (w, h))
    assert vw.isOpened()
    for f in frames:
        vw.write(f)
    vw.release()
    return path


def _frames(n: int, h: int = 48, w: int = 64) -> list[np.ndarray]:
    """n frames, frame k filled with grey level 20 k (so each is recognisable after lossy coding)."""
    return [np.full((h, w, 3), 20 * k + 10, np.uint8) for k in range(n)]


def test_video_frames_time_stamps_stride_and_max(tmp_path: Path) -> None:
    path = _write_video(tmp_path / "v.avi", _frames(10), fps=10.0)
    src = open_source(path)
    frames = list(src)
    assert src.kind == "video" and src.size == (48, 64) and src.fps == pytest.approx(10.0)
    assert [f.index for f in frames] == list(range(10))
    assert all(f.image.dtype == np.uint8 and f.image.shape == (48, 64, 3) for f in frames)
    assert [f.time_s for f in frames] == pytest.approx([k / 10.0 for k in range(10)], abs=1e-3)
    assert [int(f.image.mean()) for f in frames] == pytest.approx([20 * k + 10 for k in range(10)], abs=3)

    src = open_source(path, SourceOptions(stride=3, max_frames=3))
    picked = list(src)
    assert [f.index for f in picked] == [0, 3, 6] and src.frame_count() == 3
    assert [f.time_s for f in picked] == pytest.approx([0.0, 0.3, 0.6], abs=1e-3)
    assert int(picked[2].image.mean()) == pytest.approx(130, abs=3)


def test_folder_natural_sort_and_conversions(tmp_path: Path) -> None:
    folder = tmp_path / "imgs"
    folder.mkdir()
    grey = np.full((20, 30), 100, np.uint8)
    deep = np.full((20, 30, 3), 65535, np.uint16)                   # 16-bit white
    bgra = np.dstack([np.full((20, 30, 3), 50, np.uint8), np.zeros((20, 30), np.uint8)])
    cv2.imwrite(str(folder / "f10.png"), grey)
    cv2.imwrite(str(folder / "f2.png"), deep)
    cv2.imwrite(str(folder / "f1.png"), bgra)
    (folder / "notes.txt").write_text("not an image")
    src = open_source(folder)
    frames = list(src)
    assert [f.name for f in frames] == ["f1.png", "f2.png", "f10.png"]
    assert all(f.image.shape == (20, 30, 3) and f.image.dtype == np.uint8 for f in frames)
    assert frames[0].image.max() == 50 and frames[1].image.min() == 255 and frames[2].image.max() == 100
    assert frames[0].time_s is None and src.fps is None and src.frame_count() == 3


def test_to_bgr_uint8_dtypes() -> None:
    assert to_bgr_uint8(np.full((2, 2), 257 * 7, np.uint16)).tolist() == [[[7] * 3] * 2] * 2
    assert to_bgr_uint8(np.full((2, 2, 1), 0.5, np.float32))[0, 0].tolist() == [128] * 3
    two = to_bgr_uint8(np.dstack([np.full((2, 2), 9, np.uint8), np.full((2, 2), 200, np.uint8)]))
    assert two[0, 0].tolist() == [9, 9, 9]


def test_single_image_and_probe(tmp_path: Path) -> None:
    img = np.random.default_rng(0).integers(0, 255, (33, 47, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    cv2.imwrite(str(tmp_path / "a.jpg"), img)
    assert probe_image_size(tmp_path / "a.png") == (33, 47)
    assert probe_image_size(tmp_path / "a.jpg") == (33, 47)
    frames = list(open_source(tmp_path / "a.png"))
    assert len(frames) == 1 and np.array_equal(frames[0].image, img)


def test_natural_key() -> None:
    assert sorted(["a10", "a2", "A1"], key=natural_key) == ["A1", "a2", "a10"]


@pytest.mark.parametrize("case", ["missing", "text_as_mp4", "empty_file", "no_frames", "empty_folder",
                                  "bad_image", "stride0"])
def test_bad_inputs_raise_one_line(tmp_path: Path, case: str) -> None:
    path = tmp_path / "x"
    opts = SourceOptions()
    if case == "text_as_mp4":
        path = tmp_path / "clip.mp4"
        path.write_text("this is not a video\n" * 20)
    elif case == "empty_file":
        path = tmp_path / "clip.mp4"
        path.write_bytes(b"")
    elif case == "no_frames":
        path = tmp_path / "empty.avi"
        cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48)).release()
        assert path.stat().st_size > 0
    elif case == "empty_folder":
        path.mkdir()
    elif case == "bad_image":
        path = tmp_path / "pic.png"
        path.write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    elif case == "stride0":
        path = _write_video(tmp_path / "v.avi", _frames(2))
        opts = None                     # refused when the options are made, before any source opens
    with pytest.raises(InputError) as exc:
        list(open_source(path, SourceOptions(stride=0) if opts is None else opts))
    msg = str(exc.value)
    assert "\n" not in msg and msg
    expected = {"missing": "no such file", "text_as_mp4": "not a video", "empty_file": "empty",
                "no_frames": "no decodable frames", "empty_folder": "no images", "bad_image": "cannot decode",
                "stride0": "stride"}[case]
    assert expected in msg


def test_mixed_sizes_rejected_before_any_frame(tmp_path: Path) -> None:
    folder = tmp_path / "mixed"
    folder.mkdir()
    cv2.imwrite(str(folder / "000.png"), np.zeros((20, 30, 3), np.uint8))
    cv2.imwrite(str(folder / "001.jpg"), np.zeros((20, 30, 3), np.uint8))
    cv2.imwrite(str(folder / "002.png"), np.zeros((21, 30, 3), np.uint8))
    with pytest.raises(InputError, match=r"mixed image sizes .*002\.png is 30x21"):
        open_source(folder)


def test_truncated_video_yields_good_frames_then_reports_index(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(12)]
    full = _write_video(tmp_path / "full.avi", frames).read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(full[: len(full) // 2])
    got = []
    with pytest.raises(StreamBrokenError) as exc:
        for f in open_source(cut):
            got.append(f.index)
    assert 0 < len(got) < 12 and got == list(range(len(got)))
    assert exc.value.index == len(got) and exc.value.frames_ok == len(got)
    assert f"source frame {len(got)} of 12" in str(exc.value)


def test_corrupt_image_mid_folder_breaks_stream(tmp_path: Path) -> None:
    folder = tmp_path / "seq"
    folder.mkdir()
    for k in range(4):
        cv2.imwrite(str(folder / f"{k:03d}.png"), np.full((10, 12, 3), k, np.uint8))
    data = (folder / "002.png").read_bytes()
    (folder / "002.png").write_bytes(data[:40])  # header intact, pixels gone
    got = []
    with pytest.raises(StreamBrokenError) as exc:
        for f in open_source(folder):
            got.append(f.index)
    assert got == [0, 1] and exc.value.index == 2


def test_a_kitti_raw_drive_folder_points_to_its_frames(tmp_path: Path) -> None:
    """A KITTI raw drive folder (frames in image_02/data) is refused with the folder to pass instead."""
    (tmp_path / "image_02" / "data").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "image_02" / "data" / "0000000000.png"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(InputError, match=r"KITTI raw drive: pass .*image_02/data and its camera with --intrinsics"):
        open_source(tmp_path)
    assert open_source(tmp_path / "image_02" / "data").frame_count() == 1


def test_png_completeness_check_reads_padded_files_and_refuses_cut_ones(tmp_path: Path) -> None:
    """A PNG is complete when its IEND chunk is there: bytes after it (padding, appended metadata) still
    decode; a file cut before it is refused without decoding."""
    from dimde_infer.sources import read_image
    img = (np.arange(12 * 16 * 3) % 251).astype(np.uint8).reshape(12, 16, 3)
    path = tmp_path / "a.png"
    cv2.imwrite(str(path), img)
    data = path.read_bytes()
    path.write_bytes(data + bytes(5000))
    assert np.array_equal(read_image(path), img)
    path.write_bytes(data[:-12])
    assert read_image(path) is None
