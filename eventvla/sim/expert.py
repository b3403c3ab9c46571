"""Chunk sources and estimators that know the world: the scripted expert and the perturbation oracle.

They isolate the scheduler from the policy and the estimator. Both plug into the same Runtime,
schedulers, sim clock and delay d as the learned parts (``eventvla replay chunk_source=expert``,
``method=event_oracle``):

- :class:`ExpertChunks` answers each inference request with the H-step chunk the scripted
  teleoperator (``eventvla.sim.teleop``) would command from the request's tick on, planned from the
  scene as perceived *at the request*: chunk step k sees the snapshot of tick
  ``min(t + k - reaction_delay, t)``, so the operator's reaction delay is kept and nothing after the
  request is known. The operator's mind (phase, timers, noise) carries over from the previous plan
  at the step the request falls on; its motion restarts from the command the robot really executes
  (blended, dropped or held, whatever the scheduler did). It ignores RTC's guidance arguments: an
  expert row of ``rtc`` runs RTC's schedule (g, d, drop-elapsed) without the inpainting.
- :class:`PerturbationOracle` is an estimator whose score is 1 once the world has perturbed the scene
  after the anchor's observation, else 0; with :data:`ORACLE_THRESHOLD` and the bundle's
  ``consecutive`` count it triggers an event after the same two evaluations the learned estimator
  needs: an upper bound for it.

Usage:
    expert = ExpertChunks(world, horizon=50, seed=3)
    env = expert.watch(world)                   # records the scene at every tick
    runtime = Runtime(scheduler, expert, PerturbationOracle(world), SimClock())
    run_episode(env, runtime, max_steps=360)
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from eventvla.runtime.loop import ChunkResult, InferenceRequest
from eventvla.sim.scene import CONTROL_HZ
from eventvla.sim.teleop import REACTION_DELAY_S, ScriptedTeleop

#: Oracle scores are 0 or 1: any threshold between declares an event on a perturbation.
ORACLE_THRESHOLD = 0.5


class _Watched:
    """An env whose every observation's scene snapshot and setpoint the expert records (tick = index)."""

    def __init__(self, env: Any, expert: ExpertChunks):
        self.env, self.expert = env, expert

    def reset(self) -> Any:
        self.expert.reset()
        return self.expert._record(self.env.reset())

    def step(self, action: np.ndarray) -> Any:
        return self.expert._record(self.env.step(action))

    @property
    def done(self) -> bool:
        return self.env.done


class ExpertChunks:
    """The scripted teleoperator as a ``policy_fn(InferenceRequest) -> ChunkResult``.

    Args:
        world: The episode's ``World`` (its scene is what the operator perceives).
        horizon: Chunk length H.
        reaction_delay_s: The operator's perception delay (the recorder's default: 0.3 s).
        seed: The operator's per-episode variation (speeds, heights, tremor).
    """

    def __init__(self, world: Any, horizon: int, reaction_delay_s: float = REACTION_DELAY_S, seed: int = 0):
        self.world, self.horizon = world, int(horizon)
        self.reaction_delay_s, self.seed = float(reaction_delay_s), int(seed)
        self.delay_steps = int(round(self.reaction_delay_s * CONTROL_HZ))
        self.reset()

    def reset(self) -> None:
        self.scenes: list[dict[str, np.ndarray]] = []   # per tick: what the world looked like
        self.setpoints: list[np.ndarray] = []           # per tick: the command being executed
        self._plan_tick: int | None = None
        self._plan_minds: list[ScriptedTeleop] = []     # the mind before planning each step of the last plan

    def watch(self, env: Any) -> _Watched:
        """``env`` (the world, or a wrapper of it) with every observation recorded for the expert."""
        return _Watched(env, self)

    def _record(self, obs: Any) -> Any:
        self.scenes.append(self.world.scene_snapshot())
        self.setpoints.append(np.asarray(obs.setpoint, np.float64))
        return obs

    def _mind_at(self, tick: int) -> ScriptedTeleop:
        if self._plan_tick is None:
            return ScriptedTeleop(self.world, self.reaction_delay_s, seed=self.seed)
        k = min(tick - self._plan_tick, len(self._plan_minds) - 1)
        mind = self._plan_minds[k].clone()
        velocity = (self.setpoints[tick] - self.setpoints[tick - 1]) * CONTROL_HZ if tick > 0 else np.zeros(4)
        mind.resume_from(self.setpoints[tick][:3], velocity[:3])
        return mind

    def __call__(self, request: InferenceRequest) -> ChunkResult:
        t = int(request.tick)
        if t >= len(self.scenes):
            raise RuntimeError(f"expert asked for tick {t} but saw {len(self.scenes)} ticks: wrap the env with "
                               "ExpertChunks.watch(env)")
        actions, minds = imagine_chunk(self._mind_at(t), request.observation, t, self.scenes, self.horizon,
                                       self.delay_steps)
        self._plan_tick, self._plan_minds = t, minds
        return ChunkResult(actions=actions)


def imagine_chunk(mind: ScriptedTeleop, obs: Any, tick: int, scenes: list[dict[str, np.ndarray]], horizon: int,
                  delay_steps: int, keep_minds: bool = True) -> tuple[np.ndarray, list[ScriptedTeleop]]:
    """The H commands the operator ``mind`` would give from ``tick`` on, planned from the scene as perceived at
    the request: step k sees ``scenes[min(tick + k - delay_steps, tick)]`` (nothing after the request).

    ``mind`` is advanced through the plan (pass a clone to keep it). Returns the (H, 4) float32 commands
    and the mind before each step (:class:`ExpertChunks` carries the plan's mind over to the next request;
    ``keep_minds=False`` keeps none: a clone costs more than the step).
    """
    minds, actions = [], []
    state = np.asarray(obs.state, np.float32)
    for k in range(horizon):
        seen = scenes[max(0, min(tick + k - delay_steps, tick))]
        imagined = dataclasses.replace(obs, t=(tick + k) / CONTROL_HZ, state=state)
        if keep_minds:
            minds.append(mind.clone())
        action = mind.command(imagined, seen)
        actions.append(action)
        # the operator imagines the robot following the command; the gripper reading stays as measured
        state = np.array([*action[:3], obs.state[3]], np.float32)
    return np.asarray(actions, np.float32), minds


class PerturbationOracle:
    """Estimator from the world's own perturbation messages: score 1 when the scene changed since the anchor.

    The anchor is the inference's observation time. A perturbation message covers the interval from
    its time ``t`` to ``t + duration_s`` (the plate's slide; the hand appears at once: no duration);
    ``score`` is 1 when that interval overlaps ``(anchor, observation.t]``, i.e. the scene moved after
    the anchor's observation and the change is visible now. A slide still running at the anchor thus
    triggers again, as a learned estimator comparing images with the anchor would.
    """

    #: The anchor is the request's time, not the policy's vision features (eventvla.runtime.loop.Estimator).
    anchor_from_policy = False

    def __init__(self, world: Any):
        self.world = world

    def encode(self, observation: Any) -> float:
        return float(observation.t)

    def score(self, anchor: Any, observation: Any) -> float:
        now, since = float(observation.t) + 1e-9, float(anchor) + 1e-9
        return float(any(p.t <= now and p.t + float(p.details.get("duration_s", 0.0)) >= since
                         for p in self.world.perturbations))
