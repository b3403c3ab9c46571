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


def detection_delays(triggers: Iterable[int], perturbations: Iterable[int], end: int,
                     reanchors: Iterable[int] | None = None) -> list[dict]:
    """Per perturbation p (a tick or frame index): the steps to the first trigger at or after p and
    before the next perturbation (None: missed), and likewise to the first new anchor of any cause.

    The one definition of a detection, shared by the offline calibration (frames of recorded
    episodes) and the closed-loop trials (control ticks).

    Args:
        triggers: Steps at which an event was declared (an inference started with cause ``event``).
        perturbations: Steps at which the scene changed.
        end: One past the last step (the window of the last perturbation ends there).
        reanchors: Steps at which any inference started (None: not reported).
    """
    trig, anchors = sorted(int(t) for t in triggers), sorted(int(a) for a in (reanchors or []))
    bounds = [*sorted(int(p) for p in perturbations), int(end)]
    out = []
    for p, nxt in zip(bounds[:-1], bounds[1:], strict=True):
        first = next((t for t in trig if p <= t < nxt), None)
        row = {"perturbation": p, "trigger_delay": None if first is None else first - p}
        if reanchors is not None:
            anchor = next((a for a in anchors if p <= a < nxt), None)
            row["reanchor_delay"] = None if anchor is None else anchor - p
        out.append(row)
    return out


def false_triggers(triggers: Iterable[int], perturbations: Iterable[int], end: int) -> tuple[int, int]:
    """``(triggers, steps)`` of the static part of an episode: the steps before its first perturbation
    (all of it when nothing moved) and the triggers declared in them, all of which are false."""
    first = min((int(p) for p in perturbations), default=int(end))
    return sum(1 for t in triggers if int(t) < first), min(first, int(end))
