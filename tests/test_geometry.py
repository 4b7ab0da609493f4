"""View synthesis: back-projection/projection, warping with identity and ground-truth poses."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dimde_synth import SynthConfig, generate  # noqa: E402
from dimde_models.geometry import (BackprojectDepth, Project3D, invert_transform, project_depth, relative_pose,  # noqa: E402
                                   warp)
from dimde_models.layers import pose_to_matrix  # noqa: E402

pytestmark = pytest.mark.torch


def _k(h: int, w: int) -> torch.Tensor:
    """KITTI-like pixel intrinsics [1, 3, 3]."""
    return torch.tensor([[[0.58 * w, 0.0, 0.5 * w], [0.0, 1.92 * h, 0.5 * h], [0.0, 0.0, 1.0]]])


def _rgb(frame_bgr: np.ndarray) -> torch.Tensor:
    """BGR uint8 [H, W, 3] -> RGB float [1, 3, H, W] in [0, 1]."""
    rgb = cv2.cvtColor(frame_bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
    return torch.from_numpy(rgb.transpose(2, 0, 1))[None]


def test_backproject_then_project_is_identity_on_pixels():
    h, w = 8, 12
    k = _k(h, w)
    depth = torch.rand(1, 1, h, w) * 20 + 1
    pts = BackprojectDepth(h, w)(depth, torch.inverse(k))
    assert pts.shape == (1, 4, h * w)
    assert torch.allclose(pts[:, 2].reshape(1, 1, h, w), depth, atol=1e-4)
    xy, z = Project3D(h, w)(pts, k, torch.eye(4)[None])
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                            indexing="ij")
    assert torch.allclose(xy[0, ..., 0], xs, atol=1e-3) and torch.allclose(xy[0, ..., 1], ys, atol=1e-3)
    assert torch.allclose(z, depth, atol=1e-4)


def test_the_one_pass_projection_equals_backproject_then_project_with_gradients():
    """warp's geometry in one pass (D K R K^-1 p + K t) against the two modules, for a general pose."""
    from dimde_models.layers import pose_to_matrix

    h, w = 9, 14
    k = _k(h, w).double().repeat(2, 1, 1)
    k[1, 0, 0] *= 1.3
    t = pose_to_matrix(torch.tensor([[0.02, -0.05, 0.01], [0.1, 0.0, -0.03]]),
                       torch.tensor([[0.3, -0.1, 0.8], [-0.2, 0.05, 1.5]])).double()
    depth = (torch.rand(2, 1, h, w, dtype=torch.float64) * 30 + 2).requires_grad_()
    xy, z = project_depth(depth, t, k, torch.inverse(k))
    ref_xy, ref_z = Project3D(h, w)(BackprojectDepth(h, w).double()(depth, torch.inverse(k)), k, t)
    assert torch.allclose(xy, ref_xy, atol=1e-9) and torch.allclose(z, ref_z, atol=1e-9)
    (g,) = torch.autograd.grad((xy.sum() + z.sum()), depth)
    (g_ref,) = torch.autograd.grad((ref_xy.sum() + ref_z.sum()), depth)
    assert torch.allclose(g, g_ref, atol=1e-9)


def test_warp_with_identity_pose_reproduces_the_frame():
    h, w = 16, 24
    src = torch.rand(2, 3, h, w)
    depth = torch.rand(2, 1, h, w) * 30 + 0.5
    k = _k(h, w).expand(2, -1, -1)
    warped, valid = warp(src, depth, torch.eye(4).expand(2, -1, -1), k, torch.inverse(k))
    assert torch.allclose(warped, src, atol=1e-4)
    assert bool((valid == 1).all())


def test_warp_translation_shifts_by_the_expected_disparity():
    # X_src = X_tgt + t: a point at depth d moves fx * tx / d pixels to the right in the source.
    h, w = 10, 40
    k = torch.tensor([[[100.0, 0.0, 20.0], [0.0, 100.0, 5.0], [0.0, 0.0, 1.0]]])
    tgt = torch.rand(1, 3, h, w)
    src = torch.zeros_like(tgt)
    src[..., 3:] = tgt[..., :-3]   # the source sees everything 3 px to the right
    depth = torch.full((1, 1, h, w), 10.0)
    t = pose_to_matrix(torch.zeros(1, 3), torch.tensor([[0.3, 0.0, 0.0]]))
    warped, valid = warp(src, depth, t, k, torch.inverse(k))
    assert torch.allclose(warped[..., :-3], tgt[..., :-3], atol=1e-4)
    assert bool((valid[..., -3:] == 0).all()) and bool((valid[..., :-3] == 1).all())


def test_invert_and_relative_pose():
    a = pose_to_matrix(torch.tensor([[0.1, -0.2, 0.05]]), torch.tensor([[1.0, 2.0, -0.5]]))
    assert torch.allclose(invert_transform(a) @ a, torch.eye(4)[None], atol=1e-5)
    b = pose_to_matrix(torch.tensor([[0.0, 0.3, 0.0]]), torch.tensor([[0.0, 0.0, 2.0]]))
    rel = relative_pose(a, b)  # target a, source b
    x_world = a @ torch.tensor([[1.0], [2.0], [3.0], [1.0]])
    assert torch.allclose(invert_transform(b) @ x_world, rel @ torch.tensor([[1.0], [2.0], [3.0], [1.0]]),
                          atol=1e-5)


def test_ground_truth_depth_and_pose_explain_static_pixels_not_moving_objects():
    seq = generate(SynthConfig(height=96, width=320, frames=3, seed=3, scenario="speed-high"))
    t, s = 1, 2
    k = torch.from_numpy(seq.K).float()[None]
    depth = torch.from_numpy(seq.depth[t])[None, None]
    depth = torch.where(depth > 0, depth, torch.full_like(depth, 1e4))  # sky: at infinity
    pose = relative_pose(torch.from_numpy(seq.poses[t])[None], torch.from_numpy(seq.poses[s])[None]).float()
    warped, valid = warp(_rgb(seq.frames[s]), depth, pose, k, torch.inverse(k))
    target = _rgb(seq.frames[t])
    err = (warped - target).abs().mean(1)[0].numpy()
    ident = (_rgb(seq.frames[s]) - target).abs().mean(1)[0].numpy()
    ok = (valid[0, 0].numpy() > 0) & (seq.depth[t] > 0)
    static, moving = ok & (seq.dynamic[t] == 0), ok & (seq.dynamic[t] > 0)
    assert static.sum() > 5000 and moving.sum() > 100
    # static pixels: the warp explains the camera motion (error far below the unwarped difference)
    assert err[static].mean() < 0.35 * ident[static].mean()
    assert err[static].mean() < 0.03
    # moving objects: the camera-only warp does not explain them
    assert err[moving].mean() > 2.0 * err[static].mean()
