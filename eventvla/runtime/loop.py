"""The control loop: a step-wise runtime that turns observations into actions at the control rate.

Each ``Runtime.step(observation)`` is one control tick, in this order:

1. a pending inference whose chunk is available joins the buffer (the scheduler's merge rule);
   its vision features become the estimator's anchor;
2. if no inference is running and the scheduler uses the estimator, every ``estimator_every``
   ticks counted from the arrival, the estimator scores this observation against the anchor
   (so estimation and inference never overlap);
3. the scheduler may start an inference from this observation (cause ``initial``/``gap``/``event``);
4. the next buffered action is executed, or the robot holds its last target when the buffer is empty
   (before anything was executed: the command it is already executing, ``hold_fn(observation)``,
   by default the observation's ``setpoint``; never its measured state, which for a gripper that
   squeezes an object is not the command that keeps it squeezed).

Faults, each answered here so that every caller (``Controller``, the replay, the lerobot-rollout
engine) gets the same response:

* a chunk that arrives after the buffer ran out: the robot held its last command meanwhile (the
  starved ticks are counted);
* an inference that raised, or a chunk with NaN/Inf values or the wrong shape: the chunk is rejected
  (never executed, ``ChunkRecord.rejected`` says why), what is buffered goes on executing, and the
  scheduler asks again at its next decision; after ``max_failures`` rejections in a row the runtime
  stops (:class:`RuntimeStopped`, ``summary()["stopped"]``) and the robot is left holding;
* an estimator that raised or returned a non-finite score: nothing is scored on that tick (counted
  in ``estimator_failures``), so the gap schedule goes on and a broken estimator never fires events;
* an observation whose camera frames are older than ``max_frame_age_s`` (its ``image_age_s``, as the
  robot driver or the sim's camera-stall fault reports it): nothing is scored on it and no inference
  starts from it (both counted in ``stale_frames``); the scheduler asks again on the next tick;
* an estimator evaluation that outlasts its slot (``estimator_latency``, a latency model of its compute
  time in ticks, planned 1): its score counts from its last tick on, and every evaluation due while
  it still computes is skipped (``estimator_slot_misses``);
* a wall-clock inference worker that died, or an inference running past the clock's ``timeout_s``
  (``ThreadClock``): detected on the next tick; the chunk is rejected and the runtime stops at once
  (nothing can run on a dead or hung worker).

With the scheduler's ``adaptive_margin``, every accepted chunk's measured delay feeds its estimate of
d (``ChunkScheduler.observe_delay``); the estimate starts from the planned d in every episode.

The caller supplies the policy (``policy_fn(request) -> ChunkResult``), the estimator (an object with
``encode(obs)`` and ``score(anchor, obs)``, e.g. ``eventvla.runtime.api.BundleEstimator``) and, for
whole episodes, an environment with ``reset() -> obs``, ``step(action) -> obs`` and ``done``.

Usage:
    rt = Runtime(build_scheduler(cfg, threshold), policy_fn, estimator, SimClock())
    result = run_episode(world, rt, max_steps=600)     # result.summary, result.records
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from eventvla.runtime.accounting import Accounting, ChunkRecord, TickRecord
from eventvla.runtime.blending import ActionBuffer, merge_chunk
from eventvla.runtime.clock import Clock, Job, SimClock
from eventvla.runtime.schedulers import ChunkScheduler


@dataclass
class InferenceRequest:
    """What the runtime asks the policy for.

    Attributes:
        observation: The observation of the tick the inference starts at.
        tick: That tick.
        chunk_id: Index of this inference in the episode (seed the flow noise with it).
        inference_delay: RTC's d (None unless the scheduler is guided).
        prev_chunk_left_over: RTC's leftover: the buffered actions not yet executed at this tick,
            (n, action_dim) robot units, absolute (None unless guided, or when the buffer is empty).
            The policy maps them into its own model space relative to *this* request's state
            (``PolicyHandle.actions_to_model``), the frame the new chunk is predicted in.
        execution_horizon: RTC's s (None unless guided).
    """

    observation: Any
    tick: int
    chunk_id: int
    inference_delay: int | None = None
    prev_chunk_left_over: np.ndarray | None = None
    execution_horizon: int | None = None


@dataclass
class ChunkResult:
    """What the policy returns.

    Attributes:
        actions: (H, action_dim) robot units, absolute targets.
        features: The vision features of the request's observation, captured in the same forward
            (the estimator's anchor), or None: then the estimator encodes the observation itself.
    """

    actions: np.ndarray
    features: Any = None


class Estimator(Protocol):
    """What scores the scene against the anchor.

    An estimator may set ``anchor_from_policy = False`` (class attribute; default True when absent):
    its anchor is then always ``encode(observation)`` of the inference's observation, never the
    policy's vision features (e.g. the sim's perturbation oracle, whose anchor is the request's time).
    """

    def encode(self, observation: Any) -> Any:
        """Anchor features of an observation (used when the policy returns none, or always when the
        estimator does not take the policy's)."""

    def score(self, anchor: Any, observation: Any) -> float:
        """Event score of ``observation`` against the anchor features."""


PolicyFn = Callable[[InferenceRequest], ChunkResult]


class RuntimeStopped(RuntimeError):
    """The runtime stopped safely: ``max_failures`` inferences in a row were rejected (the message and
    ``Accounting.stopped`` say why); the robot must hold its last command."""


class Runtime:
    """Step-wise runtime (one call per control tick). See the module docstring for the tick order.

    Args:
        scheduler: A ChunkScheduler (``build_scheduler``).
        policy_fn: ``policy_fn(InferenceRequest) -> ChunkResult``.
        estimator: Needed when ``scheduler.uses_estimator``.
        clock: ``SimClock()`` (default) or ``ThreadClock``.
        hold_fn: Action to send while the buffer is empty and nothing was executed yet: the command
            the robot is executing. Default: the observation's ``setpoint`` (attribute or dict key);
            an observation without one is an error (a real robot must be told what to hold).
        max_failures: Rejected inferences in a row after which the runtime stops (:class:`RuntimeStopped`).
        max_frame_age_s: Oldest camera frames scored or sent to the policy (None: no bound).
        frame_age_fn: The age (s) of an observation's camera frames, or None when unknown; default
            its ``image_age_s`` (attribute or dict key).
        estimator_latency: A ``LatencyModel`` of each estimator evaluation's compute time in ticks
            (planned 1: done within its own tick); None: every evaluation takes no time.
    """

    def __init__(self, scheduler: ChunkScheduler, policy_fn: PolicyFn, estimator: Estimator | None = None,
                 clock: Clock | None = None, hold_fn: Callable[[Any], np.ndarray] | None = None,
                 max_failures: int = 3, max_frame_age_s: float | None = None,
                 frame_age_fn: Callable[[Any], float | None] | None = None, estimator_latency: Any = None):
        if scheduler.uses_estimator and estimator is None:
            raise ValueError(f"scheduler {scheduler.name!r} needs an estimator")
        if max_failures < 1:
            raise ValueError(f"max_failures = {max_failures}: expected >= 1")
        if max_frame_age_s is not None and not max_frame_age_s > 0:
            raise ValueError(f"max_frame_age_s = {max_frame_age_s}: expected > 0 s or None")
        self.max_failures = int(max_failures)
        self.max_frame_age_s = max_frame_age_s
        self.frame_age_fn = frame_age_fn or frame_age_of
        self.estimator_latency = estimator_latency
        self.scheduler, self.policy_fn, self.estimator = scheduler, policy_fn, estimator
        self.clock = clock if clock is not None else SimClock()
        self.hold_fn = hold_fn or setpoint_of
        self.reset()

    def reset(self) -> None:
        """Starts a new episode (clears the buffer, the anchor and the accounting)."""
        self.scheduler.reset()
        self.scheduler.forget_delays()
        self.buffer = ActionBuffer()
        self.accounting = Accounting()
        self._job: tuple[Job, ChunkRecord, Any] | None = None
        self._anchor: Any = None
        self._arrival_tick: int | None = None
        self._chunk_id: int | None = None  # the chunk the buffer's actions belong to
        self._last_action: np.ndarray | None = None
        self._failures = 0  # rejected inferences in a row
        self._action_dim: int | None = None
        self._pending_score: tuple[int, TickRecord, float] | None = None  # (ready tick, row, score)
        self._estimator_busy_until = -1
        self.score_due = False

    @property
    def inference_running(self) -> bool:
        return self._job is not None

    def step(self, observation: Any) -> np.ndarray:
        """One control tick: the action to send now (float32 (action_dim,))."""
        row = self.begin_tick(observation)
        if self.score_due:  # a failed estimator scores nothing: the gap schedule goes on
            self.record_score(row, _score_one(self, observation))
        return self.finish_tick(observation, row)

    # The tick in three parts, so that a caller stepping several runtimes in lockstep can score all of
    # their observations in one batched estimator call (eventvla.sim.closed_loop); ``step`` is the
    # three in a row and the only order they may run in.
    def begin_tick(self, observation: Any) -> TickRecord:
        """Tick order 1: advances the clock and joins an available chunk; sets :attr:`score_due`."""
        tick = self.clock.next_tick()
        row = TickRecord(tick=tick, chunk_id=None, held=False)
        if self._job is not None:
            self._check_worker(tick)
            if self.clock.ready(self._job[0]):
                row.arrived = self._arrive(tick)
        sched = self.scheduler
        if self._pending_score is not None and tick >= self._pending_score[0]:
            _ready, scored_row, value = self._pending_score
            self._pending_score = None
            scored_row.score = value
            sched.observe_score(value)
        self.score_due = bool(sched.uses_estimator and self._job is None and self._arrival_tick is not None
                              and (tick - self._arrival_tick) % sched.estimator_every == 0)
        if self.score_due and tick <= self._estimator_busy_until:
            self.score_due = False
            self.accounting.estimator_slot_misses += 1
        if self.score_due and self._stale(observation, tick, "score"):
            self.score_due = False
        return row

    def _stale(self, observation: Any, tick: int, refused: str) -> bool:
        """Whether the observation's frames are past ``max_frame_age_s`` (then counted as refused)."""
        if self.max_frame_age_s is None:
            return False
        age = self.frame_age_fn(observation)
        if age is None or age <= self.max_frame_age_s:
            return False
        self.accounting.stale_frame(tick, float(age), refused)
        return True

    def _check_worker(self, tick: int) -> None:
        """Stops at once when the clock says the running inference can never deliver (dead or hung worker)."""
        failure = getattr(self.clock, "failure", None)
        problem = failure(self._job[0]) if failure is not None else None
        if problem:
            _job, rec, _obs = self._job
            self._job = None
            self.accounting.reject(rec, tick, problem)
            self._stop(f"tick {tick}: {problem}")

    def _stop(self, reason: str) -> None:
        """The one way the runtime stops: the reason goes into the accounting, then RuntimeStopped."""
        self.accounting.stopped = reason
        raise RuntimeStopped(reason)

    @property
    def anchor(self) -> Any:
        """The estimator's anchor features (of the chunk in execution's observation)."""
        return self._anchor

    def record_score(self, row: TickRecord, score: float | str) -> None:
        """Tick order 2 (only when :attr:`score_due`): the estimator's score of this tick's observation;
        a non-finite score, or a string (what the estimator raised), is counted as a failure and not scored."""
        value = None if isinstance(score, str) else float(score)
        if value is None or not np.isfinite(value):
            self.accounting.estimator_failure(row.tick, score if isinstance(score, str) else f"non-finite score {value}")
            return
        ticks = 1 if self.estimator_latency is None else int(self.estimator_latency.sample(1))
        if ticks > 1:  # computes over this tick and the next ticks - 1: counts from its last one
            self._pending_score = (row.tick + ticks - 1, row, value)
            self._estimator_busy_until = row.tick + ticks - 1
            return
        row.score = value
        self.scheduler.observe_score(row.score)

    def finish_tick(self, observation: Any, row: TickRecord) -> np.ndarray:
        """Tick order 3 and 4: maybe starts an inference, then executes (or holds) the next action."""
        sched = self.scheduler
        tick = row.tick
        self.score_due = False
        if self._job is None:
            since = None if self._arrival_tick is None else tick - self._arrival_tick
            cause = sched.start_cause(steps_since_arrival=since, buffer_len=len(self.buffer),
                                      have_chunk=self._arrival_tick is not None)
            if cause is not None and not self._stale(observation, tick, "inference"):
                self._start(cause, tick, since, observation)
                row.started = cause

        action = self.buffer.pop()
        if action is None:
            row.held = True
            out = self._last_action if self._last_action is not None else self.hold_fn(observation)
        else:
            row.chunk_id = self._chunk_id
            out = self._last_action = action
        self.accounting.execute(row, action, self._chunk_id if action is not None else None)
        return np.asarray(out, dtype=np.float32)

    def _start(self, cause: str, tick: int, since: int | None, observation: Any) -> None:
        sched = self.scheduler
        rec = self.accounting.start(cause, tick, since, sched.delay_steps)
        if getattr(sched, "adaptive_margin", False):
            rec.delay_estimate = sched.delay_estimate
        request = InferenceRequest(observation=observation, tick=tick, chunk_id=rec.chunk_id)
        if sched.guided:
            request.inference_delay = sched.delay_steps
            request.prev_chunk_left_over = self.buffer.actions.copy() if len(self.buffer) else None
            request.execution_horizon = sched.execution_horizon
        sched.reset()  # a new anchor: the consecutive count starts again
        self._pending_score = None  # a score of the old anchor still computing is of no use any more
        try:
            job = self.clock.submit(lambda: self.policy_fn(request), sched.delay_steps)
        except RuntimeError as err:  # a wall clock whose worker is gone: nothing can run any more
            self.accounting.reject(rec, tick, str(err))
            self._stop(f"tick {tick}: {err}")
        self._job = (job, rec, observation)

    def _checked(self, job: Job) -> tuple[np.ndarray, Any]:
        """The job's (actions, features), or ValueError saying why the chunk cannot be executed."""
        result: ChunkResult = job.result()
        actions = np.asarray(result.actions, dtype=np.float32)
        want = (self.scheduler.horizon, self._action_dim or (actions.shape[-1] if actions.ndim == 2 else -1))
        if actions.shape != want:
            raise ValueError(f"chunk of shape {tuple(actions.shape)}; expected ({want[0]}, "
                             f"{'action_dim' if self._action_dim is None else self._action_dim})")
        if not np.isfinite(actions).all():
            raise ValueError(f"chunk with {int((~np.isfinite(actions)).sum())} non-finite values")
        return actions, result.features

    def _arrive(self, tick: int) -> int | None:
        job, rec, observation = self._job
        self._job = None
        try:
            actions, features = self._checked(job)
        except Exception as err:  # rejected: never executed; the buffer goes on, the scheduler asks again
            self.accounting.reject(rec, tick, f"{type(err).__name__}: {err}")
            self._failures += 1
            if self._failures >= self.max_failures:
                self._stop(f"{self._failures} inferences in a row rejected, the last at tick {tick}: {rec.rejected}")
            return None
        self._failures, self._action_dim = 0, actions.shape[1]
        elapsed = tick - rec.start_tick
        self.scheduler.observe_delay(elapsed)
        overlap = merge_chunk(self.buffer, actions, self.scheduler.merge_rule, beta=self.scheduler.beta,
                              elapsed_steps=elapsed)
        dropped = elapsed if self.scheduler.merge_rule == "drop_elapsed" else 0
        self.accounting.arrive(rec, tick, overlap, dropped, job.wall_s)
        if self.scheduler.uses_estimator:
            # the anchor is the inference's own observation: cached from the policy's forward
            from_policy = getattr(self.estimator, "anchor_from_policy", True)
            self._anchor = (features if from_policy and features is not None
                            else self.estimator.encode(observation))
        self._arrival_tick, self._chunk_id = tick, rec.chunk_id
        return rec.chunk_id

    def close(self) -> None:
        self.clock.close()


def _observed(observation: Any, name: str) -> Any:
    """``observation.<name>`` or ``observation[name]`` (a dict observation), else None."""
    value = getattr(observation, name, None)
    if value is None and isinstance(observation, dict):
        value = observation.get(name)
    return value


def frame_age_of(observation: Any) -> float | None:
    """How old the observation's camera frames are (s): its ``image_age_s`` (attribute or dict key), or
    None when it does not say."""
    age = _observed(observation, "image_age_s")
    return None if age is None else float(age)


def setpoint_of(observation: Any) -> np.ndarray:
    """The command the robot is executing (``observation.setpoint`` or ``observation["setpoint"]``)."""
    setpoint = _observed(observation, "setpoint")
    if setpoint is None:
        raise ValueError("the robot must hold before the first chunk arrives, but the observation has no "
                         "'setpoint' (the command it is executing); pass hold_fn= to Runtime/Controller. "
                         "Holding the measured state is not holding the command: a gripper squeezing an "
                         "object measures its width and would open to it")
    return np.asarray(setpoint, dtype=np.float32)


@dataclass
class EpisodeResult:
    """Outcome of ``run_episode``: the accounting rows and summary, the executed actions."""

    summary: dict
    records: dict
    actions: np.ndarray
    steps: int
    info: dict = field(default_factory=dict)


def run_episode(env: Any, runtime: Runtime, max_steps: int,
                on_step: Callable[[int, Any, np.ndarray], None] | None = None) -> EpisodeResult:
    """Drives ``env`` with ``runtime`` for at most ``max_steps`` control ticks.

    Args:
        env: ``reset() -> obs``, ``step(action) -> obs``, and optionally a ``done`` attribute
            (e.g. ``eventvla.sim.world.World``); the world steps on every tick, also while the
            robot holds during inference.
        runtime: The runtime (reset here).
        max_steps: Tick limit.
        on_step: Called as ``on_step(tick, obs, action)`` after each tick (logging, rendering).

    Returns:
        EpisodeResult with ``summary`` (``Accounting.summary()``) and ``records`` (``to_dict()``).
    """
    hooks = None if on_step is None else [on_step]
    return run_episodes([env], [runtime], max_steps, on_step=hooks)[0]


def _score_one(rt: Runtime, observation: Any) -> float | str:
    try:
        return float(rt.estimator.score(rt.anchor, observation))
    except Exception as err:  # counted by record_score; the gap schedule goes on
        return f"{type(err).__name__}: {err}"


def score_all(runtimes: list[Runtime], observations: list[Any]) -> list[float | str]:
    """The estimator scores of several runtimes' observations against their anchors: one batched call
    per group of estimators that share a ``batch_key`` and have ``score_batch(anchors, observations)``
    (e.g. ``eventvla.runtime.api.BundleEstimator``), one ``score`` call each otherwise. A score that
    could not be computed is the error's text (:meth:`Runtime.record_score` counts it); a batch that
    fails is scored one by one, so one bad observation costs only its own score."""
    scores: list[float | str | None] = [None] * len(runtimes)
    groups: dict[Any, list[int]] = {}
    for i, rt in enumerate(runtimes):
        key = getattr(rt.estimator, "batch_key", None)
        if key is None or not hasattr(rt.estimator, "score_batch"):
            scores[i] = _score_one(rt, observations[i])
        else:
            groups.setdefault(key, []).append(i)
    for idx in groups.values():
        est = runtimes[idx[0]].estimator
        try:
            values = est.score_batch([runtimes[i].anchor for i in idx], [observations[i] for i in idx])
        except Exception:
            values = [_score_one(runtimes[i], observations[i]) for i in idx]
        for i, value in zip(idx, values, strict=True):
            scores[i] = value if isinstance(value, str) else float(value)
    return scores


def run_episodes(envs: list[Any], runtimes: list[Runtime], max_steps: int,
                 on_step: list[Callable[[int, Any, np.ndarray], None] | None] | None = None) -> list[EpisodeResult]:
    """Drives several environments in lockstep, each with its own runtime, for at most ``max_steps`` ticks.

    Every tick each runtime not yet done runs the tick order of :meth:`Runtime.step`, but the
    estimator scores of all runtimes due to score are computed together (:func:`score_all`), so
    that a batching estimator answers them in one forward; policies that batch their requests
    (``eventvla.runtime.api.BatchedPolicy``) likewise answer every request of a tick together. An
    environment that is ``done`` stops, and so does one whose runtime stopped (:class:`RuntimeStopped`:
    its robot is left holding; ``summary["stopped"]`` says why); the others go on. With one
    environment this is :func:`run_episode`.

    Args:
        envs, runtimes: One runtime per environment (each is reset here).
        max_steps: Tick limit of every episode.
        on_step: Per environment, ``on_step(tick, obs, action)`` after each of its ticks (or None).
    """
    hooks = on_step or [None] * len(envs)
    for rt in runtimes:
        rt.reset()
    obs = [env.reset() for env in envs]
    actions: list[list[np.ndarray]] = [[] for _ in envs]
    active = list(range(len(envs)))
    for tick in range(max_steps):
        if not active:
            break
        rows = {}
        for i in active:
            try:
                rows[i] = runtimes[i].begin_tick(obs[i])
            except RuntimeStopped:
                continue  # stopped safely: this episode ends here, holding
        due = [i for i in rows if runtimes[i].score_due]
        for i, score in zip(due, score_all([runtimes[i] for i in due], [obs[i] for i in due]), strict=True):
            runtimes[i].record_score(rows[i], score)
        still = []
        for i in rows:
            action = runtimes[i].finish_tick(obs[i], rows[i])
            actions[i].append(action)
            obs[i] = envs[i].step(action)
            if hooks[i] is not None:
                hooks[i](tick, obs[i], action)
            if not getattr(envs[i], "done", False):
                still.append(i)
        active = still
    out = []
    for i, rt in enumerate(runtimes):
        records = rt.accounting.to_dict()
        out.append(EpisodeResult(summary=records["summary"], records=records,
                                 actions=np.asarray(actions[i], np.float32), steps=len(actions[i])))
    return out
