"""`dimde-synth`: render a synthetic driving sequence with exact ground truth (thin wrapper of dimde_synth)."""
from __future__ import annotations

import sys
from pathlib import Path

import click

from dimde_cli.common import COMMAND_SETTINGS
from dimde_infer.errors import DimdeError
from dimde_infer.imaging import parse_size
from dimde_synth import (LAYOUTS, SCENARIOS, SPEEDS, SynthConfig, fx_ratio_for_fov, random_camera, scenario_descriptions,
                               write_sequence)
from dimde_synth.photos import load_photo_bank
from dimde_synth.road import MAX_CURVATURE, MAX_GRADE


def _scenario_help() -> str:
    """The scenario list for --help, one 'name: description' per entry."""
    return "; ".join(f"{k}: {v}" for k, v in scenario_descriptions().items())


def _synth_size(text: str) -> tuple[int, int]:
    """--size WxH -> (height, width) (dimde_infer.imaging.parse_size), even and >= 8 pixels (the video codec)."""
    h, w = parse_size(text)
    if w < 8 or h < 8 or w % 2 or h % 2:
        raise DimdeError(f"bad --size {text!r}: width and height must be even and >= 8 pixels")
    return h, w


@click.command("dimde-synth", **COMMAND_SETTINGS,
               help="Render a synthetic driving sequence (video.mp4, frames/, gt.npz with exact depth, "
                    "dynamic ids, K and poses, meta.json) into --out. Scenarios: " + _scenario_help())
@click.option("--out", "out", type=click.Path(path_type=Path), help="Output folder (created; must be empty "
              "unless --force).")
@click.option("--scenario", default="mixed", show_default=True, help="Scenario name (see --list-scenarios).")
@click.option("--seed", default=0, show_default=True, type=int, help="Random seed (same seed, same sequence).")
@click.option("--frames", "n_frames", default=30, show_default=True, type=int, help="Number of frames.")
@click.option("--size", default="640x192", show_default=True, help="Image size WxH in pixels.")
@click.option("--fps", default=10.0, show_default=True, type=float, help="Frame rate (frames per second).")
@click.option("--n-objects", type=int, default=None, help="Number of moving objects (default: from scenario).")
@click.option("--speed", type=str, default=None, help=f"Speed of all objects: {'|'.join(SPEEDS)} "
              "(default: from scenario).")
@click.option("--object-class", default="mixed", show_default=True,
              help="vehicle|pedestrian|animal|mixed (mixed: from scenario).")
@click.option("--camera-speed", default=0.8, show_default=True, type=float, help="Camera speed, metres per frame.")
@click.option("--lighting", default=1.0, show_default=True, type=float, help="Global brightness gain.")
@click.option("--camera-height", default=1.65, show_default=True, type=float, help="Camera height above the road, metres.")
@click.option("--fov", default=None, type=float,
              help="Horizontal field of view, degrees (default: KITTI-like fx = 0.58 W, about 81 degrees).")
@click.option("--camera-pitch", default=0.0, show_default=True, type=float, help="Mean camera pitch, degrees (+: down).")
@click.option("--random-camera", "random_camera_", is_flag=True,
              help="Draw camera height, FOV, pitch, speed and lighting from the training ranges (by --seed); "
                   "overrides those options.")
@click.option("--layout", default="street", show_default=True, type=click.Choice(LAYOUTS),
              help="street: a near-continuous row of buildings on both sides; varied: rows, rows set far back "
                   "or open ground per side, cross streets, a backdrop 40-200 m away (training data).")
@click.option("--shadows", is_flag=True,
              help="Buildings, poles and moving objects cast sun shadows on the ground (ambient light only "
                   "there); depth and object ids are unchanged.")
@click.option("--photos", multiple=True, type=str,
              help="Real-photo detail textures: an image, a video or a folder of images whose tiles modulate the "
                   "surfaces' procedural colour (ground from the photos' lower rows); repeatable. Depth and "
                   "object ids are unchanged.")
@click.option("--parked-cars", default=0.0, show_default=True, type=float,
              help="Cars parked along both curbs (static): each side fills a share of its 6 m curb slots drawn "
                   "in 0..SHARE (0: none, 1: up to every slot).")
@click.option("--curve", default=0.0, show_default=True, type=float,
              help="The road bends: its curvature (1/m, left or right) is drawn in -CURVE..CURVE by --seed; "
                   f"at most {MAX_CURVATURE:g} (a {1 / MAX_CURVATURE:.0f} m radius; the sign is drawn too); 0: straight.")
@click.option("--grade", default=0.0, show_default=True, type=float,
              help="The road's grade changes ahead: a rise per metre (up or down) drawn in -GRADE..GRADE by --seed, "
                   f"reached over a vertical curve; at most {MAX_GRADE:g} (the sign is drawn too); 0: flat.")
@click.option("--force", is_flag=True, help="Overwrite a non-empty output folder.")
@click.option("--list-scenarios", is_flag=True, help="List the scenarios and exit.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
@click.option("--debug", is_flag=True, help="Show tracebacks for errors.")
def main(out: Path | None, scenario: str, seed: int, n_frames: int, size: str, fps: float,
         n_objects: int | None, speed: str | None, object_class: str, camera_speed: float, lighting: float,
         camera_height: float, fov: float | None, camera_pitch: float, random_camera_: bool, layout: str, shadows: bool,
         photos: tuple[str, ...], parked_cars: float, curve: float, grade: float, force: bool, list_scenarios: bool,
         no_progress: bool, debug: bool) -> None:
    """Entry point of dimde-synth."""
    if list_scenarios:
        for name, text in scenario_descriptions().items():
            click.echo(f"{name:14s} {text}")
        return
    try:
        if out is None:
            raise DimdeError("--out DIR is required (or --list-scenarios)")
        if scenario not in SCENARIOS:
            raise DimdeError(f"unknown scenario {scenario!r}; choose one of: {', '.join(SCENARIOS)}")
        height, width = _synth_size(size)
        if any(not p.strip() for p in photos):
            raise DimdeError("--photos needs a file or folder path, got an empty one")
        if not 0.0 <= parked_cars <= 1.0:          # (nan fails too)
            raise DimdeError(f"--parked-cars must be a share in 0..1, got {parked_cars}")
        if not 0.0 <= curve <= MAX_CURVATURE:
            raise DimdeError(f"--curve must be a curvature in 0..{MAX_CURVATURE:g} 1/m (a radius of at least "
                             f"{1 / MAX_CURVATURE:.0f} m), got {curve}")
        if not 0.0 <= grade <= MAX_GRADE:
            raise DimdeError(f"--grade must be a rise per metre in 0..{MAX_GRADE:g}, got {grade}")
        if fov is not None and not 5.0 <= fov <= 170.0:
            raise DimdeError(f"--fov must be in 5..170 degrees, got {fov}")
        camera = {"camera_speed": camera_speed, "lighting": lighting, "camera_height": camera_height,
                  "camera_pitch": camera_pitch, "fx_ratio": 0.58 if fov is None else fx_ratio_for_fov(fov)}
        if random_camera_:
            camera = random_camera(seed)
        cfg = SynthConfig(height=height, width=width, frames=n_frames, fps=fps, seed=seed, scenario=scenario,
                          n_objects=n_objects, speed=speed, object_class=object_class, layout=layout, shadows=shadows,
                          photos=tuple(photos), parked_cars=parked_cars, curve=curve, grade=grade,
                          **camera)
        if cfg.photos:
            load_photo_bank(cfg.photos)       # a bad source fails here, before the output folder exists
        from tqdm import tqdm
        bars: list[tqdm] = []

        def progress(n: int) -> None:
            if not bars:                      # opened on the first frame, after the folder checks
                bars.append(tqdm(total=cfg.frames, unit="frame", desc="dimde-synth", disable=no_progress))
            bars[0].update(n)

        try:
            write_sequence(cfg, out, overwrite=force, progress=progress)
        finally:
            for bar in bars:
                bar.close()
        click.echo(f"wrote {cfg.frames} frames ({width}x{height}, scenario {scenario}, seed {seed}) to {out}")
    except (DimdeError, OSError) as exc:
        if debug:
            raise
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
