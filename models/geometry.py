"""View synthesis for self-supervised training: back-projection, projection, warping, pose utilities.

Conventions: intrinsics K are 3x3 in pixels of the image being warped (pixel centres at integer
coordinates); depth is in metres of the model's scale; a transform `T` [B, 4, 4] maps points from
the target camera's coordinates into the source camera's coordinates (X_src = T X_tgt).
Training only: uses grid_sample, which the exported graphs never contain. Poses predicted by the pose
net become matrices with `dimde_models.layers.pose_to_matrix`; the helpers here handle 4x4 matrices.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def pixel_grid(height: int, width: int, device: torch.device | None = None,
               dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Homogeneous pixel coordinates (x, y, 1): [1, 3, H*W] (pixels), float32 unless dtype says."""
    ys, xs = torch.meshgrid(torch.arange(height, dtype=dtype, device=device),
                            torch.arange(width, dtype=dtype, device=device), indexing="ij")
    ones = torch.ones_like(xs)
    return torch.stack([xs, ys, ones], 0).reshape(1, 3, height * width)


class BackprojectDepth(nn.Module):
    """Depth [B, 1, H, W] (metres) and K^-1 [B, 3, 3] -> camera points, homogeneous [B, 4, H*W] (metres)."""

    def __init__(self, height: int, width: int) -> None:
        super().__init__()
        self.height, self.width = height, width
        self.register_buffer("pix", pixel_grid(height, width), persistent=False)

    def forward(self, depth: torch.Tensor, k_inv: torch.Tensor) -> torch.Tensor:
        """X = D(p) K^-1 p for every pixel p; returns [B, 4, H*W] with a row of ones."""
        b = depth.shape[0]
        rays = torch.matmul(k_inv[:, :3, :3], self.pix.expand(b, -1, -1))  # [B, 3, N]
        points = rays * depth.reshape(b, 1, -1)
        return torch.cat([points, torch.ones_like(points[:, :1])], 1)


class Project3D(nn.Module):
    """Camera points [B, 4, N] through K [R|t] -> pixel coordinates [B, H, W, 2] (pixels) and depth [B, 1, H, W]."""

    def __init__(self, height: int, width: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.height, self.width, self.eps = height, width, eps

    def forward(self, points: torch.Tensor, k: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """p' = K (R X + t) / z; returns (pixels [B, H, W, 2] as (x, y), z [B, 1, H, W] in metres)."""
        b = points.shape[0]
        cam = torch.matmul(t[:, :3, :], points)  # [B, 3, N]
        z = cam[:, 2:3]
        pix = torch.matmul(k[:, :3, :3], cam)
        xy = pix[:, :2] / z.clamp(min=self.eps)
        xy = xy.reshape(b, 2, self.height, self.width).permute(0, 2, 3, 1)
        return xy, z.reshape(b, 1, self.height, self.width)


def project_depth(depth: torch.Tensor, t: torch.Tensor, k: torch.Tensor,
                  k_inv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each target pixel lands in the source: (pixels [B, H, W, 2] as (x, y), z [B, 1, H, W] metres).

    Paper Sec. 3.3 (the warp's geometry): p_s ~ K (R D(p) K^-1 p + t) = D(p) (K R K^-1) p + K t, the
    same as `Project3D(BackprojectDepth(D))` in one [B, 3, H*W] pass (z is the third row, K's being
    (0, 0, 1)); depth [B, 1, H, W] metres, t [B, 4, 4] target -> source, k / k_inv [B, 3, 3] pixels.
    """
    b, _, h, w = depth.shape
    rot = torch.matmul(torch.matmul(k[:, :3, :3], t[:, :3, :3]), k_inv[:, :3, :3])   # [B, 3, 3]
    shift = torch.matmul(k[:, :3, :3], t[:, :3, 3:])                                   # [B, 3, 1]
    pix = pixel_grid(h, w, depth.device, depth.dtype).expand(b, -1, -1)
    hom = torch.matmul(rot, pix) * depth.reshape(b, 1, -1) + shift                   # [B, 3, H*W]
    z = hom[:, 2:3]
    xy = (hom[:, :2] / z.clamp(min=1e-6)).reshape(b, 2, h, w).permute(0, 2, 3, 1)
    return xy, z.reshape(b, 1, h, w)


def pixels_to_grid(xy: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Pixel coordinates [B, H, W, 2] -> grid_sample coordinates in [-1, 1] (align_corners=True)."""
    gx = xy[..., 0] / max(width - 1, 1) * 2.0 - 1.0
    gy = xy[..., 1] / max(height - 1, 1) * 2.0 - 1.0
    return torch.stack([gx, gy], -1)


def warp(src: torch.Tensor, depth: torch.Tensor, t: torch.Tensor, k: torch.Tensor,
         k_inv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Synthesise the target view from src [B, C, H, W] with target depth [B, 1, H, W] (metres) and T.

    Paper Sec. 3.3: I_{r<-s} = Warp(I_s, D_r, R, t). Returns (warped [B, C, H, W], valid float [B, 1, H, W]:
    1 where the point lies in front of the source camera and projects inside the source image).
    Zeros padding outside the image.
    """
    _, _, h, w = depth.shape
    xy, z = project_depth(depth, t, k, k_inv)
    tol = 1e-3  # pixels: rounding at the border must not drop pixels that project onto it
    inside = ((xy[..., 0] >= -tol) & (xy[..., 0] <= w - 1 + tol)
              & (xy[..., 1] >= -tol) & (xy[..., 1] <= h - 1 + tol))
    valid = (inside.unsqueeze(1) & (z > 1e-3)).to(src.dtype)
    grid = pixels_to_grid(xy, h, w)
    warped = F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return warped, valid


def invert_transform(t: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms [..., 4, 4]."""
    rot = t[..., :3, :3].transpose(-1, -2)
    trans = -torch.matmul(rot, t[..., :3, 3:])
    out = torch.zeros_like(t)
    out[..., :3, :3] = rot
    out[..., :3, 3:] = trans
    out[..., 3, 3] = 1.0
    return out


def relative_pose(cam_to_world_tgt: torch.Tensor, cam_to_world_src: torch.Tensor) -> torch.Tensor:
    """T mapping target-camera points into source-camera points from two camera-to-world poses [..., 4, 4]."""
    return torch.matmul(invert_transform(cam_to_world_src), cam_to_world_tgt)

