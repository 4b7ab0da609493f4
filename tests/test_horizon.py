"""The road's vanishing point (horizon.py) and the road plane held to it (ground.GroundScale.step)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from dimde_infer import camera
from dimde_infer.errors import DimdeError
from dimde_infer.ground import GroundConfig, GroundScale
from dimde_infer.motion.config import EgoMotion
from dimde_infer.horizon import HorizonConfig, RoadDirection, road_direction
from dimde_synth import SynthConfig, generate


@pytest.mark.parametrize("pitch", [0.0, 3.0, -3.0])
def test_vanishing_point_recovers_the_camera_pitch(pitch: float) -> None:
    """Generator streets seen by a camera pitched down (+) or up (-): the road's direction points that
    many degrees above (or below) the optical axis, found from the frame's lines alone."""
    for seed in (1, 2):
        q = generate(SynthConfig(height=192, width=640, frames=1, seed=seed, scenario="static", camera_pitch=pitch))
        road = road_direction(cv2.cvtColor(q.frames[0], cv2.COLOR_BGR2GRAY), q.K, HorizonConfig())
        assert road is not None and road.support > 0.5
        assert road.pitch_deg() == pytest.approx(-pitch, abs=0.5)
        assert np.linalg.norm(road.direction) == pytest.approx(1.0)
        assert abs(road.point[0] - q.K[0, 2]) < 10                 # the road runs straight ahead


def test_no_vanishing_point_without_lines_or_when_off() -> None:
    K = camera.from_fov(192, 640, 70.0)
    assert road_direction(np.full((192, 640), 100, np.uint8), K, HorizonConfig()) is None
    q = generate(SynthConfig(height=192, width=640, frames=1, seed=1, scenario="static"))
    grey = cv2.cvtColor(q.frames[0], cv2.COLOR_BGR2GRAY)
    assert road_direction(grey, q.K, HorizonConfig(enabled=False)) is None
    assert road_direction(grey, q.K, HorizonConfig(max_pitch=-1.0)) is None   # nothing is level enough
    with pytest.raises(DimdeError, match="horizon config"):
        HorizonConfig(min_support=0.0)


def _level_road(K: np.ndarray, h: int, w: int) -> np.ndarray:
    """Depth float32 [h, w] (metres) of a level road 1.65 m below the camera, 80 m above the horizon."""
    v = np.mgrid[0:h, 0:w][0].astype(np.float64)
    ray = (v - K[1, 2]) / K[1, 1]
    return np.minimum(np.where(ray > 1e-3, 1.65 / np.maximum(ray, 1e-3), 80.0), 80.0).astype(np.float32)


def test_plane_held_to_the_road_direction_and_free_when_none_contains_it() -> None:
    """The road's direction along the optical axis: the plane contains it (level) and the record says
    so; a direction pitched 9 degrees that no plane in this depth contains: the free fit, recorded."""
    K = camera.from_fov(96, 320, 80.0)
    depth = _level_road(K, 96, 320)
    ahead = RoadDirection(point=(K[0, 2], K[1, 2]), direction=np.array([0.0, 0.0, 1.0]), support=1.0, segments=9)
    rec, scale = GroundScale(GroundConfig(camera_height=1.65)).step(depth, K, None, ahead, None)
    assert rec["found"] and rec["travel"] and rec["travel_source"] == "vanishing_point"
    assert rec["vanishing_point"] == [round(K[0, 2], 2), round(K[1, 2], 2)]
    assert abs(rec["normal"][2]) < 1e-9 and scale == pytest.approx(1.0, rel=0.02)
    a = np.radians(9.0)
    steep = RoadDirection(point=(0.0, 0.0), direction=np.array([0.0, np.sin(a), np.cos(a)]), support=1.0, segments=9)
    rec, _ = GroundScale(GroundConfig(camera_height=1.65, fallback_tol=None)).step(depth, K, None, steep, None)
    assert rec["found"] and not rec["travel"] and rec["travel_source"] is None
    assert rec["normal"][1] == pytest.approx(1.0, abs=1e-3)


def test_a_sideways_ego_travel_is_not_a_road_and_the_fit_goes_free() -> None:
    """An essential-matrix pose that slid sideways (travel 45 degrees off the axis) is no road direction:
    the plane is fitted free, not forced to contain it; a travel along the axis is used."""
    K = camera.from_fov(96, 320, 80.0)
    depth = _level_road(K, 96, 320)
    c = np.sqrt(0.5)
    sideways = EgoMotion(mode="essential", used=True, R=np.eye(3), t=np.array([c, 0.0, c]))
    rec, _ = GroundScale(GroundConfig(camera_height=1.65)).step(depth, K, None, None, sideways)
    assert rec["found"] and rec["travel_source"] is None and not rec["travel"]
    ahead = EgoMotion(mode="essential", used=True, R=np.eye(3), t=np.array([0.0, 0.0, -1.0]))
    rec, _ = GroundScale(GroundConfig(camera_height=1.65)).step(depth, K, None, None, ahead)
    assert rec["found"] and rec["travel_source"] == "ego_motion"
    rec, _ = GroundScale(GroundConfig(camera_height=1.65, use_travel=False)).step(depth, K, None, None, ahead)
    assert rec["found"] and rec["travel_source"] is None
    with pytest.raises(DimdeError, match="max_roll"):
        GroundConfig(max_roll=-1.0)
