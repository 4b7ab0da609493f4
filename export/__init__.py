"""DI-MDE exporter: checkpoint -> verified ONNX model bundle (three graphs + manifest.json), fp16/int8."""
from __future__ import annotations

from .exporter import ExportOptions, LoadedCheckpoint, export_bundle, load_checkpoint
from .parity import ParityTolerance, error_stats

__all__ = ["ExportOptions", "LoadedCheckpoint", "ParityTolerance", "error_stats", "export_bundle", "load_checkpoint"]
