"""Output writers: KITTI 16-bit PNG, npy, colour map, mask, PLY, preview MP4; all atomic."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from dimde_infer import writers


def _leftovers(folder: Path) -> list[str]:
    """Hidden temp files (atomic writes) left in a folder tree."""
    return [p.name for p in folder.rglob(".*") if p.is_file()]


def test_depth_png_kitti_convention(tmp_path: Path) -> None:
    depth = np.array([[1.0, 2.5, 0.0, -3.0], [np.nan, np.inf, 300.0, 1e-4]], np.float32)
    writers.write_depth_png(tmp_path / "d.png", depth)
    png = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16 and png.shape == (2, 4)
    assert png.tolist() == [[256, 640, 0, 0], [0, 0, 65535, 1]]
    back = writers.read_depth_png(tmp_path / "d.png")
    assert back[0, 1] == pytest.approx(2.5) and back[1, 2] == pytest.approx(65535 / 256)
    assert _leftovers(tmp_path) == []


def test_depth_png_round_trip_precision(tmp_path: Path) -> None:
    depth = np.random.default_rng(0).uniform(0.5, 200.0, (30, 40)).astype(np.float32)
    writers.write_depth_png(tmp_path / "d.png", depth)
    back = writers.read_depth_png(tmp_path / "d.png")
    assert np.abs(back - depth).max() <= 0.5 / 256 + 1e-6


def test_npy_and_mask(tmp_path: Path) -> None:
    depth = np.random.default_rng(1).uniform(1, 9, (5, 7)).astype(np.float32)
    writers.write_depth_npy(tmp_path / "d.npy", depth)
    assert np.array_equal(np.load(tmp_path / "d.npy"), depth)
    labels = np.zeros((5, 7), np.int32)
    labels[1:3, 2:4] = 2
    labels[4, 6] = 300
    writers.write_mask_png(tmp_path / "m.png", labels)
    m = cv2.imread(str(tmp_path / "m.png"), cv2.IMREAD_UNCHANGED)
    # one channel, black for static, ids spread over the 8-bit range (object 1 white, 2 at 182, ...)
    assert m.dtype == np.uint8 and m.ndim == 2 and m[0, 0] == 0
    assert m[1, 2] == writers.mask_value(2) == 255 - 73 and m[4, 6] == writers.mask_value(300)
    assert len({writers.mask_value(k) for k in range(1, writers.MASK_LEVELS + 1)}) == writers.MASK_LEVELS


def test_colourise_fixed_range_near_is_warm() -> None:
    rng = writers.ColourRange(near=2.0, far=50.0)
    depth = np.array([[2.0, 50.0, 0.0]], np.float32)
    img = writers.colourise(depth, rng)
    near, far, invalid = img[0, 0].astype(int), img[0, 1].astype(int), img[0, 2]
    assert near[2] > near[0] and far[0] > far[2]          # BGR: near red, far blue
    assert invalid.tolist() == [0, 0, 0]
    # one fixed range: a pixel's colour does not depend on the rest of the frame
    other = writers.colourise(np.array([[2.0, 3.0, 4.0]], np.float32), rng)
    assert other[0, 0].tolist() == img[0, 0].tolist()
    r = writers.colour_range_from(np.linspace(1, 100, 1000, dtype=np.float32).reshape(10, 100))
    assert 1.0 < r.near < 4.0 and 96.0 < r.far < 100.0


def test_ply_binary_points(tmp_path: Path) -> None:
    depth = np.full((4, 6), 2.0, np.float32)
    depth[0, 0] = 0.0
    frame = np.zeros((4, 6, 3), np.uint8)
    frame[2, 5] = (10, 20, 30)  # BGR
    K = np.array([[100.0, 0, 3.0], [0, 50.0, 2.0], [0, 0, 1]])
    n = writers.write_ply(tmp_path / "p.ply", depth, frame, K)
    data = (tmp_path / "p.ply").read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode()
    assert "format binary_little_endian 1.0" in header and f"element vertex {n}" in header and n == 23
    rec = np.frombuffer(data[end:], dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                           ("r", "u1"), ("g", "u1"), ("b", "u1")])
    assert rec.shape == (23,)
    # pixel (row 2, col 5) is the 2*6 + 5 - 1 = 16th valid point (pixel (0, 0) is invalid)
    p = rec[16]
    assert (p["x"], p["y"], p["z"]) == pytest.approx(((5 - 3.0) * 2 / 100, (2 - 2.0) * 2 / 50, 2.0))
    assert (p["r"], p["g"], p["b"]) == (30, 20, 10)


def test_preview_video_whole_or_nothing(tmp_path: Path) -> None:
    vw = writers.PreviewVideoWriter(tmp_path / "preview.mp4", 10.0, (64, 32))
    for k in range(5):
        vw.write(np.full((32, 64, 3), 40 * k, np.uint8))
    assert not (tmp_path / "preview.mp4").exists()       # only the temp file while writing
    vw.close()
    cap = cv2.VideoCapture(str(tmp_path / "preview.mp4"))
    assert cap.get(cv2.CAP_PROP_FRAME_COUNT) == 5
    cap.release()
    aborted = writers.PreviewVideoWriter(tmp_path / "other.mp4", 10.0, (64, 32))
    aborted.write(np.zeros((32, 64, 3), np.uint8))
    aborted.abort()
    assert not (tmp_path / "other.mp4").exists() and _leftovers(tmp_path) == []


def test_failed_write_leaves_no_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real_write = Path.write_bytes

    def torn_write(self: Path, data: bytes) -> int:
        real_write(self, data[: len(data) // 2])          # half the bytes land, then the disk fills
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Path, "write_bytes", torn_write)
    depth = np.ones((30, 30), np.float32)
    for write in (lambda: writers.write_depth_png(tmp_path / "d.png", depth),
                  lambda: writers.write_depth_npy(tmp_path / "d.npy", depth),
                  lambda: writers.write_ply(tmp_path / "p.ply", depth, np.zeros((30, 30, 3), np.uint8), np.eye(3))):
        with pytest.raises(OSError, match="No space"):
            write()
    assert list(tmp_path.iterdir()) == []


def test_depth_encoding_and_colours_of_edge_values() -> None:
    """NaN, +-inf, 0 and negative depths are invalid (0 in the PNG, black in colour); tiny valid depths
    stay nonzero; huge ones clip at 65535; the colour index is the float64 formula's within one level."""
    from dimde_infer import writers
    d = np.array([[np.nan, np.inf, -np.inf, 0.0, -1.0, 1e-4, 1.0, 300.0, 1e9]], np.float32)
    assert writers.depth_to_kitti_u16(d).tolist() == [[0, 0, 0, 0, 0, 1, 256, 65535, 65535]]
    img = writers.colourise(d, writers.ColourRange(1.0, 100.0))
    assert not img[0, :5].any() and img[0, 5:].any(axis=1).all()
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.5, 150.0, (40, 60)).astype(np.float32)
    cr = writers.ColourRange(2.0, 80.0)
    t = np.clip((1.0 / depth.astype(np.float64) - 1 / 80.0) / (1 / 2.0 - 1 / 80.0), 0, 1)
    ref = cv2.applyColorMap((t * 255.0 + 0.5).astype(np.uint8), cv2.COLORMAP_TURBO)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0].astype(int)
    got = writers.colourise(depth, cr).reshape(-1, 3).astype(int)
    index = np.abs(got[:, None, :] - lut[None]).sum(-1).argmin(1)
    assert np.abs(index - (t * 255.0 + 0.5).astype(int).ravel()).max() <= 1
    assert np.mean(np.all(got == ref.reshape(-1, 3), axis=1)) > 0.99
    kitti = np.round(depth.astype(np.float64) * 256).astype(np.uint16)
    assert np.array_equal(writers.depth_to_kitti_u16(depth), kitti)
