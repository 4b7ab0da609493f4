"""The motion images of a video seen in order: which one lies `gap` frames behind the current one."""
from __future__ import annotations

import numpy as np


class FrameChain:
    """Per-video chain of motion-size images seen in order (the last gap + 1). A previous frame other than
    the last one seen (a jump, the first frame's reference, which is the frame after it) starts it afresh."""

    def __init__(self) -> None:
        self._images: list[np.ndarray] = []

    def reset(self) -> None:
        """Start of a new video."""
        self._images = []

    def step(self, prev_img: np.ndarray | None, img: np.ndarray, gap: int) -> np.ndarray | None:
        """Add uint8 image `img` [H, W, 3] whose pair partner is `prev_img`; the image `gap` frames back
        when the chain holds that many in order (None for gap 1, after a jump, or too early)."""
        chain = self._images
        if gap > 1 and prev_img is not None and chain and chain[-1].shape == prev_img.shape \
                and np.array_equal(chain[-1], prev_img):
            self._images = (chain + [img])[-(gap + 1):]
            return self._images[0] if len(self._images) == gap + 1 else None
        self._images = [img] if gap > 1 else []    # prev_img may not precede img in time: not kept
        return None
