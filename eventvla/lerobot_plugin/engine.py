"""The event-triggered inference engine for ``lerobot-rollout`` (``--inference.type=event``).

lerobot 0.7 picks its engine in ``lerobot.inference.factory.create_inference_engine``, a closed
``isinstance`` chain, so a new ``InferenceEngineConfig`` type parses but cannot build itself there.
:class:`EventInferenceConfig` therefore subclasses ``SyncInferenceConfig`` (lerobot builds its cheap
sync engine for it, never called) and eventvla's strategy (``--strategy.type=eventvla``,
:mod:`eventvla.lerobot_plugin.strategy`) puts :class:`EventInferenceEngine` in its place before the
control loop starts; the config refuses ``--inference.type=event`` given on the command line with
another strategy (the placeholder would run plain per-tick inference).

The engine is eventvla's runtime (``eventvla.runtime.api.Controller``) behind lerobot's engine
interface: every ``get_action`` is one control tick. The bundle's estimator scores the observation
against the anchor of the chunk in execution (its vision features, captured in the policy's own
forward) every ``estimator_every`` ticks; two consecutive scores over the task's threshold request a
chunk at once (cause ``event``), otherwise the next request starts after H - d executed actions
(cause ``gap``); chunks join the buffer with the paper's blend weights
(``eventvla.runtime.blending``), not lerobot's RTC merge. The policy is the one lerobot loaded,
wrapped with eventvla's processors (``PolicyHandle``). Until the first chunk arrives the robot must
keep executing the command it has: ``get_action`` then calls ``hold`` (lerobot's own
``robot_wrapper.hold()``, which the strategy passes) and returns None (lerobot sends nothing on that
tick; its own hold runs only when an engine denies dispatch, which would also stop the runtime's
tick). ``stop`` writes the runtime's accounting (causes, executed
actions per chunk, deadline misses, per-tick scores) when ``accounting_path`` is set.

When the runtime stops safely (``RuntimeStopped``: repeated rejected chunks, a dead or hung inference
worker) the engine logs the reason once, writes the accounting, and from then on holds on every tick
(``hold`` and None) until lerobot ends the episode: the robot keeps its last command, never goes limp
as a crash and disconnect would leave it. ``stopped`` says why.

Usage:
    lerobot-rollout --strategy.type=eventvla --inference.type=event --inference.bundle=runs/sim/bundle \
        --inference.bundle_task=pick_place --policy.path=runs/sim/lerobot_policy ...
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs import parser
from lerobot.inference import InferenceEngine, InferenceEngineConfig, SyncInferenceConfig

from eventvla.errors import InputError
from eventvla.io import atomic_write_json
from eventvla.keys import STATE
from eventvla.policy.adapter import handle_for_lerobot_policy
from eventvla.runtime.api import Controller
from eventvla.runtime.bundle import TRIGGERS
from eventvla.runtime.loop import RuntimeStopped

logger = logging.getLogger(__name__)

ENGINE_TYPE = "event"
STRATEGY_TYPE = "eventvla"  # eventvla.lerobot_plugin.strategy registers it under this name


@InferenceEngineConfig.register_subclass(ENGINE_TYPE)
@dataclass
class EventInferenceConfig(SyncInferenceConfig):
    """``--inference.type=event``: eventvla's scheduler on the bundle's estimator.

    Attributes:
        bundle: The deployment bundle folder (``eventvla export``).
        bundle_task: The task whose threshold applies (a key of the bundle's thresholds, e.g.
            ``pick_place``; lerobot's ``--task`` is the instruction the policy reads).
        scheduler: A scheduler recorded in the bundle (``event``; ``fixed_gap``/``sync`` for ablations).
        threshold: Overrides the bundle's threshold of ``bundle_task``.
        trigger: The bundle's estimator that declares events: ``decoder`` (the learned event decoder)
            or ``featdist`` (the training-free feature distance, its own threshold and cameras).
        clock: ``wall``: inference on a worker thread, a chunk joins when it is done (a robot);
            ``sim``: inference runs inside the tick and its chunk joins exactly d ticks later
            (reproducible episodes in the sim world).
        seed: Flow-noise seed (per chunk: seed and chunk index).
        threads: torch CPU threads of the process (``eventvla replay``'s ``threads``, 1 there); 0 leaves
            torch's default (one per core). torch's kernels round by their thread count (the bilinear
            resize of 64 px frames up to an 84 px policy differs in the last bit between 1 and 2
            threads), so only the replay's count gives the replay's run to the last bit.
        accounting_path: Where ``stop`` writes the accounting JSON ("" = nowhere).
        delay_steps, gap_steps: Override the bundle's d and g (None: recorded values).
    """

    bundle: str = ""
    bundle_task: str = ""
    scheduler: str = "event"
    threshold: float | None = None
    trigger: str = "decoder"
    clock: str = "wall"
    seed: int = 0
    threads: int = 0
    accounting_path: str = ""
    delay_steps: int | None = None
    gap_steps: int | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.bundle:
            raise InputError("--inference.type=event needs --inference.bundle=<bundle folder>")
        if self.trigger not in TRIGGERS:
            raise InputError(f"--inference.trigger={self.trigger!r}: expected one of {list(TRIGGERS)}")
        if self.clock not in ("wall", "sim"):
            raise InputError(f"--inference.clock={self.clock!r}: expected 'wall' or 'sim'")
        if self.threads < 0:
            raise InputError(f"--inference.threads={self.threads}: expected >= 0 (0: torch's default)")
        # Another strategy would run the placeholder sync engine lerobot builds for this config, i.e.
        # plain per-tick inference, silently. Read from the command line, as lerobot reads --policy.path.
        strategy = parser.get_type_arg("strategy")
        if parser.parse_arg("inference.type") == ENGINE_TYPE and strategy != STRATEGY_TYPE:
            raise InputError(f"--inference.type={ENGINE_TYPE} needs --strategy.type={STRATEGY_TYPE} (got "
                             f"{strategy or 'the default, base'}): lerobot's engine factory cannot build it, "
                             "eventvla's strategy installs it")

    def overrides(self) -> dict[str, int]:
        return {k: v for k, v in (("delay_steps", self.delay_steps), ("gap_steps", self.gap_steps)) if v is not None}


def _no_command(_observation: Any) -> np.ndarray:
    # The runtime's "nothing executed yet" hold: the engine answers None instead and lerobot holds.
    return np.full(1, np.nan, dtype=np.float32)


class EventInferenceEngine(InferenceEngine):
    """eventvla's runtime as a lerobot inference engine (see the module docstring).

    Args:
        config: The engine's options.
        policy: The policy lerobot loaded from ``--policy.path`` (an eventvla checkpoint exported
            with ``eventvla.policy.adapter.export_lerobot_checkpoint``).
        task: The instruction (lerobot's ``--task``).
        ordered_action_keys: The robot's action keys in the policy's action order.
        hold: Called on the ticks before anything was executed (keeps the robot's current command;
            lerobot's ``ThreadSafeRobot.hold``); None: nothing is sent on those ticks.
    """

    def __init__(self, config: EventInferenceConfig, policy: Any, task: str, ordered_action_keys: list[str],
                 hold: Callable[[], None] | None = None):
        super().__init__(task=task)
        self.config = config
        if config.threads > 0:  # before the first forward: the replay's float order (Replayer's threads)
            torch.set_num_threads(config.threads)
        self._hold = hold
        checkpoint = policy.config.pretrained_path
        self.handle = handle_for_lerobot_policy(policy, checkpoint)
        exported_for = self.handle.metadata.get("adapter_task")
        if exported_for and config.bundle_task and exported_for != config.bundle_task:
            raise InputError(f"--policy.path={checkpoint} holds the LoRA adapter of task {exported_for!r}, "
                             f"--inference.bundle_task={config.bundle_task!r}: export the policy for that task "
                             "(python -m eventvla.lerobot_plugin.export_policy ... --task)")
        if len(ordered_action_keys) != self.handle.action_dim:
            raise InputError(f"the robot takes {len(ordered_action_keys)} actions {ordered_action_keys}; the "
                             f"policy at {checkpoint} predicts {self.handle.action_dim}")
        self.controller = Controller(config.bundle, self.handle, scheduler=config.scheduler,
                                     task=config.bundle_task or None, clock=config.clock, seed=config.seed,
                                     hold_fn=_no_command, threshold=config.threshold, trigger=config.trigger,
                                     **config.overrides())
        self._started = False
        self.stopped: str | None = None
        logger.info("EventInferenceEngine: %r, bundle %s", self.controller.runtime.scheduler, config.bundle)

    @property
    def control_thread_owns_policy(self) -> bool:
        # The runtime's worker thread (wall clock) or the control thread (sim clock) runs the policy;
        # text queries are not served (pi05 has no text head), so there is nothing to hand over.
        return True

    def start(self) -> None:
        self._started = True

    def stop(self) -> None:
        if self.config.accounting_path:
            self.write_accounting(self.config.accounting_path)
        self.controller.close()

    def reset(self) -> None:
        self.controller.reset()
        self._discard_task_change()

    def get_action(self, obs_frame: dict | None) -> torch.Tensor | None:
        """One control tick of eventvla's runtime; None while nothing was executed yet (hold)."""
        if obs_frame is None:
            return None
        task, _ = self._take_task()
        if self.stopped is not None:
            return self._hold_tick()
        observation = dict(obs_frame)
        observation[STATE] = np.asarray(observation[STATE], dtype=np.float32)
        observation["task"] = task
        try:
            action = self.controller.step(observation)
        except RuntimeStopped as err:
            self.stopped = str(err)
            logger.error("EventInferenceEngine: the runtime stopped safely (%s); holding the last command "
                         "until the episode ends", err)
            if self.config.accounting_path:
                self.write_accounting(self.config.accounting_path)
            return self._hold_tick()
        self._set_dispatched_task(task)
        if action.shape[0] != self.handle.action_dim or np.isnan(action).any():
            if self._hold is not None:
                self._hold()
            return None
        return torch.from_numpy(action)

    def _hold_tick(self) -> None:
        if self._hold is not None:
            self._hold()
        return None

    def records(self) -> dict:
        """The runtime's accounting (``eventvla.runtime.accounting``), JSON-able."""
        return self.controller.records()

    def write_accounting(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        sched = self.controller.runtime.scheduler
        atomic_write_json(path, {"engine": ENGINE_TYPE, "scheduler": repr(sched), "threshold": sched.threshold,
                                 "clock": self.config.clock, "stopped": self.stopped, **self.records()})
        logger.info("EventInferenceEngine: accounting %s", json.dumps(self.controller.summary()))
        return path
