"""The event rule: an event is declared when the score exceeds the threshold in ``count`` consecutive
evaluations (two in the paper). Pure Python (no torch, no numpy), shared by the runtime scheduler
and the offline calibration (``eventvla.events.calibrate``) so that both apply exactly the same rule.

Semantics (pinned by tests/events/test_calibrate.py):
- "exceeds" is strict: ``score > threshold``;
- a score at or below the threshold resets the run of exceedances;
- when the rule fires the run resets, so firing again needs ``count`` new exceedances (the runtime
  re-anchors on an event, and scores against the new anchor start a new run);
- :meth:`EventTrigger.reset` is called on every re-anchor (event or scheduled inference).

Usage:
    trigger = EventTrigger(threshold=0.075)
    if trigger.update(score):   # once per estimator evaluation
        start_inference(); trigger.reset()
    consecutive_exceedances([0.1, 0.5, 0.6, 0.7, 0.8], threshold=0.4)   # -> [2, 4]
"""

from __future__ import annotations

import math
from collections.abc import Iterable


class EventTrigger:
    """Stateful form of the ``count``-consecutive-exceedances rule (one per rollout).

    Args:
        threshold: Event threshold in score units (the task's P90).
        count: Consecutive evaluations above the threshold needed to fire (>= 1).

    Raises:
        ValueError: ``count < 1`` or a non-finite threshold.
    """

    def __init__(self, threshold: float, count: int = 2):
        if count < 1:
            raise ValueError(f"count = {count}: expected >= 1 consecutive evaluations")
        if not math.isfinite(threshold):
            raise ValueError(f"threshold = {threshold}: expected a finite number")
        self.threshold = float(threshold)
        self.count = int(count)
        self.run = 0

    def update(self, score: float) -> bool:
        """Feeds one evaluation; returns True when the event fires (the run then restarts at 0)."""
        if score > self.threshold:
            self.run += 1
        else:
            self.run = 0
        if self.run >= self.count:
            self.run = 0
            return True
        return False

    def reset(self) -> None:
        """Forgets the current run (call it whenever the anchor changes)."""
        self.run = 0


def consecutive_exceedances(scores: Iterable[float], threshold: float, count: int = 2) -> list[int]:
    """Positions in ``scores`` (one per evaluation) at which the rule fires.

    Args:
        scores: Successive estimator scores against one anchor (or a stream where firing re-anchors).
        threshold: Event threshold.
        count: Consecutive exceedances needed.

    Returns:
        Indices into ``scores`` of the evaluations that fire, e.g. ``[2, 4]`` for
        ``[0.1, 0.5, 0.6, 0.7, 0.8]`` with threshold 0.4 and count 2.
    """
    trigger = EventTrigger(threshold, count)
    return [i for i, s in enumerate(scores) if trigger.update(s)]
