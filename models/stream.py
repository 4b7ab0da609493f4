"""Streamed generator data: a fresh `dimde_synth` sequence for every generator item a batch draws, rendered
in the data-loader workers while training runs, so no sequence is seen twice (Issue #10, "Data that teaches").

A stream item is one of `StreamConfig.slots` virtual items of the dataset with ground truth. The batch plan
draws it like any other item with the key (index, step); the sequence it renders is a function of the run's
seed, the step and the slot only (`stream_seed`), so a resumed run gets the same batches, and the batch
plan never puts one slot twice into a batch. Only the three frames of the triplet are rendered
(`dimde_synth.render_frames`): the same pixels, depth and object ids as those frames of the sequence
`dimde-synth --random-camera` writes for that seed, scenario and size. The slots count as items of an
epoch (the default run length and an epoch-based lr decay grow with them: give --steps).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from dimde_infer.errors import DimdeError
from dimde_synth import Sequence, SynthConfig, intrinsics, render_frames, training_config
from dimde_synth.photos import load_photo_bank

STEP_SPAN = 10 ** 9  # seeds a run's steps use: seed0 + run_seed * STEP_SPAN + step * slots + slot
MAX_SLOTS = 1_000_000  # the dataset and the batch plan list every slot: bounded memory (~100 MB at the cap)
MAX_FRAMES = 300       # a streamed sequence's camera path (only 3 of its frames are rendered)


def _default_synth() -> SynthConfig:
    """The render template of a streamed item: 12 frames at 640x192, street layout."""
    return SynthConfig(frames=12)


@dataclass(frozen=True)
class StreamConfig:
    """Generator items rendered on the fly; `slots` 0 turns the stream off.

    slots: virtual ground-truth items (a batch's generator share draws among them and any rendered sequences
    given with --data, in proportion); seed0: the first sequence seed (far above the rendered training seeds
    20000+, the evaluation seeds 10000-10099 and the held-out seeds 30000-30099); synth: the template each
    item's sequence is made from (render size in pixels, fitted to the training size as a rendered
    sequence is; the camera path's length in frames; layout), its seed, scenario and camera set per item.
    """

    slots: int = 0
    seed0: int = 1_000_000
    synth: SynthConfig = field(default_factory=_default_synth)

    def __post_init__(self) -> None:
        """Reject values that cannot make a stream, with a one-line message."""
        for name in ("slots", "seed0"):
            if not isinstance(getattr(self, name), int) or isinstance(getattr(self, name), bool):
                raise DimdeError(f"stream.{name} must be an integer, got {getattr(self, name)!r}")
        if not 0 <= self.slots <= MAX_SLOTS:
            raise DimdeError(f"--stream-synth (stream.slots) must be in 0..{MAX_SLOTS}, got {self.slots}")
        if self.seed0 < 0:
            raise DimdeError(f"stream.seed0 must be >= 0, got {self.seed0}")
        if not 3 <= self.synth.frames <= MAX_FRAMES:
            raise DimdeError(f"stream.synth.frames must be in 3..{MAX_FRAMES} (a triplet is cut from the path), "
                             f"got {self.synth.frames}")


def check_run(cfg: StreamConfig, batch_size: int, steps: int | None) -> None:
    """Refuse, before a run starts, a stream that cannot serve it: fewer slots than a batch holds (a batch
    never holds one twice), more steps x slots than the seed span, or photo texture sources that give no tile."""
    if not cfg.slots:
        return
    if cfg.synth.photos:
        load_photo_bank(cfg.synth.photos)
    if cfg.slots < batch_size:
        raise DimdeError(f"--stream-synth {cfg.slots} must be >= the batch size ({batch_size}): a batch never "
                         f"holds one streamed item twice")
    if steps is not None and steps * cfg.slots > STEP_SPAN:
        raise DimdeError(f"--stream-synth {cfg.slots} x --steps {steps} passes the stream's seed span "
                         f"({STEP_SPAN}): give fewer slots or steps")


def stream_seed(cfg: StreamConfig, run_seed: int, step: int, slot: int) -> int:
    """The generator seed of stream slot `slot` at optimiser step `step` (distinct for every step and slot)."""
    if not 0 <= slot < cfg.slots:
        raise DimdeError(f"stream slot {slot} outside 0..{cfg.slots - 1}")
    offset = step * cfg.slots + slot
    if offset >= STEP_SPAN:
        raise DimdeError(f"step {step} x {cfg.slots} stream slots passes the stream's seed span ({STEP_SPAN})")
    return cfg.seed0 + run_seed * STEP_SPAN + offset


def nominal_k(size: tuple[int, int]) -> np.ndarray:
    """K (pixels, float64 [3, 3]) of the generator's default camera (fx = 0.58 W, square pixels, centred
    principal point) at size (height, width): a stream-only run's reference camera, not any one item's."""
    return intrinsics(SynthConfig(height=size[0], width=size[1]))


def render_triplet(cfg: StreamConfig, seed: int, size: tuple[int, int] | None = None) -> Sequence:
    """Frames t-1, t, t+1 of generator sequence `seed` at the render size, or at size (height, width
    pixels; the same horizontal field of view) when given (frames BGR uint8 [3, H, W, 3], depth float32
    [3, H, W] metres, dynamic uint8 [3, H, W] object ids), t drawn by the seed in 1..frames-2; the
    scenario cycles with the seed (dimde_synth.training_config)."""
    template = cfg.synth if size is None else dataclasses.replace(cfg.synth, height=size[0], width=size[1])
    synth = training_config(seed, seed, template)
    t = int(np.random.default_rng([seed, 0x57E4]).integers(1, cfg.synth.frames - 1))
    return render_frames(synth, (t - 1, t, t + 1))
