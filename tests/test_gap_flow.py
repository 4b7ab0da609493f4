"""The gap pair's flow (EngineConfig.mask_gap 2): composed from the pair flows the engine already has, or a
DIS pass of its own; the frame chain's bookkeeping of those flows."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dimde_infer import DepthEngine, DimdeError, EngineConfig
from dimde_infer.motion import compute_flow, MotionConfig
from dimde_infer.motion.chain import FrameChain
from dimde_infer.motion.flow import compose_flows, to_gray


def test_composed_flow_follows_each_pair_flow_from_where_the_last_one_landed() -> None:
    """f(x) = f0(x) + f1(x + f0(x)): exact for a constant then a linear field (bilinear sampling)."""
    h, w = 40, 60
    gy, gx = np.mgrid[0:h, 0:w].astype(np.float32)
    f0 = np.dstack([np.full((h, w), 1.5, np.float32), np.full((h, w), -0.5, np.float32)])
    f1 = np.dstack([0.05 * gx, 0.02 * gy]).astype(np.float32)
    got = compose_flows([f0, f1])
    want = np.dstack([1.5 + 0.05 * (gx + 1.5), -0.5 + 0.02 * (gy - 0.5)])
    inner = (slice(2, h - 2), slice(2, w - 2))          # the edges are held where x + f0 leaves the grid
    np.testing.assert_allclose(got[inner], want[inner], atol=1e-4)
    np.testing.assert_array_equal(compose_flows([f1]), f1)


def test_the_chain_holds_the_pair_flows_of_the_images_it_holds() -> None:
    imgs = [np.full((4, 4, 3), v, np.uint8) for v in range(6)]
    flows = [np.full((4, 4, 2), v, np.float32) for v in range(6)]   # flows[k]: image k into image k - 1
    chain = FrameChain()
    assert chain.step(None, imgs[0], 2) is None and chain.pair_flows() is None
    for k in range(1, 4):
        back = chain.step(imgs[k - 1], imgs[k], 2)
        chain.add_flow(flows[k])
        assert back is (imgs[k - 2] if k >= 2 else None)
        got = chain.pair_flows()
        want = [flows[k]] if k == 1 else [flows[k], flows[k - 1]]     # newest first
        assert got is not None and [int(f[0, 0, 0]) for f in got] == [int(f[0, 0, 0]) for f in want]
    assert chain.step(imgs[1], imgs[4], 2) is None and chain.pair_flows() is None     # a jump starts afresh
    chain.add_flow(flows[4])
    assert chain.pair_flows() is None          # one image held: no pair


@pytest.mark.parametrize("how", ["composed", "estimated"])
def test_the_engine_gap_pair_flow_is_the_one_configured(tiny_bundle: Path, moving_frames: list, how: str) -> None:
    """Composed: the t -> t-1 flow followed by the t-1 -> t-2 one, as compose_flows gives them; estimated:
    DIS on frames t and t - 2 (motion size)."""
    eng = DepthEngine(tiny_bundle, EngineConfig(threads=1, mask_gap=2, gap_flow=how))
    fronts = []
    for f in moving_frames[:3]:
        p = eng.prepare(f)
        fronts.append(p)
        eng.infer(p)
    last = fronts[2]
    assert last.gap_front is not None and last.gap_motion_image is not None
    if how == "composed":
        want = compose_flows([fronts[2].front.flow, fronts[1].front.flow])
    else:
        want = compute_flow(to_gray(fronts[0].motion_image), to_gray(fronts[2].motion_image), MotionConfig())
    np.testing.assert_allclose(last.gap_front.flow, want, atol=1e-5)
    assert not np.allclose(last.gap_front.flow, fronts[2].front.flow)


def test_an_unknown_gap_flow_is_refused(tiny_bundle: Path) -> None:
    with pytest.raises(DimdeError, match="gap flow"):
        DepthEngine(tiny_bundle, EngineConfig(gap_flow="chained"))
