"""DI-MDE runtime: monocular video depth with motion masks, IEBins refinement and dynamic scale alignment.

Needs numpy, OpenCV and onnxruntime only; this package never imports torch.

    from dimde_infer import DepthEngine, EngineConfig
    engine = DepthEngine("path/to/bundle", EngineConfig(iterations=5))
    result = engine.run(frame_bgr)          # result.depth: float32 [H, W] metres

The names below load on first use, so `import dimde_infer.errors` (used by the training side) does
not pull in onnxruntime.
"""
from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Bundle": "bundle", "create_sessions": "bundle", "load_bundle": "bundle",
    "DepthEngine": "engine", "EngineConfig": "engine", "FrameResult": "engine", "ObjectInfo": "objects",
    "BundleError": "errors", "DimdeError": "errors", "InputError": "errors",
    "InferOptions": "pipeline", "parse_intrinsics": "pipeline", "run_video": "pipeline",
    "UserIntrinsics": "camera", "read_intrinsics": "camera",
    "Frame": "sources", "SourceOptions": "sources", "StreamBrokenError": "sources", "open_source": "sources",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    """Import the submodule that defines `name` on first access (PEP 562)."""
    if name not in _EXPORTS:
        raise AttributeError(f"module 'dimde_infer' has no attribute {name!r}")
    return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)


def __dir__() -> list[str]:
    """Public names, for tab completion."""
    return __all__
