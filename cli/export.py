"""`dimde-export CHECKPOINT`: write a verified ONNX model bundle (thin wrapper over dimde_export)."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import click

from dimde_cli.common import COMMAND_SETTINGS, debug_option, handle_errors
from dimde_infer.errors import DimdeError


def _summary(out: Path) -> str:
    """One line per graph (file size, params, GFLOPs) plus the worst parity figure of a bundle."""
    from dimde_infer.bundle import load_manifest

    m = load_manifest(out)
    lines = [f"bundle written: {out}"]
    for name, g in m.graphs.items():
        lines.append(f"  {name:<12} {m.precision.get(name, '?'):<5} {(g.size_bytes or 0) / 1e6:7.2f} MB  "
                     f"{g.params or 0:>10,} params  {g.gflops or 0:7.3f} GFLOPs")
    worst = m.parity.get("worst", {})
    lines.append(f"  parity ({m.parity.get('precision')}): worst max rel {worst.get('max_rel', float('nan')):.2e} "
                 f"at {worst.get('where', '?')}")
    if "int8_depth_error" in m.parity:
        e = m.parity["int8_depth_error"]
        lines.append(f"  int8 depth error vs fp32: median {e['median_rel']:.2e}, p99 {e['p99_rel']:.2e}")
    lines.append(f"  export time {m.export.get('time_s', {}).get('total', float('nan')):.1f} s")
    return "\n".join(lines)


@click.command("dimde-export", **COMMAND_SETTINGS)
@click.argument("checkpoint", type=click.Path(path_type=Path))
@click.option("--out", "out_dir", type=click.Path(path_type=Path), default=None,
              help="Bundle folder (default: <checkpoint stem>_bundle next to the checkpoint).")
@click.option("--height", type=int, default=192, show_default=True, help="Net input height (pixels, multiple of 32).")
@click.option("--width", type=int, default=640, show_default=True, help="Net input width (pixels, multiple of 32).")
@click.option("--opset", type=int, default=13, show_default=True, help="ONNX opset (13 parses on TensorRT 8.2 / TX2).")
@click.option("--fp16", is_flag=True, help="Float16 weights/activations, float32 inputs/outputs.")
@click.option("--int8", is_flag=True, help="Static QDQ int8 (uint8 activations, int8 per-channel weights).")
@click.option("--calibration", type=click.Path(path_type=Path), default=None,
              help="Folder of frames or a video for int8 calibration (default: generator frames).")
@click.option("--calibration-frames", type=int, default=8, show_default=True, help="Frames used for int8 calibration.")
@click.option("--dynamic-size", is_flag=True, help="Height and width as dynamic axes (checked at two sizes).")
@click.option("--force", is_flag=True, help="Replace an existing output folder (only after the new bundle passed).")
@click.option("--name", default=None, help="Bundle name in the manifest (default: the checkpoint's stem).")
@click.option("--parity-tol", type=click.FloatRange(min=0.0, min_open=True), default=None,
              help="Largest accepted parity error, relative to each output's range (default: 1e-4 fp32, "
                   "1e-2 fp16). A trained net can round a little worse in onnxruntime than in PyTorch.")
@debug_option
@handle_errors
def main(checkpoint: Path, out_dir: Path | None, height: int, width: int, opset: int, fp16: bool, int8: bool,
         calibration: Path | None, calibration_frames: int, dynamic_size: bool, force: bool, name: str | None,
         parity_tol: float | None, debug: bool) -> None:
    """Export CHECKPOINT (a dimde-train .pt) to static_net.onnx, dynamic_net.onnx, iebins_step.onnx + manifest.json."""
    from dimde_export import ExportOptions, ParityTolerance, export_bundle

    if fp16 and int8:
        raise DimdeError("--fp16 and --int8 exclude each other")
    if int8 and parity_tol is not None:
        raise DimdeError("--parity-tol gates fp32 and fp16 bundles; int8 parity is reported, not gated")
    precision = "fp16" if fp16 else "int8" if int8 else "fp32"
    tolerance = ParityTolerance() if parity_tol is None else replace(ParityTolerance(), **{precision: parity_tol})
    opts = ExportOptions(height=height, width=width, opset=opset, precision=precision,
                         calibration=calibration, calibration_frames=calibration_frames, dynamic_size=dynamic_size,
                         force=force, name=name, tolerance=tolerance)
    out = export_bundle(checkpoint, out_dir, opts)
    click.echo(_summary(out))


if __name__ == "__main__":  # pragma: no cover
    main()
