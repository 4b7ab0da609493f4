"""Sequences: render frames, write them (video.mp4, frames/, gt.npz, meta.json written last) and read them back."""
from __future__ import annotations

import json
import shutil
import tempfile
from dataclasses import asdict
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np

from dimde_infer.atomic import atomic_path, atomic_write_text, atomic_write_with
from dimde_infer.errors import DimdeError, InputError

from .render import _Renderer
from .scene import FORMAT, Sequence, SynthConfig, SynthFrame, _Scene, _build_scene, _camera_pose


def _meta(cfg: SynthConfig, scene: _Scene) -> dict:
    """JSON-able description of a sequence: config, sizes, intrinsics, classes, speeds, objects."""
    objects = [b.info for b in scene.boxes if b.dyn_id > 0]
    return {"format": FORMAT, "generator": "dimde_synth", "scenario": cfg.scenario, "seed": cfg.seed,
            "frames": cfg.frames, "height": cfg.height, "width": cfg.width, "fps": cfg.fps,
            "camera_speed_m_per_frame": cfg.camera_speed, "camera_height_m": cfg.camera_height,
            "max_depth_m": cfg.max_depth, "n_objects": len(objects),
            "classes": sorted({o["class"] for o in objects}), "speeds": [o["speed"] for o in objects],
            "objects": objects, "parked_cars": sum(1 for b in scene.boxes if b.info.get("parked")),
            "lighting_gain": scene.gain, "road_curvature_per_m": scene.road.curvature,
            "road_grade": {"grade": scene.road.grade, "start_m": scene.road.grade_start,
                           "length_m": scene.road.grade_length},
            "world": "X right, Y down, Z forward (metres); ground Y = 0 (or -rise(Z) with road_grade, synth/road.py); "
                     "poses camera-to-world",
            "config": json.loads(json.dumps(asdict(cfg)))}       # as meta.json reads back (tuples as lists)


def iter_frames(cfg: SynthConfig) -> Iterator[SynthFrame]:
    """Render the sequence one frame at a time (memory stays flat for long sequences)."""
    scene = _build_scene(cfg)
    renderer = _Renderer(scene)
    for t in range(cfg.frames):
        pose = _camera_pose(scene.camera, t)
        image, depth, dyn = renderer.render(t, pose)
        yield SynthFrame(image, depth, dyn, pose)


def render_frames(cfg: SynthConfig, times: tuple[int, ...]) -> Sequence:
    """Render only the frames `times` (indices into the cfg.frames-long camera path) of a sequence, in memory
    (frames BGR uint8 [n, H, W, 3], depth float32 [n, H, W] metres, dynamic uint8 [n, H, W], poses [n, 4, 4]):
    the same pixels as those frames of `generate(cfg)`; meta describes the whole sequence."""
    if not times or min(times) < 0 or max(times) >= cfg.frames:
        raise DimdeError(f"frame indices {list(times)} outside 0..{cfg.frames - 1}")
    scene = _build_scene(cfg)
    renderer = _Renderer(scene)
    poses = np.stack([_camera_pose(scene.camera, t) for t in times])
    rendered = [renderer.render(t, pose) for t, pose in zip(times, poses)]
    return Sequence(frames=np.stack([r[0] for r in rendered]), depth=np.stack([r[1] for r in rendered]),
                    dynamic=np.stack([r[2] for r in rendered]), K=scene.K.copy(), poses=poses,
                    meta=_meta(cfg, scene))


def sequence_meta(cfg: SynthConfig) -> dict:
    """The meta.json content of the sequence a config describes (without rendering it)."""
    return _meta(cfg, _build_scene(cfg))


def generate(cfg: SynthConfig) -> Sequence:
    """Render a whole sequence in memory (frames, exact depth, dynamic ids, K, poses, meta)."""
    scene = _build_scene(cfg)
    renderer = _Renderer(scene)
    f, h, w = cfg.frames, cfg.height, cfg.width
    frames = np.empty((f, h, w, 3), np.uint8)
    depth = np.empty((f, h, w), np.float32)
    dyn = np.empty((f, h, w), np.uint8)
    poses = np.empty((f, 4, 4), np.float64)
    for t in range(f):
        poses[t] = _camera_pose(scene.camera, t)
        frames[t], depth[t], dyn[t] = renderer.render(t, poses[t])
    return Sequence(frames=frames, depth=depth, dynamic=dyn, K=scene.K.copy(), poses=poses,
                    meta=_meta(cfg, scene))


def _prepare_dir(out_dir: Path, overwrite: bool) -> None:
    """Create out_dir; refuse a non-empty one unless overwrite (then drop its old frames/)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise DimdeError(f"output {out_dir} exists and is not a folder")
    if out_dir.exists() and any(out_dir.iterdir()):
        if not overwrite:
            raise DimdeError(f"output folder {out_dir} is not empty (use --force to overwrite)")
        if (out_dir / "frames").is_dir():
            shutil.rmtree(out_dir / "frames")
    (out_dir / "frames").mkdir(parents=True, exist_ok=True)


def _write_png(path: Path, image: np.ndarray) -> None:
    """Write a lossless PNG whole or not at all."""
    def write(tmp: Path) -> None:
        if not cv2.imwrite(str(tmp), image):
            raise OSError(f"cannot write {path}")
    atomic_write_with(path, write, suffix=".png")


def write_sequence(seq_or_cfg: Sequence | SynthConfig, out_dir: str | Path, overwrite: bool = False,
                   progress: Callable[[int], None] | None = None) -> Path:
    """Write video.mp4, frames/NNNNNN.png, gt.npz and meta.json (last) into out_dir; returns out_dir.

    A SynthConfig is rendered frame by frame (frames and depth are streamed to disk; memory stays flat).
    `progress(n)` is called after each frame written.
    """
    out_dir = Path(out_dir)
    if not isinstance(seq_or_cfg, (Sequence, SynthConfig)):
        raise TypeError("write_sequence needs a Sequence or a SynthConfig")
    h, w = ((seq_or_cfg.height, seq_or_cfg.width) if isinstance(seq_or_cfg, SynthConfig)
            else seq_or_cfg.depth.shape[1:])
    if h % 2 or w % 2:
        raise DimdeError(f"video.mp4 (mp4v) needs an even width and height, got {w}x{h}")
    _prepare_dir(out_dir, overwrite)
    if isinstance(seq_or_cfg, SynthConfig):
        cfg = seq_or_cfg
        scene = _build_scene(cfg)
        renderer = _Renderer(scene)
        f, h, w, fps = cfg.frames, cfg.height, cfg.width, cfg.fps
        K, meta = scene.K, _meta(cfg, scene)

        def frames() -> Iterator[SynthFrame]:
            for t in range(f):
                pose = _camera_pose(scene.camera, t)
                yield SynthFrame(*renderer.render(t, pose), pose)
    else:
        seq = seq_or_cfg
        f, h, w = seq.depth.shape
        fps, K, meta = float(seq.meta.get("fps", 10.0)), seq.K, seq.meta

        def frames() -> Iterator[SynthFrame]:
            for t in range(f):
                yield SynthFrame(seq.frames[t], seq.depth[t], seq.dynamic[t], seq.poses[t])
    with tempfile.TemporaryDirectory(prefix=".synth-", dir=out_dir) as tmp_dir, \
            atomic_path(out_dir / "video.mp4", suffix=".mp4") as video_tmp:
        depth = np.lib.format.open_memmap(Path(tmp_dir) / "depth.npy", "w+", np.float32, (f, h, w))
        dyn = np.lib.format.open_memmap(Path(tmp_dir) / "dynamic.npy", "w+", np.uint8, (f, h, w))
        poses = np.empty((f, 4, 4), np.float64)
        writer = cv2.VideoWriter(str(video_tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        if not writer.isOpened():
            raise DimdeError(f"cannot open an mp4v video writer for {w}x{h} in {out_dir}")
        try:
            for t, fr in enumerate(frames()):
                writer.write(np.ascontiguousarray(fr.frame))
                _write_png(out_dir / "frames" / f"{t:06d}.png", fr.frame)
                depth[t], dyn[t], poses[t] = fr.depth, fr.dynamic, fr.pose
                if progress is not None:
                    progress(1)
        finally:
            writer.release()
        depth.flush()
        dyn.flush()
        atomic_write_with(out_dir / "gt.npz", lambda p: np.savez_compressed(
            p, depth=depth, dynamic=dyn, K=np.asarray(K, np.float64), poses=poses), suffix=".npz")
        del depth, dyn
    atomic_write_text(out_dir / "meta.json", json.dumps(meta, indent=2))
    return out_dir


def _read_video(path: Path) -> np.ndarray:
    """All frames of a video as uint8 [F,H,W,3] BGR."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(f"cannot open video {path}")
    frames = []
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            frames.append(frame)
    finally:
        cap.release()
    if not frames:
        raise InputError(f"video {path} has no readable frames")
    return np.stack(frames)


def _read_frames(folder: Path) -> np.ndarray:
    """All PNG frames of a folder, in name order, as uint8 [F,H,W,3] BGR."""
    files = sorted(folder.glob("*.png"))
    images = []
    for p in files:
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(f"cannot read frame {p}")
        images.append(img)
    if not images:
        raise InputError(f"no PNG frames in {folder}")
    if len({im.shape for im in images}) != 1:
        raise InputError(f"frames in {folder} differ in size")
    return np.stack(images)


def read_sequence(path: str | Path) -> Sequence:
    """Read a ground-truth sequence folder (frames/ if present, else video.mp4; gt.npz; meta.json)."""
    path = Path(path)
    if not path.is_dir():
        raise InputError(f"sequence folder {path} does not exist or is not a folder")
    gt_path = path / "gt.npz"
    if not gt_path.is_file():
        raise InputError(f"{path} is not a ground-truth sequence: gt.npz is missing")
    try:
        with np.load(gt_path, allow_pickle=False) as gt:
            missing = [k for k in ("depth", "dynamic", "K", "poses") if k not in gt.files]
            if missing:
                raise InputError(f"{gt_path} lacks {', '.join(missing)}")
            depth, dyn = gt["depth"].astype(np.float32), gt["dynamic"].astype(np.uint8)
            K, poses = gt["K"].astype(np.float64), gt["poses"].astype(np.float64)
    except InputError:
        raise
    except Exception as exc:  # a truncated or foreign file
        raise InputError(f"cannot read {gt_path}: {exc}") from None
    if depth.ndim != 3 or dyn.shape != depth.shape or K.shape != (3, 3) or poses.shape != (depth.shape[0], 4, 4):
        raise InputError(f"{gt_path} has inconsistent shapes: depth {depth.shape}, dynamic {dyn.shape}, "
                         f"K {K.shape}, poses {poses.shape}")
    meta: dict = {}
    if (path / "meta.json").is_file():
        try:
            meta = json.loads((path / "meta.json").read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise InputError(f"cannot read {path / 'meta.json'}: {exc}") from None
    if (path / "frames").is_dir() and any((path / "frames").glob("*.png")):
        frames = _read_frames(path / "frames")
    elif (path / "video.mp4").is_file():
        frames = _read_video(path / "video.mp4")
    else:
        raise InputError(f"{path} has neither frames/*.png nor video.mp4")
    if frames.shape[:3] != depth.shape:
        raise InputError(f"{path}: frames {frames.shape[:3]} do not match the ground truth {depth.shape}")
    return Sequence(frames=frames, depth=depth, dynamic=dyn, K=K, poses=poses, meta=meta)
