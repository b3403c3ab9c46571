"""Runtime accounting: one row per inference (chunk) and per control tick, plus a JSON-able summary.

What is counted (the quantities of the paper's figures and of the issue):

* executed actions per chunk (the paper's execution horizon): ticks whose action came from the
  buffer after this chunk's arrival and before the next one's (blended overlap actions count for
  the new chunk, they are executed after its arrival);
* inference triggers and their causes (``initial``, ``gap``, ``event``);
* deadline misses: an inference whose chunk arrived later than its planned delay d;
* starved ticks: the buffer was empty and the robot held (the initial wait is counted apart);
* the jump at each chunk transition: |first executed new action - last executed old action|
  (L2 norm over the action dimensions, and the largest absolute component).

Usage:
    acc = Accounting(); ...  # filled by eventvla.runtime.loop.Runtime
    json.dumps(acc.to_dict())  # {"chunks": [...], "ticks": [...], "summary": {...}}
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from dataclasses import dataclass

import numpy as np


@dataclass
class ChunkRecord:
    """One policy inference and the life of its chunk.

    Attributes:
        chunk_id: 0, 1, ... in start order.
        cause: ``initial``, ``gap`` or ``event``.
        start_tick: Tick whose observation the inference used.
        gap_steps: Actions executed since the previous arrival when it started (None for the first).
        planned_delay_steps: d the scheduler planned with.
        arrival_tick: Tick at which the chunk joined the buffer (None: never arrived).
        delay_steps: arrival_tick - start_tick.
        deadline_miss: delay_steps > planned_delay_steps.
        overlap: N, the old actions blended with the new chunk's first N (0 for drop_elapsed).
        dropped: New actions dropped because their steps elapsed (drop_elapsed).
        executed: Actions executed from this chunk until the next arrival (execution horizon).
        jump: L2 norm of (first executed action of this chunk - last executed action before it).
        jump_max_abs: Largest absolute component of that difference.
        inference_s: Wall time of the policy call (0 in sim time unless measured).
        rejected: Why the chunk was rejected instead of joining the buffer (the policy raised, or
            returned non-finite values or the wrong shape); None: accepted (or not arrived).
        delay_estimate: The scheduler's d_est when the inference started (adaptive margin; else None).
    """

    chunk_id: int
    cause: str
    start_tick: int
    gap_steps: int | None
    planned_delay_steps: int
    arrival_tick: int | None = None
    delay_steps: int | None = None
    deadline_miss: bool = False
    overlap: int = 0
    dropped: int = 0
    executed: int = 0
    jump: float | None = None
    jump_max_abs: float | None = None
    inference_s: float = 0.0
    rejected: str | None = None
    delay_estimate: int | None = None


@dataclass
class TickRecord:
    """One control tick.

    Attributes:
        tick: Control step index.
        chunk_id: The chunk whose action was executed (None: held).
        held: The buffer was empty; the robot held its last target.
        score: Estimator score evaluated at this tick (None: not evaluated).
        started: Cause of an inference started at this tick (None: none).
        arrived: Id of a chunk that arrived at this tick (None: none).
    """

    tick: int
    chunk_id: int | None
    held: bool
    score: float | None = None
    started: str | None = None
    arrived: int | None = None


class Accounting:
    """Collects ChunkRecord and TickRecord rows while a runtime runs."""

    def __init__(self) -> None:
        self.chunks: list[ChunkRecord] = []
        self.ticks: list[TickRecord] = []
        self._last_action: np.ndarray | None = None
        self._pending_jump: int | None = None  # chunk whose first executed action is still to come
        self.estimator_failures: list[dict] = []
        self.stale_frames: list[dict] = []
        self.estimator_slot_misses = 0  # evaluations skipped while the previous one still computed
        self.stopped: str | None = None

    def reject(self, rec: ChunkRecord, tick: int, reason: str) -> None:
        """A chunk that came back unusable: counted, never executed."""
        rec.rejected = reason
        rec.delay_steps = tick - rec.start_tick

    def estimator_failure(self, tick: int, reason: str) -> None:
        """An estimator evaluation that raised or returned a non-finite score (nothing was scored)."""
        self.estimator_failures.append({"tick": tick, "reason": reason})

    def stale_frame(self, tick: int, age_s: float, refused: str) -> None:
        """An observation whose frames were too old: nothing scored (``score``) or no inference started
        from it (``inference``)."""
        self.stale_frames.append({"tick": tick, "age_s": round(age_s, 4), "refused": refused})

    def start(self, cause: str, tick: int, gap_steps: int | None, planned_delay_steps: int) -> ChunkRecord:
        rec = ChunkRecord(len(self.chunks), cause, tick, gap_steps, planned_delay_steps)
        self.chunks.append(rec)
        return rec

    def arrive(self, rec: ChunkRecord, tick: int, overlap: int, dropped: int, inference_s: float) -> None:
        rec.arrival_tick, rec.delay_steps = tick, tick - rec.start_tick
        rec.deadline_miss = rec.delay_steps > rec.planned_delay_steps
        rec.overlap, rec.dropped, rec.inference_s = overlap, dropped, inference_s
        self._pending_jump = rec.chunk_id

    def execute(self, tick: TickRecord, action: np.ndarray | None, chunk_id: int | None) -> None:
        """Records a tick; ``action`` is what came out of the buffer (None when it was empty)."""
        self.ticks.append(tick)
        if action is None:
            return
        rec = self.chunks[chunk_id]
        rec.executed += 1
        if self._pending_jump == chunk_id:
            if self._last_action is not None:
                diff = np.asarray(action, np.float64) - self._last_action
                rec.jump, rec.jump_max_abs = float(np.linalg.norm(diff)), float(np.abs(diff).max())
            self._pending_jump = None
        self._last_action = np.asarray(action, np.float64)

    def summary(self) -> dict:
        """Counts and statistics over the rows (JSON-able)."""
        arrived = [c for c in self.chunks if c.arrival_tick is not None and c.rejected is None]
        first_arrival = arrived[0].arrival_tick if arrived else len(self.ticks)
        held_after = sum(1 for t in self.ticks if t.held and t.tick >= first_arrival)
        # the last chunk is cut by the end of the run: its count is not an execution horizon
        horizons = [c.executed for c in arrived[:-1]]
        jumps = [c.jump for c in arrived if c.jump is not None]
        return {
            "ticks": len(self.ticks),
            "inferences": len(self.chunks),
            "causes": dict(Counter(c.cause for c in self.chunks)),
            "deadline_misses": sum(c.deadline_miss for c in arrived),
            "starved_ticks": held_after,
            "initial_wait_ticks": sum(1 for t in self.ticks if t.held and t.tick < first_arrival),
            "estimator_evaluations": sum(t.score is not None for t in self.ticks),
            "executed_per_chunk": _stats(horizons),
            "jump": _stats(jumps),
            "mean_inference_s": float(np.mean([c.inference_s for c in arrived])) if arrived else None,
            "rejected_chunks": sum(c.rejected is not None for c in self.chunks),
            "estimator_failures": len(self.estimator_failures),
            "estimator_slot_misses": self.estimator_slot_misses,
            "stale_frames": {"score": sum(f["refused"] == "score" for f in self.stale_frames),
                             "inference": sum(f["refused"] == "inference" for f in self.stale_frames)},
            "max_delay_steps": max((c.delay_steps for c in arrived), default=None),
            "stopped": self.stopped,
        }

    def to_dict(self) -> dict:
        return {"chunks": [dataclasses.asdict(c) for c in self.chunks],
                "ticks": [dataclasses.asdict(t) for t in self.ticks],
                "estimator_failures": list(self.estimator_failures),
                "stale_frames": list(self.stale_frames),
                "summary": self.summary()}


def _stats(values: list[float]) -> dict:
    if not values:
        return {"n": 0, "mean": None, "min": None, "max": None}
    arr = np.asarray(values, dtype=np.float64)
    return {"n": len(arr), "mean": float(arr.mean()), "min": float(arr.min()), "max": float(arr.max())}
