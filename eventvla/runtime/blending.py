"""Action buffer and chunk merging: the exponential blend of the method and the two baselines' rules.

The runtime keeps one buffer of actions still to execute (robot units, absolute targets; RTC's
leftover is taken from it and mapped into the new request's model frame by the policy). When a new
chunk arrives, one of two rules folds it into the buffer:

* ``blend`` (the method, the fixed-gap ablations, synchronous): the N actions the old chunk still
  holds overlap the new chunk's first N actions; for N >= 2 they are blended with
  ``w_k = (exp(-beta k/(N-1)) - exp(-beta)) / (1 - exp(-beta))`` (weight of the old chunk, 1 -> 0),
  ``A_merge = w A_old[remaining] + (1 - w) A_new[:N]``; execution then goes on in ``A_new[N:]``.
  N = 1 takes the new action (the formula needs N >= 2); N = 0 (the old chunk just ran out) takes
  the new chunk as it is.
* ``drop_elapsed`` (DynamicVLA, RTC): the new chunk's actions whose steps elapsed during inference
  are dropped and the buffer becomes ``A_new[elapsed:]``.

Usage:
    w = blend_weights(10, beta=1.2)                 # w[0] == 1, w[-1] == 0
    buf = ActionBuffer(); buf.replace(chunk)        # (H, action_dim)
    overlap = merge_chunk(buf, new_chunk, "blend", beta=1.2, elapsed_steps=5)
    action = buf.pop()
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

MergeRule = Literal["blend", "drop_elapsed"]
MERGE_RULES: tuple[str, ...] = ("blend", "drop_elapsed")


def blend_weights(n: int, beta: float = 1.2) -> np.ndarray:
    """Weights of the old chunk over an overlap of ``n`` actions (equation of the method).

    Args:
        n: Overlap length N (>= 2 for the formula; 1 gives ``[0.]``, the new action; 0 gives ``[]``).
        beta: Decay (> 0); larger hands over to the new chunk sooner.

    Returns:
        float64 array (n,), from exactly 1 down to exactly 0 for n >= 2.

    Raises:
        ValueError: ``n < 0`` or ``beta <= 0``.
    """
    if n < 0:
        raise ValueError(f"overlap length must be >= 0, got {n}")
    if not beta > 0:
        raise ValueError(f"beta must be > 0, got {beta}")
    if n < 2:
        return np.zeros(n)
    k = np.arange(n, dtype=np.float64)
    floor = math.exp(-beta)
    w = (np.exp(-beta * k / (n - 1)) - floor) / (1.0 - floor)
    w[0], w[-1] = 1.0, 0.0  # exact ends (rounding would leave 1 - 1e-16)
    return w


def blend(old: np.ndarray, new: np.ndarray, beta: float = 1.2) -> np.ndarray:
    """``w * old + (1 - w) * new`` row-wise over the overlap (both (N, action_dim))."""
    old, new = np.asarray(old, dtype=np.float64), np.asarray(new, dtype=np.float64)
    if old.shape != new.shape:
        raise ValueError(f"overlap shapes differ: old {old.shape} vs new {new.shape}")
    w = blend_weights(len(old), beta)[:, None]
    return w * old + (1.0 - w) * new


class ActionBuffer:
    """The actions still to execute (robot units, absolute targets)."""

    def __init__(self) -> None:
        self.actions = np.zeros((0, 0), dtype=np.float32)

    def __len__(self) -> int:
        return len(self.actions)

    def replace(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions, dtype=np.float32)
        if actions.ndim != 2:
            raise ValueError(f"a chunk must be (steps, action_dim), got shape {actions.shape}")
        self.actions = actions.copy()

    def pop(self) -> np.ndarray | None:
        """The next action to execute, or None when the buffer is empty (the robot must hold)."""
        if not len(self.actions):
            return None
        action, self.actions = self.actions[0], self.actions[1:]
        return action


def merge_chunk(buffer: ActionBuffer, actions: np.ndarray, rule: MergeRule, *, beta: float = 1.2,
                elapsed_steps: int = 0) -> int:
    """Folds a newly arrived chunk into ``buffer`` in place.

    Args:
        buffer: The current buffer (what the old chunk still holds).
        actions: The new chunk (H, action_dim), robot units.
        rule: ``blend`` or ``drop_elapsed`` (see the module docstring).
        beta: Blend decay.
        elapsed_steps: Control steps since the inference started (``drop_elapsed`` drops that many).

    Returns:
        The overlap N that was blended (0 for ``drop_elapsed``).
    """
    actions = np.asarray(actions, dtype=np.float32)
    if rule == "drop_elapsed":
        if elapsed_steps >= len(actions):
            raise ValueError(f"inference took {elapsed_steps} steps, more than the chunk's {len(actions)}")
        buffer.replace(actions[elapsed_steps:])
        return 0
    if rule != "blend":
        raise ValueError(f"unknown merge rule {rule!r}; expected one of {MERGE_RULES}")
    n = min(len(buffer), len(actions))
    merged = actions.copy()
    if n >= 2:
        merged[:n] = blend(buffer.actions[:n], actions[:n], beta).astype(np.float32)
    # n == 1: the new action replaces the old one (the formula is defined for N >= 2 only)
    buffer.replace(merged)
    return n
