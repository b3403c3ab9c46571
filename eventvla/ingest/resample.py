"""Resampling every stream of an episode onto one fixed-fps frame grid.

The rule (documented in data/README.md):

1. Each sample's time is its header stamp; a zero stamp (or a message without a header) falls back
   to the message's log time. Stamps of one stream must not go backwards.
2. The grid is ``t_k = t_0 + k / fps`` with ``t_0 = max_s(first stamp of s) + grid_phase / fps`` and
   ``t_k <= min_s(last stamp of s) + grid_phase / fps``: every stream has started at ``t_0``, and
   with the default phase of half a period, stamp jitter below half a period never makes a stream
   recorded at the grid rate skip or repeat a sample.
3. Sample-and-hold: frame k of stream s takes the latest sample with stamp ``<= t_k``, if it is at
   most ``max_age_s`` old. Otherwise stream s is *missing* at frame k: the frame is dropped
   (``on_missing=drop``) or the episode rejected (``on_missing=reject``). Nothing is zero-filled.
   With ``topic_map.state_at=camera`` (the default) the state is held at the stamps of the first
   camera's images used instead of at ``t_k`` (``hold(state_stamps, image_stamps, ...)``).
4. The stamp of the sample used is kept in ``stamp.<stream>``, relative to the episode's frame 0; an
   event at time t marks the first kept frame with ``t_k >= t``.
5. Missing frames between kept ones form a gap: ``on_gap=split`` starts a new episode after it
   (:func:`ok_runs`), ``reject`` refuses the episode, ``keep`` keeps the frames flagged invalid.

Usage:
    grid = make_grid({"front": stamps_a, "state": stamps_b}, fps=30, phase=0.5)
    idx, ok, age = hold(stamps_a, grid, max_age_s=0.05)
"""

from __future__ import annotations

import numpy as np

#: Stamps are compared with this slack (s) so that float rounding never flips a boundary.
EPS_S = 1e-9


def make_grid(stamps: dict[str, np.ndarray], fps: int, phase: float) -> np.ndarray:
    """The frame grid (s) covering the time where every stream has samples (rule 2)."""
    start = max(float(s[0]) for s in stamps.values()) + phase / fps
    end = min(float(s[-1]) for s in stamps.values()) + phase / fps
    if end < start - EPS_S:
        return np.zeros(0, np.float64)
    n = int(np.floor((end - start) * fps + 1e-6)) + 1
    return start + np.arange(n, dtype=np.float64) / fps


def hold(stamps: np.ndarray, grid: np.ndarray, max_age_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample-and-hold of one stream (rule 3).

    Returns:
        ``(index, ok, age_s)``: the sample used at each grid time (clipped to 0 where none), whether
        it is present and young enough, and its age (s).
    """
    index = np.searchsorted(stamps, grid + EPS_S, side="right") - 1
    present = index >= 0
    index = np.clip(index, 0, None)
    age = grid - stamps[index] if len(stamps) else np.full(len(grid), np.inf)
    ok = present & (age <= max_age_s + EPS_S)
    return index, ok, np.where(present, age, np.inf)


def ok_runs(ok: np.ndarray) -> list[tuple[int, int]]:
    """The runs ``[start, end)`` of consecutive True values of ``ok``, in order."""
    padded = np.concatenate([[False], np.asarray(ok, bool), [False]])
    edges = np.flatnonzero(padded[1:] != padded[:-1])
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def event_frames(event_times: np.ndarray, kept_grid: np.ndarray) -> np.ndarray:
    """Frame index (into the kept frames) of each event, -1 when it falls after the last frame."""
    frames = np.searchsorted(kept_grid, np.asarray(event_times) - EPS_S, side="left")
    return np.where(frames < len(kept_grid), frames, -1)


def latency_stats(age_s: np.ndarray) -> dict[str, float]:
    """Age of the samples used (ms): mean, median, p95, max."""
    if len(age_s) == 0:
        return {"mean_ms": 0.0, "p50_ms": 0.0, "p95_ms": 0.0, "max_ms": 0.0}
    ms = np.asarray(age_s) * 1e3
    return {"mean_ms": round(float(ms.mean()), 3), "p50_ms": round(float(np.median(ms)), 3),
            "p95_ms": round(float(np.percentile(ms, 95)), 3), "max_ms": round(float(ms.max()), 3)}
