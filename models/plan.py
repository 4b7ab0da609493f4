"""The batch plan: which dataset items each optimiser step trains on, deterministic in (seed, step), so a
resumed run draws the batches the uninterrupted one would have."""
from __future__ import annotations

from typing import Iterator, Sequence

import numpy as np

from dimde_infer.errors import DimdeError


class BatchPlan:
    """Batches of (index, step) keys from `start` to `stop` steps, deterministic in (seed, step).

    Plain: a fresh permutation of all items per epoch. With `gt_items`: the first `prior_steps` steps draw
    from the items with GT depth only; later steps, with `real_fraction` > 0, draw that share of each batch
    from the other items (real video) and the rest from the GT items.
    """

    def __init__(self, n_items: int, batch_size: int, seed: int, start: int, stop: int,
                 gt_items: Sequence[int] = (), prior_steps: int = 0, real_fraction: float = 0.0,
                 stream_from: int | None = None) -> None:
        self.n, self.b, self.seed, self.start, self.stop = n_items, batch_size, seed, start, stop
        # items from this index on are streamed (models.stream): one batch never holds the same one twice
        self.stream_from = stream_from if stream_from is not None and stream_from < n_items else None
        if self.stream_from is not None and n_items - self.stream_from < batch_size:
            raise DimdeError(f"--stream-synth {n_items - self.stream_from} must be >= the batch size ({batch_size})")
        self.steps_per_epoch = max(1, n_items // batch_size)
        self.gt = np.asarray(sorted(gt_items), dtype=np.int64)
        gt_set = set(self.gt.tolist())
        self.other = np.asarray([i for i in range(n_items) if i not in gt_set], dtype=np.int64)
        self.prior_steps = prior_steps if len(self.gt) else 0
        self.real_fraction = real_fraction if len(self.gt) and len(self.other) else 0.0

    def is_prior(self, step: int) -> bool:
        """Whether optimiser step `step` trains the supervised prior alone."""
        return step < self.prior_steps

    def batch(self, step: int) -> list[tuple[int, int]]:
        """Keys of the batch at optimiser step `step` (deterministic in seed and step)."""
        if self.is_prior(step) or self.real_fraction > 0:
            rng = np.random.default_rng([self.seed, step, 7])
            n_real = 0 if self.is_prior(step) else int(round(self.b * self.real_fraction))
            idx = list(rng.choice(self.other, n_real)) + list(rng.choice(self.gt, self.b - n_real))
            return [(int(i), step) for i in self._unique_stream(idx, step)]
        epoch, pos = divmod(step, self.steps_per_epoch)
        perm = np.random.default_rng([self.seed, epoch]).permutation(self.n)
        idx = [int(perm[(pos * self.b + j) % self.n]) for j in range(self.b)]
        return [(i, step) for i in idx]

    def _unique_stream(self, idx: list[int], step: int) -> list[int]:
        """The drawn items with a streamed item drawn twice in the batch redrawn among the slots not drawn
        (a stream item's sequence is a function of slot and step: a repeat would be an identical copy)."""
        if self.stream_from is None:
            return [int(i) for i in idx]
        rng = np.random.default_rng([self.seed, step, 11])
        out: list[int] = []
        for i in map(int, idx):
            while i >= self.stream_from and i in out:
                i = int(rng.integers(self.stream_from, self.n))
            out.append(i)
        return out

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        for step in range(self.start, self.stop):
            yield self.batch(step)

    def __len__(self) -> int:
        return max(0, self.stop - self.start)
