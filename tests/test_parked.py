"""Parked cars of the generator (SynthConfig.parked_cars): static vehicles by the curbs, in the ground truth."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from click.testing import CliRunner

from dimde_cli.synth import main as synth_main
from dimde_infer.errors import DimdeError
from dimde_synth import ROAD_HALF, generate, read_sequence
from dimde_synth.scene import _build_scene, _footprint_half, _overlaps
from test_synth import depth_agrees, reproject, small


def test_parked_cars_are_static_and_reproject() -> None:
    """Parked cars are dynamic id 0 and follow the camera motion exactly, like every static surface."""
    cfg = small(scenario="static", frames=3, seed=2, parked_cars=1.0, height=96, width=320)
    seq = generate(cfg)
    assert seq.meta["parked_cars"] > 4 and seq.meta["n_objects"] == 0
    assert not seq.dynamic.any()
    plain = generate(dataclasses.replace(cfg, parked_cars=0.0))
    assert plain.meta["parked_cars"] == 0
    changed = np.abs(seq.depth - plain.depth) > 0.05 * plain.depth
    assert changed.mean() > 0.02                  # the cars are in the depth, not only in the colours
    for t in range(2):
        inside, u1, v1, z1 = reproject(seq, t)
        ok = depth_agrees(seq, t, inside, u1, v1, z1)
        assert ok[changed[t] & inside].mean() > 0.8    # the cars' pixels move as static points do


def test_parked_cars_stand_by_the_curb_and_block_no_mover() -> None:
    """Every parked car stands on the road inside the curb, off the camera's lane, and no moving object's
    track runs through one."""
    for seed in range(12):
        scene = _build_scene(small(scenario="targets10", frames=8, seed=seed, parked_cars=1.0))
        parked = [b for b in scene.boxes if b.info.get("parked")]
        movers = [b for b in scene.boxes if b.dyn_id > 0]
        assert parked and movers
        for i, b in enumerate(parked):
            fp = _footprint_half(b.half, b.yaw)
            still = np.array(b.centre0)[None]
            assert not any(_overlaps((still, fp), (np.array(o.centre0)[None], _footprint_half(o.half, o.yaw)), 0.3)
                           for o in parked[i + 1:]), "two parked cars touch"
            assert ROAD_HALF - 2.9 < abs(b.centre0[0]) - fp[0] and abs(b.centre0[0]) + fp[0] < ROAD_HALF
            assert b.centre0[1] == pytest.approx(-b.half[1]) and b.velocity == (0.0, 0.0, 0.0)
        frames = np.arange(8, dtype=np.float64)[:, None]
        for m in movers:
            track = np.array(m.centre0)[None] + frames * np.array(m.velocity)[None]
            for b in parked:
                still = np.repeat(np.array(b.centre0)[None], 8, 0)
                assert not _overlaps((track, _footprint_half(m.half, m.yaw)), (still, _footprint_half(b.half, b.yaw)), 0.0)


def test_parked_cars_option_and_bad_values(tmp_path) -> None:
    """dimde-synth --parked-cars records the count in meta.json; a share outside 0..1 is one line and exit 2."""
    res = CliRunner().invoke(synth_main, ["--out", str(tmp_path / "s"), "--frames", "2", "--size", "64x32",
                                          "--parked-cars", "0.7", "--seed", "4", "--no-progress"])
    assert res.exit_code == 0, res.output
    meta = read_sequence(tmp_path / "s").meta
    assert meta["config"]["parked_cars"] == 0.7 and meta["parked_cars"] > 0
    res = CliRunner().invoke(synth_main, ["--out", str(tmp_path / "t"), "--parked-cars", "1.5", "--no-progress"])
    assert res.exit_code == 2 and "--parked-cars must be a share in 0..1" in res.output and not (tmp_path / "t").exists()
    with pytest.raises(DimdeError):
        small(parked_cars=-0.1)
