"""Checkpoints: the one reader every command uses (torch's weights-only unpickler, so no pickled code
runs) and the weights-only copy that is committed (`python -m dimde_models.checkpoint IN.pt OUT.pt`)."""
from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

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


if __name__ == "__main__":  # python -m dimde_models.checkpoint IN.pt OUT.pt
    import sys

    if len(sys.argv) != 3:
        sys.exit("usage: python -m dimde_models.checkpoint IN.pt OUT.pt  (weights-only float16 copy)")
    try:
        print(f"wrote {sys.argv[2]} ({write_slim(sys.argv[1], sys.argv[2]) / 1e6:.1f} MB)")
    except DimdeError as exc:
        sys.exit(f"error: {exc}")
