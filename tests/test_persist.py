"""Evidence over frames (dimde_infer.motion.persist): blips dropped, objects kept, tracks coasting."""
from __future__ import annotations

import numpy as np

from dimde_infer.motion.config import MotionResult
from dimde_infer.motion.persist import PersistConfig, Persistence, carry_mask
from dimde_infer.motion.segment import objects_from_labels

H, W = 48, 96


def _motion(boxes: list[tuple[int, int, int, int]], dx: float = 0.0) -> MotionResult:
    """A MotionResult with one object per box (y0, y1, x0, x1) and a uniform flow of dx px into the
    previous frame."""
    labels = np.zeros((H, W), np.int32)
    for k, (y0, y1, x0, x1) in enumerate(boxes):
        labels[y0:y1, x0:x1] = k + 1
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0] = dx
    return MotionResult(flow=flow, residual=np.zeros((H, W), np.float32), mask=(labels > 0).astype(np.uint8),
                        labels=labels, objects=objects_from_labels(labels))


def test_carry_mask_follows_the_flow() -> None:
    m = np.zeros((H, W), np.uint8)
    m[10:20, 30:40] = 1
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0] = -5.0                 # cur(x) ~ prev(x - 5): the content moved 5 px to the right
    out = carry_mask(m, flow)
    assert out[10:20, 35:45].all() and out.sum() == m.sum()
    lab = carry_mask(m.astype(np.int32) * 7, flow)
    assert lab.dtype == np.int32 and set(np.unique(lab)) == {0, 7}


def test_object_seen_twice_is_kept_and_a_blip_is_dropped() -> None:
    p = Persistence(PersistConfig(coast_frames=0))
    first = p.update(_motion([(10, 20, 10, 20)]))
    assert len(first.objects) == 1                       # the first frame has nothing to compare with
    # frame 2: the object moved 12 px right (flow -12), and a blip appeared elsewhere
    second = p.update(_motion([(10, 20, 22, 32), (30, 40, 60, 70)], dx=-12.0))
    assert len(second.objects) == 1 and second.labels[15, 25] == 1 and second.labels[35, 65] == 0
    assert second.mask.sum() == 100
    # carried the wrong way (+12 px) the evidence would miss it: the flow's direction matters
    q = Persistence(PersistConfig(coast_frames=0))
    q.update(_motion([(10, 20, 10, 20)]))
    assert not q.update(_motion([(10, 20, 22, 32)], dx=12.0)).objects


def test_declared_object_coasts_through_one_miss() -> None:
    p = Persistence(PersistConfig(coast_frames=1))
    p.update(_motion([(10, 20, 10, 20)]))
    p.update(_motion([(10, 20, 12, 22)], dx=-2.0))      # declared
    missed = p.update(_motion([], dx=-2.0))              # not seen: carried 2 px on
    assert len(missed.objects) == 1 and missed.labels[15, 20] > 0 and missed.labels[15, 13] == 0
    gone = p.update(_motion([], dx=-2.0))                # a second miss: the track ends
    assert not gone.objects and gone.mask.sum() == 0
    p.reset()
    assert len(p.update(_motion([(0, 5, 0, 5)])).objects) == 1


def test_evidence_is_the_previous_frames_detections_only() -> None:
    # bounded memory (a frame's result depends on the last 2 + coast_frames frames): an object back after
    # a coasted frame needs a second sighting again
    p = Persistence(PersistConfig(coast_frames=1))
    box = [(10, 20, 10, 20)]
    hits = [box, box, [], box, box, [], box]
    assert [len(p.update(_motion(h)).objects) for h in hits] == [1, 1, 1, 0, 1, 1, 0]


def test_a_jump_in_the_video_carries_nothing_over() -> None:
    p = Persistence(PersistConfig(coast_frames=1))
    a, b, c = (np.full((4, 4, 3), v, np.uint8) for v in (0, 1, 2))
    p.update(_motion([(10, 20, 10, 20)]), None, a)
    assert len(p.update(_motion([(10, 20, 10, 20)]), a, b).objects) == 1      # b follows a: persists
    # the next pair does not start at b: a new object there is kept (first frame), nothing coasts
    fresh = p.update(_motion([(30, 40, 60, 70)]), c, a)
    assert len(fresh.objects) == 1 and fresh.labels[15, 15] == 0
