"""When to start the next policy inference, and how its chunk joins the buffer: one Scheduler protocol.

Timing rules (``../shared/notes/method.md``, "Scheduling"; control steps of dt = 1/30 s):

* A chunk arrives at tick T_a and executes from its first action at T_a (``blend`` rule) or from
  ``new[d:]`` (``drop_elapsed``). The gap g counts the actions executed since the last arrival; the
  next inference starts at tick T_a + g from the observation of that tick and its chunk arrives d
  ticks later. With ``blend``, the old chunk then still holds N = H - (g + d) actions, blended
  with the new chunk's first N. Stall-free iff g <= H - d (``drop_elapsed``: g <= H - 2d).
* ``event``: g = H - d unless the estimator (every ``estimator_every`` ticks, counted from the
  arrival, never while an inference runs) exceeds the task threshold in ``consecutive`` evaluations
  in a row; then inference starts at once (cause ``event``) with g_e < H - d.
* ``fixed_gap``: estimator off, g fixed (the paper's ablations g in {0, 5, 25, 45}), blending.
* ``sync``: g = H: the next inference starts when the chunk is used up; the robot holds for d ticks.
* ``dynamicvla``: g = 0 (continuous inference), ``drop_elapsed``.
* ``rtc``: g = 20, d = 8 (execution horizon s = g + d = 28); the policy is called with
  ``inference_delay`` and the model-space leftover (lerobot's RTC guides the new chunk's first d
  actions toward it), then ``drop_elapsed``.

With ``adaptive_margin`` (off by default) any of them plans its gap with d_est, a high percentile of
the delays it measured, instead of d: the gap never exceeds the stall-free budget under d_est.

Usage:
    sched = build_scheduler(SchedulerConfig(name="event"), threshold=0.02)
    cause = sched.start_cause(steps_since_arrival=12, buffer_len=38, have_chunk=True)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from eventvla.runtime.blending import MergeRule
from eventvla.runtime.trigger import EventTrigger

SCHEDULER_NAMES: tuple[str, ...] = ("event", "fixed_gap", "sync", "dynamicvla", "rtc")
CAUSES: tuple[str, ...] = ("initial", "gap", "event")


@dataclass(frozen=True)
class SchedulerConfig:
    """Parameters of one scheduler (``conf/scheduler/<name>.yaml`` holds the presets).

    Attributes:
        name: One of ``event``, ``fixed_gap``, ``sync``, ``dynamicvla``, ``rtc``.
        horizon: Chunk length H (actions per chunk).
        delay_steps: Planned inference delay d in control steps (sim time: exactly this).
        gap_steps: Inference gap g in control steps; None = the scheduler's own default
            (event: H - d; fixed_gap: 25; sync: H; dynamicvla: 0); rtc needs it (its preset,
            ``conf/scheduler/rtc.yaml``, is the one source of RTC's d and g).
        beta: Decay of the blend weights.
        control_hz: Control rate.
        estimator_hz: Estimator rate; it runs every ``control_hz / estimator_hz`` control steps.
        consecutive: Evaluations in a row above the threshold that declare an event.
        execution_horizon: RTC's execution horizon s (passed to lerobot's RTC); None = g + d, the
            actions executed from one request to the next.
        adaptive_margin: Estimate d online, as the ``margin_percentile`` of the last ``margin_window``
            measured delays (ticks from a request to its chunk), and never plan a gap that would starve
            under it: the gap becomes min(g, the stall-free budget under d_est), e.g. H - d_est for
            the event scheduler. Off by default, as in the paper (the gap is planned with d).
        margin_window: Measured delays the estimate is taken over.
        margin_percentile: Their percentile that is d_est (rounded up to whole ticks).
    """

    name: str = "event"
    horizon: int = 50
    delay_steps: int = 5
    gap_steps: int | None = None
    beta: float = 1.2
    control_hz: float = 30.0
    estimator_hz: float = 15.0
    consecutive: int = 2
    execution_horizon: int | None = None
    adaptive_margin: bool = False
    margin_window: int = 20
    margin_percentile: float = 95.0

    @property
    def estimator_every(self) -> int:
        """Control steps between two estimator evaluations (2 at 15 Hz of 30 Hz)."""
        every = round(self.control_hz / self.estimator_hz)
        if every < 1 or abs(every * self.estimator_hz - self.control_hz) > 1e-6 * self.control_hz:
            raise ValueError(f"estimator_hz={self.estimator_hz} must divide control_hz={self.control_hz}")
        return every


@runtime_checkable
class Scheduler(Protocol):
    """What the runtime loop asks a scheduler each control tick (pure decisions, no I/O or clocks)."""

    name: str
    horizon: int
    delay_steps: int
    gap_steps: int
    merge_rule: MergeRule
    beta: float
    uses_estimator: bool
    estimator_every: int
    guided: bool  # True: the policy is called with inference_delay and the leftover (RTC)
    execution_horizon: int | None

    def reset(self) -> None:
        """Forgets the event state (a new anchor starts counting from zero)."""

    def observe_score(self, score: float) -> bool:
        """Feeds one estimator score; True once an event is declared."""

    def start_cause(self, *, steps_since_arrival: int | None, buffer_len: int, have_chunk: bool) -> str | None:
        """The cause (``initial``, ``gap``, ``event``) to start an inference at this tick, or None."""


class ChunkScheduler:
    """The one implementation behind all five schedulers: a gap, a merge rule, optionally events.

    Args:
        name: Label recorded in the accounting.
        horizon: H.
        delay_steps: Planned d.
        gap_steps: g (actions executed from the current chunk before the next inference starts).
        merge_rule: ``blend`` or ``drop_elapsed``.
        beta: Blend decay.
        threshold: Event threshold (per task); None disables the estimator.
        consecutive: Evaluations in a row above ``threshold`` that declare an event.
        estimator_every: Control steps between estimator evaluations.
        guided: Whether the policy gets RTC's ``inference_delay`` and leftover.
        execution_horizon: RTC's s (guided only).
        adaptive_margin, margin_window, margin_percentile: see :class:`SchedulerConfig`.
    """

    def __init__(self, name: str, horizon: int, delay_steps: int, gap_steps: int, merge_rule: MergeRule,
                 beta: float = 1.2, threshold: float | None = None, consecutive: int = 2,
                 estimator_every: int = 2, guided: bool = False, execution_horizon: int | None = None,
                 adaptive_margin: bool = False, margin_window: int = 20, margin_percentile: float = 95.0):
        if horizon < 1 or delay_steps < 0 or gap_steps < 0:
            raise ValueError(f"{name}: need horizon >= 1, delay_steps >= 0, gap_steps >= 0 "
                             f"(got H={horizon}, d={delay_steps}, g={gap_steps})")
        if delay_steps >= horizon:
            raise ValueError(f"{name}: delay_steps={delay_steps} must be below horizon={horizon}")
        if gap_steps > horizon:
            raise ValueError(f"{name}: gap_steps={gap_steps} exceeds the chunk (horizon={horizon})")
        if estimator_every < 1 or consecutive < 1:
            raise ValueError(f"{name}: estimator_every and consecutive must be >= 1")
        if margin_window < 1 or not 0 < margin_percentile <= 100:
            raise ValueError(f"{name}: margin_window={margin_window} (>= 1), margin_percentile={margin_percentile} "
                             "(0..100]")
        self.name, self.horizon, self.delay_steps, self.gap_steps = name, horizon, delay_steps, gap_steps
        self.merge_rule: MergeRule = merge_rule
        self.beta, self.threshold, self.consecutive = beta, threshold, consecutive
        self.uses_estimator = threshold is not None
        self.estimator_every = estimator_every
        self.guided, self.execution_horizon = guided, execution_horizon
        self.adaptive_margin, self.margin_window, self.margin_percentile = adaptive_margin, margin_window, margin_percentile
        self._trigger = None
        self.forget_delays()
        self.reset()

    def _budget(self, delay: int) -> int:
        """The longest gap whose next chunk arrives before the buffer runs out, at this delay."""
        return self.horizon - delay if self.merge_rule == "blend" else self.horizon - 2 * delay

    @property
    def stall_free(self) -> bool:
        """Whether the next chunk always arrives before the buffer runs out (planned delay)."""
        return self.gap_steps <= self._budget(self.delay_steps)

    def observe_delay(self, ticks: int) -> None:
        """Feeds one measured delay (request to chunk, in ticks); only the adaptive margin uses them."""
        if self.adaptive_margin:
            self._delays.append(int(ticks))
            del self._delays[:-self.margin_window]
            # once per arrival, not on every tick that asks for the gap
            self.delay_estimate = int(np.ceil(np.percentile(self._delays, self.margin_percentile) - 1e-9))

    def forget_delays(self) -> None:
        """Drops the measured delays (a new episode plans with d again)."""
        self._delays: list[int] = []
        #: d_est: the measured delays' percentile (adaptive margin), else the planned d.
        self.delay_estimate = self.delay_steps

    @property
    def planned_gap(self) -> int:
        """The gap the next inference waits for: g, or with the adaptive margin min(g, budget at d_est)."""
        if not self.adaptive_margin:
            return self.gap_steps
        return max(0, min(self.gap_steps, self._budget(self.delay_estimate)))

    def reset(self) -> None:
        if self.uses_estimator:
            if self._trigger is None:
                self._trigger = EventTrigger(self.threshold, count=self.consecutive)
            self._trigger.reset()
        self._event = False

    def observe_score(self, score: float) -> bool:
        if self._trigger is None:
            raise RuntimeError(f"scheduler {self.name!r} has no estimator (threshold is None)")
        self._event = bool(self._trigger.update(float(score))) or self._event
        return self._event

    def start_cause(self, *, steps_since_arrival: int | None, buffer_len: int, have_chunk: bool) -> str | None:
        if not have_chunk:
            return "initial"
        if self._event:
            return "event"
        if steps_since_arrival is not None and steps_since_arrival >= self.planned_gap:
            return "gap"
        return None

    def __repr__(self) -> str:
        margin = (f", adaptive margin P{self.margin_percentile:g} of {self.margin_window}"
                  if self.adaptive_margin else "")
        return (f"ChunkScheduler({self.name!r}, H={self.horizon}, d={self.delay_steps}, g={self.gap_steps}, "
                f"merge={self.merge_rule}, threshold={self.threshold}{margin})")


_DEFAULT_GAP = {"fixed_gap": 25, "dynamicvla": 0}


def build_scheduler(cfg: SchedulerConfig, threshold: float | None = None) -> ChunkScheduler:
    """The scheduler ``cfg.name`` with ``cfg``'s parameters.

    Args:
        cfg: Scheduler parameters.
        threshold: The task's event threshold (``event`` only; required there).

    Raises:
        ValueError: Unknown name, missing threshold for ``event``, or inconsistent parameters.
    """
    h, d = cfg.horizon, cfg.delay_steps
    common = dict(horizon=h, delay_steps=d, beta=cfg.beta, adaptive_margin=cfg.adaptive_margin,
                  margin_window=cfg.margin_window, margin_percentile=cfg.margin_percentile)
    if cfg.name == "event":
        if threshold is None:
            raise ValueError("scheduler 'event' needs the task's event threshold (thresholds.json)")
        gap = h - d if cfg.gap_steps is None else cfg.gap_steps
        return ChunkScheduler("event", gap_steps=gap, merge_rule="blend", threshold=threshold,
                              consecutive=cfg.consecutive, estimator_every=cfg.estimator_every, **common)
    if cfg.name == "sync":
        return ChunkScheduler("sync", gap_steps=h if cfg.gap_steps is None else cfg.gap_steps,
                              merge_rule="blend", **common)
    if cfg.name in ("fixed_gap", "dynamicvla"):
        gap = _DEFAULT_GAP[cfg.name] if cfg.gap_steps is None else cfg.gap_steps
        rule: MergeRule = "blend" if cfg.name == "fixed_gap" else "drop_elapsed"
        return ChunkScheduler(cfg.name, gap_steps=gap, merge_rule=rule, **common)
    if cfg.name == "rtc":
        if cfg.gap_steps is None:
            raise ValueError("scheduler 'rtc' needs gap_steps (its preset: conf/scheduler/rtc.yaml)")
        horizon_s = cfg.gap_steps + d if cfg.execution_horizon is None else cfg.execution_horizon
        return ChunkScheduler("rtc", gap_steps=cfg.gap_steps, merge_rule="drop_elapsed", guided=True,
                              execution_horizon=horizon_s, **common)
    raise ValueError(f"unknown scheduler {cfg.name!r}; expected one of {SCHEDULER_NAMES}")


def with_preset(params: dict[str, Any], presets: dict[str, dict[str, Any]], **overrides: Any) -> SchedulerConfig:
    """The one place a scheduler preset is applied: ``params`` (e.g. a bundle's recorded scheduler),
    then, when ``overrides`` names another scheduler, that scheduler's preset from ``presets`` (RTC's d
    and g, a fixed gap's g), then ``overrides``. Unknown fields of ``params`` and presets are ignored.
    """
    fields = {f.name for f in dataclasses.fields(SchedulerConfig)}
    out = {k: v for k, v in params.items() if k in fields}
    name = overrides.get("name", out.get("name"))
    if name != out.get("name"):
        out.update({k: v for k, v in presets.get(name, {}).items() if k in fields})
    return SchedulerConfig(**{**out, **overrides})


def scheduler_params(cfg: SchedulerConfig) -> dict:
    """The scheduler parameters as recorded in the bundle (``bundle.json["scheduler"]``)."""
    out = dataclasses.asdict(cfg)
    out["estimator_every"] = cfg.estimator_every
    return out
