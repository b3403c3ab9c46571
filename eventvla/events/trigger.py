"""``thresholds.json``, the calibration output the trigger rule reads: loading and checking it, and a
task's threshold. The rule itself (two consecutive exceedances) is the runtime's
(:mod:`eventvla.runtime.trigger`), shared with the offline calibration.

Usage:
    trigger = EventTrigger(threshold=task_threshold(load_thresholds(path), "pick_place"))
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from eventvla.errors import MissingInputError
from eventvla.runtime.trigger import EventTrigger, consecutive_exceedances

__all__ = ["EventTrigger", "consecutive_exceedances", "load_thresholds", "task_threshold"]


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
