"""Checkpoints: the one reader every command uses (torch's weights-only unpickler, so no pickled code
runs) and the weights-only copy that is committed (`python -m dimde_models.checkpoint IN.pt OUT.pt`)."""
from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from dimde_infer.errors import DimdeError

CHECKPOINT_FORMAT = "dimde-checkpoint/1"


def _safe_globals() -> list[Any]:
    """Plain-data NumPy types older dimde checkpoints hold (their RNG state), allowed beside tensors."""
    core = getattr(np, "_core", None) or np.core
    items: list[Any] = [core.multiarray._reconstruct, core.multiarray.scalar, np.ndarray, np.dtype]
    items += [getattr(np.dtypes, n) for n in dir(np.dtypes) if n.endswith("DType")]
    return items


def read_checkpoint(path: str | Path, device: str = "cpu") -> dict[str, Any]:
    """A dimde checkpoint dict read without running pickled code; DimdeError naming the file otherwise."""
    path = Path(path)
    if not path.exists():
        raise DimdeError(f"{path}: no such file (checkpoint not found)")
    if not path.is_file():
        raise DimdeError(f"{path}: not a file")
    try:
        with torch.serialization.safe_globals(_safe_globals()):
            ckpt = torch.load(path, map_location=device, weights_only=True)
    except PermissionError:
        raise DimdeError(f"{path}: permission denied") from None
    except Exception as exc:  # torch raises many types for a non-checkpoint file
        code = isinstance(exc, pickle.UnpicklingError) and "global" in str(exc).lower()
        kind = ("holds objects other than tensors, numbers and strings; refusing to load it (only weights-only "
                "checkpoints are read)") if code else f"is not a torch checkpoint ({type(exc).__name__})"
        raise DimdeError(f"{path}: {kind}") from None
    if not isinstance(ckpt, dict):
        raise DimdeError(f"{path}: not a dimde checkpoint (top level is a {type(ckpt).__name__}, not a dict)")
    fmt = ckpt.get("format", CHECKPOINT_FORMAT)
    if fmt != CHECKPOINT_FORMAT:
        raise DimdeError(f"{path}: checkpoint format {fmt!r} is not {CHECKPOINT_FORMAT!r}")
    return _widen(ckpt)


NETS = ("static_net", "dynamic_net", "iebins_head", "pose_net")
SLIM_DROP = ("optimizer", "rng")


def slim(ckpt: dict[str, Any]) -> dict[str, Any]:
    """A weights-only copy of a checkpoint for the repository: the four nets' weights in float16 (read
    back as float32 by `read_checkpoint`), config, training record; no optimiser state, no RNG."""
    out = {k: v for k, v in ckpt.items() if k not in SLIM_DROP and k not in NETS}
    for name in NETS:
        if name in ckpt:
            out[name] = {k: v.half() if v.is_floating_point() else v for k, v in ckpt[name].items()}
    out["weights_dtype"] = "float16"
    return out


def _widen(ckpt: dict[str, Any]) -> dict[str, Any]:
    """Float16 weights of a slim checkpoint back to float32 (in place)."""
    if ckpt.get("weights_dtype") == "float16":
        for name in NETS:
            if isinstance(ckpt.get(name), dict):
                ckpt[name] = {k: v.float() if v.is_floating_point() else v for k, v in ckpt[name].items()}
    return ckpt


def write_slim(src: str | Path, dst: str | Path) -> int:
    """Write the weights-only copy of checkpoint src to dst (atomically); returns its size in bytes."""
    from dimde_infer.atomic import atomic_path

    with atomic_path(Path(dst), suffix=".pt") as tmp:
        torch.save(slim(read_checkpoint(src)), tmp)
    return Path(dst).stat().st_size


def average(paths: list[str | Path]) -> dict[str, Any]:
    """Weight average of checkpoints of one run (Izmailov et al. 2018, "Averaging weights leads to wider
    optima": snapshots of a constant-learning-rate run, averaged): float tensors (BN running statistics
    included) averaged in float32, integer ones (BN step counts) taken from the last; the last's
    config, step and data record, with `averaged_steps` listing the steps that went in."""
    if len(paths) < 2:
        raise DimdeError("averaging needs at least two checkpoints")
    ckpts = [_widen(read_checkpoint(p)) for p in paths]
    if any(c.get("config") != ckpts[0].get("config") for c in ckpts):
        raise DimdeError("the checkpoints have different model configs; average snapshots of one run only")
    cams = [None if c.get("intrinsics_norm") is None else np.asarray(c["intrinsics_norm"], np.float64) for c in ckpts]
    if any((k is None) != (cams[0] is None) or (k is not None and not np.allclose(k, cams[0], rtol=0.01))
           for k in cams):
        # the runtime's focal fit shows every camera at the recorded one: an average must record one camera
        raise DimdeError("the checkpoints were trained for different cameras (intrinsics_norm, or one records "
                         "none); average snapshots of one run, or checkpoints recording the same camera")
    out = dict(ckpts[-1])
    for name in NETS:
        dicts = [c.get(name) for c in ckpts]
        if not all(isinstance(d, dict) for d in dicts):
            continue
        if any(d.keys() != dicts[0].keys() or any(d[k].shape != dicts[0][k].shape for k in d) for d in dicts):
            raise DimdeError(f"{name}: the checkpoints hold different nets; average snapshots of one run only")
        out[name] = {k: (torch.stack([d[k].float() for d in dicts]).mean(0) if v.is_floating_point() else v)
                     for k, v in dicts[-1].items()}
    out.pop("weights_dtype", None)
    out["averaged_steps"] = [int(c.get("step", -1)) for c in ckpts]
    return out


def write_average(srcs: list[str | Path], dst: str | Path) -> int:
    """Write the weights-only float16 average of checkpoints srcs to dst (atomically); its size in bytes."""
    from dimde_infer.atomic import atomic_path

    avg = slim(average(srcs))
    with atomic_path(Path(dst), suffix=".pt") as tmp:
        torch.save(avg, tmp)
    return Path(dst).stat().st_size


if __name__ == "__main__":
    # python -m dimde_models.checkpoint IN.pt OUT.pt                     weights-only float16 copy
    # python -m dimde_models.checkpoint --average A.pt B.pt ... OUT.pt   their weight average, as above
    import sys

    args = sys.argv[1:]
    try:
        if len(args) >= 4 and args[0] == "--average":
            print(f"wrote {args[-1]} ({write_average(args[1:-1], args[-1]) / 1e6:.1f} MB)")
        elif len(args) == 2:
            print(f"wrote {args[1]} ({write_slim(args[0], args[1]) / 1e6:.1f} MB)")
        else:
            sys.exit("usage: python -m dimde_models.checkpoint IN.pt OUT.pt  (weights-only float16 copy)\n"
                     "       python -m dimde_models.checkpoint --average A.pt B.pt [...] OUT.pt")
    except DimdeError as exc:
        sys.exit(f"error: {exc}")


# TrainConfig keys that steer the run, not what it learns: a resumed run may change them
RUN_CONTROL = {"epochs", "ckpt_every", "snapshot_every", "log_every", "num_workers", "num_threads", "max_minutes"}
# what a checkpoint written before a key existed did (keys are dotted paths into TrainConfig.to_dict)
LEGACY = {"pose_scale": 1.0, "loss.photo_scales": 4, "motion.corner_texture": 0.0, "augment.stretch_prob": 0.0,
          "stream.slots": 0, "amp": "off", "loss.ssim_grey": False, "loss.sup_object_weight": 1.0,
          "aspects.squash": False, "loss.scale_keeps_shape": False,
          "loss.scale_align.foot_horizon": False}


def _flat(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dict -> {"a.b": value}."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def recipe_difference(saved: Mapping[str, Any], now: Mapping[str, Any]) -> str | None:
    """The first training setting (not a run-control one) in which a checkpoint's train_config differs
    from `now` (TrainConfig.to_dict()): 'key: saved vs now', or None; keys the checkpoint predates count
    as their LEGACY value."""
    then, cur = _flat(saved), _flat(now)
    for key in sorted(cur):
        if key.split(".")[0] in RUN_CONTROL:
            continue
        old = then.get(key, LEGACY.get(key, cur[key]))
        if old != cur[key]:
            return f"{key}: {old} (checkpoint) vs {cur[key]} (this run)"
    return None


def numpy_rng_state() -> dict[str, Any]:
    """NumPy's legacy global generator state as tensors and plain numbers (loadable with weights_only=True)."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {"name": str(name), "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)), "pos": int(pos),
            "has_gauss": int(has_gauss), "cached": float(cached)}


def set_numpy_rng_state(state: Mapping[str, Any]) -> None:
    """Inverse of `numpy_rng_state`."""
    np.random.set_state((state["name"], state["keys"].numpy().astype(np.uint32), state["pos"],
                         state["has_gauss"], state["cached"]))
