"""The event rule: an event is declared when the score exceeds the threshold in ``count`` consecutive
evaluations (two in the paper). Pure Python (no torch, no numpy), shared by offline calibration and
the runtime scheduler so that both apply exactly the same rule.

Semantics (pinned by tests/events/test_calibrate.py):
- "exceeds" is strict: ``score > threshold``;
- a score at or below the threshold resets the run of exceedances;
- when the rule fires the run resets, so firing again needs ``count`` new exceedances (the runtime
  re-anchors on an event, and scores against the new anchor start a new run);
- :meth:`EventTrigger.reset` is called on every re-anchor (event or scheduled inference).

Usage:
    trigger = EventTrigger(threshold=task_threshold(load_thresholds(path), "pick_place"))
    if trigger.update(score):   # once per estimator evaluation
        start_inference(); trigger.reset()
    consecutive_exceedances([0.1, 0.5, 0.6, 0.7, 0.8], threshold=0.4)   # -> [2, 4]
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from eventvla.errors import MissingInputError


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


def load_thresholds(path: Path | str) -> dict[str, Any]:
    """Reads and checks a ``thresholds.json`` written by ``eventvla calibrate``.

    Raises:
        MissingInputError: no such file.
        ValueError: a required field is missing or malformed (the message names file and field).
    """
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"{path}: missing; write it with `eventvla calibrate`")
    doc = json.loads(path.read_text())
    for key in ("percentile", "consecutive", "tasks"):
        if key not in doc:
            raise ValueError(f"{path}: field '{key}' missing")
    if not isinstance(doc["tasks"], dict) or not doc["tasks"]:
        raise ValueError(f"{path}: field 'tasks' must map each task to its threshold")
    for task, entry in doc["tasks"].items():
        if not isinstance(entry, dict) or not isinstance(entry.get("threshold"), int | float):
            raise ValueError(f"{path}: tasks.{task}.threshold missing or not a number")
    return doc


def task_threshold(thresholds: dict[str, Any], task: str) -> float:
    """The threshold of ``task`` in a loaded thresholds document.

    Raises:
        KeyError: the task was not calibrated (the message lists the calibrated tasks).
    """
    tasks = thresholds["tasks"]
    if task not in tasks:
        raise KeyError(f"task {task!r} has no calibrated threshold; calibrated tasks: {sorted(tasks)}")
    return float(tasks[task]["threshold"])
