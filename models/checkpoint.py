"""The one checkpoint reader every command uses: torch's weights-only unpickler, so no pickled code runs."""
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
    return ckpt
