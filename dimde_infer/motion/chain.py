"""The motion images of a video seen in order: which one lies `gap` frames behind the current one, and the
pair flows between them (for the gap pair's flow, composed instead of estimated again)."""
from __future__ import annotations

import numpy as np

from .flow import compose_flows, pixel_grid


class FrameChain:
    """Per-video chain of motion-size images seen in order (the last gap + 1). A previous frame other than
    the last one seen (a jump, the first frame's reference, which is the frame after it) starts it afresh."""

    def __init__(self) -> None:
        self._images: list[np.ndarray] = []
        self._flows: list[np.ndarray] = []      # flow of each image but the first into the one before
        self._grid: tuple[np.ndarray, np.ndarray] | None = None

    def reset(self) -> None:
        """Start of a new video."""
        self._images, self._flows = [], []

    def add_flow(self, flow: np.ndarray) -> None:
        """The pair flow float32 [H, W, 2] of the image added last into the one before it (when the chain
        holds that pair)."""
        if len(self._images) >= 2:
            self._flows = (self._flows + [flow])[-(len(self._images) - 1):]

    def composed_flow(self) -> np.ndarray | None:
        """Flow float32 [H, W, 2] (pixels) from the newest image to the oldest one held, composed from the
        pair flows (`compose_flows`, on a pixel grid kept for the size); None unless all are held."""
        flows = self.pair_flows()
        if flows is None:
            return None
        if self._grid is None or self._grid[0].shape != flows[0].shape[:2]:
            self._grid = pixel_grid(flows[0].shape[:2])
        return compose_flows(flows, self._grid)

    def pair_flows(self) -> list[np.ndarray] | None:
        """The pair flows from the newest image back to the oldest one held, newest first; None unless
        the chain holds every one of them."""
        if len(self._images) < 2 or len(self._flows) != len(self._images) - 1:
            return None
        return self._flows[::-1]

    def step(self, prev_img: np.ndarray | None, img: np.ndarray, gap: int) -> np.ndarray | None:
        """Add uint8 image `img` [H, W, 3] whose pair partner is `prev_img`; the image `gap` frames back
        when the chain holds that many in order (None for gap 1, after a jump, or too early)."""
        chain = self._images
        if gap > 1 and prev_img is not None and chain and chain[-1].shape == prev_img.shape \
                and np.array_equal(chain[-1], prev_img):
            self._images = (chain + [img])[-(gap + 1):]
            self._flows = self._flows[-(len(self._images) - 2):] if len(self._images) > 2 else []
            return self._images[0] if len(self._images) == gap + 1 else None
        self._images = [img] if gap > 1 else []    # prev_img may not precede img in time: not kept
        self._flows = []
        return None
