"""DI-MDE runtime: monocular video depth with motion masks, IEBins refinement and dynamic scale alignment.

Needs numpy, OpenCV and onnxruntime only; this package never imports torch.

    from dimde_infer import DepthEngine, EngineConfig
    engine = DepthEngine("path/to/bundle", EngineConfig(iterations=5))
    result = engine.run(frame_bgr)          # result.depth: float32 [H, W] metres
"""
from .bundle import Bundle, create_sessions, load_bundle
from .engine import DepthEngine, EngineConfig, FrameResult, ObjectInfo
from .errors import BundleError, DimdeError, InputError
from .pipeline import InferOptions, parse_intrinsics, run_video
from .sources import Frame, SourceOptions, StreamBrokenError, open_source

__all__ = [
    "Bundle", "BundleError", "DepthEngine", "DimdeError", "EngineConfig", "Frame", "FrameResult",
    "InferOptions", "InputError", "ObjectInfo", "SourceOptions", "StreamBrokenError", "create_sessions",
    "load_bundle", "open_source", "parse_intrinsics", "run_video",
]
