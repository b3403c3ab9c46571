"""``lerobot-rollout --strategy.type=eventvla``: lerobot's base strategy plus the event engine and a record.

What it adds to ``--strategy.type=base`` (autonomous, no dataset):

* with ``--inference.type=event`` it replaces the placeholder engine lerobot built with
  :class:`eventvla.lerobot_plugin.engine.EventInferenceEngine` (lerobot's engine factory is closed);
  any other engine (``sync``, ``rtc``) runs as lerobot built it;
* with eventvla's sim robot (``--robot.type=eventvla_sim``) the world's end of episode ends the run,
  and the robot does not return to its start pose;
* on teardown it writes ``<output_dir>/rollout.json``: the engine, the episode outcome (the sim robot's
  stages, times, perturbations, held and starved ticks) and the accounting. For ``event`` that is
  eventvla's runtime accounting (causes, executed actions per chunk, deadline misses); for lerobot's
  engines it is what can be seen from outside them: the policy's chunk predictions (counted and timed
  by wrapping ``predict_action_chunk``), and the robot's sent and held ticks.

Usage:
    lerobot-rollout --strategy.type=eventvla --strategy.output_dir=runs/rollout/event_s3 \
        --inference.type=event --inference.bundle=... --robot.type=eventvla_sim ...
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lerobot.rollout import BaseStrategy, RolloutStrategyConfig

from eventvla.io import atomic_write_json
from eventvla.lerobot_plugin.engine import STRATEGY_TYPE, EventInferenceConfig, EventInferenceEngine
from eventvla.lerobot_plugin.robot import EventvlaSim
from eventvla.provenance import versions

logger = logging.getLogger(__name__)

RECORD_FILE = "rollout.json"
RECORD_FORMAT = "eventvla.lerobot_rollout/1"


@RolloutStrategyConfig.register_subclass(STRATEGY_TYPE)
@dataclass
class EventvlaStrategyConfig(RolloutStrategyConfig):
    """Options of ``--strategy.type=eventvla``.

    Attributes:
        output_dir: Where ``rollout.json`` goes ("" = nowhere).
    """

    supports_interactive = False
    supports_sim_robot = False

    output_dir: str = ""


class _ChunkCounter:
    """Counts and times a policy's ``predict_action_chunk`` calls (lerobot's engines, seen from outside)."""

    def __init__(self, policy: Any):
        self.seconds: list[float] = []
        inner = policy.predict_action_chunk

        @functools.wraps(inner)
        def counted(*args: Any, **kwargs: Any) -> Any:
            start = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                self.seconds.append(time.perf_counter() - start)

        policy.predict_action_chunk = counted

    def summary(self, sent_ticks: int) -> dict:
        n = len(self.seconds)
        return {"inferences": n, "mean_inference_s": sum(self.seconds) / n if n else None,
                "executed_per_chunk_mean": sent_ticks / n if n else None,
                "deadline_misses": None}  # lerobot's engines do not expose their planned delay


class EventvlaStrategy(BaseStrategy):
    """See the module docstring."""

    def __init__(self, config: EventvlaStrategyConfig):
        super().__init__(config)
        self._counter: _ChunkCounter | None = None
        self._started_s = 0.0

    def setup(self, ctx: Any) -> None:
        cfg = ctx.runtime.cfg
        if isinstance(cfg.inference, EventInferenceConfig):
            ctx.policy.inference = EventInferenceEngine(cfg.inference, ctx.policy.policy, task=cfg.task,
                                                        ordered_action_keys=ctx.data.ordered_action_keys,
                                                        hold=_hold_of(ctx.hardware.robot_wrapper))
        else:
            self._counter = _ChunkCounter(ctx.policy.policy)
        robot = ctx.hardware.robot_wrapper.inner
        if isinstance(robot, EventvlaSim):
            robot.on_done = ctx.runtime.shutdown_event.set  # the episode's end ends the run, as Ctrl-C would
        self._started_s = time.perf_counter()
        super().setup(ctx)

    def teardown(self, ctx: Any) -> None:
        cfg = ctx.runtime.cfg
        robot = ctx.hardware.robot_wrapper.inner
        outcome = robot.outcome() if isinstance(robot, EventvlaSim) else None
        wall_s = time.perf_counter() - self._started_s
        engine = ctx.policy.inference
        try:
            self._teardown_hardware(ctx.hardware, return_to_initial_position=(
                cfg.return_to_initial_position and not isinstance(robot, EventvlaSim)))
        finally:
            if self.config.output_dir:
                self._write_record(cfg, engine, outcome, wall_s)

    def _write_record(self, cfg: Any, engine: Any, outcome: dict | None, wall_s: float) -> Path:
        if isinstance(engine, EventInferenceEngine):
            accounting = {"source": "eventvla.runtime", **engine.records()}
        elif self._counter is not None:
            sent = outcome["ticks"] - outcome["held_ticks"] if outcome else 0
            accounting = {"source": "outside lerobot's engine", "summary": self._counter.summary(sent)}
        else:  # setup failed before the engine was known
            accounting = None
        record = {"format": RECORD_FORMAT, "engine": cfg.inference.type,
                  "inference": _jsonable(dataclasses.asdict(cfg.inference)), "task": cfg.task,
                  "fps": cfg.fps, "wall_s": wall_s, "outcome": outcome, "accounting": accounting,
                  "policy_path": str(cfg.policy.pretrained_path), "versions": versions()}
        path = Path(self.config.output_dir) / RECORD_FILE
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(path, record)
        logger.info("eventvla strategy: wrote %s", path)
        return path


def _hold_of(wrapper: Any) -> Any:
    """lerobot's hold of this robot (its own ``hold()`` or a position hold), or None when it has none."""
    if not wrapper.supports_hold:
        try:
            wrapper.configure_hold()
        except ValueError:
            logger.warning("%s supports no hold: nothing is sent until the first chunk arrives", wrapper.robot_type)
            return None
    return wrapper.hold


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return str(value)
