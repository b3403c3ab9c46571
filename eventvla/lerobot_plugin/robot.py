"""eventvla's MuJoCo world as a lerobot robot: ``lerobot-rollout --robot.type=eventvla_sim``.

Each ``send_action`` (and each ``hold``, lerobot's call while no action may be sent) advances the
world by one 30 Hz control step, so the world's time is the rollout's tick count whatever the wall
clock does. Joints are ``x.pos, y.pos, z.pos, gripper.pos`` (lerobot keeps only ``.pos``/``.vel``
motors of a non-sim robot), cameras ``front`` and ``wrist`` (uint8 HWC). When the world's episode is
done the robot ignores further actions and calls ``on_done`` (eventvla's strategy ends the run there);
:meth:`EventvlaSim.outcome` is the episode's result (stages, times, perturbations, ticks held).

With ``--robot.image_size=N`` the world renders at ``--robot.world.image_size`` and every image goes
through the recorder's JPEG and the importer's resize to N px (``eventvla.sim.closed_loop.AsRecorded``):
the pixels ``eventvla replay`` gives the policy with ``render_size`` (default 128), so that the same
seed, bundle and policy give the same run through both (``tests/runtime/test_lerobot_rollout.py``).

Usage:
    lerobot-rollout --robot.type=eventvla_sim --robot.world.task=pick_place \
        --robot.world.condition=dynamic --robot.world.seed=3 --robot.world.image_size=64 ...
    # as eventvla replay sees the world (render 128 px, JPEG, resize to the policy's 64 px):
    lerobot-rollout --robot.type=eventvla_sim --robot.world.image_size=128 --robot.image_size=64 ...
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from lerobot.robots import Robot, RobotConfig

from eventvla.errors import InputError
from eventvla.sim.world import CAMERAS, JOINT_NAMES, World, WorldConfig

MOTORS = tuple(f"{name}.pos" for name in JOINT_NAMES)


@RobotConfig.register_subclass("eventvla_sim")
@dataclass(kw_only=True)
class EventvlaSimConfig(RobotConfig):
    """One episode of the sim world: ``--robot.world.<field>`` sets ``eventvla.sim.world.WorldConfig``'s
    fields (``task``, ``condition``, ``seed``, ``image_size`` = the render size, ``time_limit_s``).

    Attributes:
        image_size: 0: the cameras deliver the rendered images; N: rendered, JPEG-encoded as the
            recorder writes them and decoded and resized to N px as the importer reads them (the
            policy's dataset size; what ``eventvla replay`` does with ``render_size``).
    """

    world: WorldConfig = field(default_factory=WorldConfig)
    image_size: int = 0


class EventvlaSim(Robot):
    """The sim world behind lerobot's Robot interface (see the module docstring)."""

    config_class = EventvlaSimConfig
    name = "eventvla_sim"
    supports_command_hold = True

    def __init__(self, config: EventvlaSimConfig):
        super().__init__(config)
        self.config = config
        self.world: World | None = None
        self._env: Any = None  # the world, or the world as recorded (config.image_size)
        self._obs: Any = None
        self.on_done: Callable[[], None] | None = None
        self.ticks = 0
        self.held_ticks = 0  # all held ticks; those after the first sent action are starved
        self.starved_ticks = 0
        self.first_action_tick: int | None = None
        self.actions: list[np.ndarray] = []

    @property
    def observation_features(self) -> dict:
        size = self.config.image_size or self.config.world.image_size
        return {**dict.fromkeys(MOTORS, float), **{cam: (size, size, 3) for cam in CAMERAS}}

    @property
    def action_features(self) -> dict:
        return dict.fromkeys(MOTORS, float)

    @property
    def is_connected(self) -> bool:
        return self.world is not None

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def connect(self, calibrate: bool = True) -> None:
        # mujoco picks its OpenGL platform when World imports it: without a display its default (GLFW)
        # dies with "an OpenGL platform library has not been loaded", so render offscreen with EGL as
        # the recorder and the replay do (an exported MUJOCO_GL still wins).
        os.environ.setdefault("MUJOCO_GL", "egl")
        self.world = World(self.config.world)
        if self.config.image_size:
            from eventvla.sim.closed_loop import AsRecorded

            self._env: Any = AsRecorded(self.world, self.config.image_size)
        else:
            self._env = self.world
        self._obs = self._env.reset()

    def get_observation(self) -> dict:
        obs = self._obs
        out: dict[str, Any] = {m: float(v) for m, v in zip(MOTORS, obs.state, strict=True)}
        out.update({cam: obs.images[cam] for cam in CAMERAS})
        return out

    def send_action(self, action: dict) -> dict:
        missing = [m for m in MOTORS if m not in action]
        if missing:
            raise InputError(f"eventvla_sim takes the actions {list(MOTORS)}; missing {missing}")
        target = np.array([action[m] for m in MOTORS], dtype=np.float32)
        self._step(target, held=False)
        return {m: float(v) for m, v in zip(MOTORS, target, strict=True)}

    def hold(self) -> None:
        """Keeps the actuators' current target for one control step (the world's time goes on)."""
        self._step(np.asarray(self._obs.setpoint, dtype=np.float32), held=True)

    def _step(self, target: np.ndarray, held: bool) -> None:
        if self.world is None or self.world.done:
            return
        self._obs = self._env.step(target)
        if not held and self.first_action_tick is None:
            self.first_action_tick = self.ticks
        self.held_ticks += int(held)
        self.starved_ticks += int(held and self.first_action_tick is not None)
        self.ticks += 1
        self.actions.append(target)
        if self.world.done and self.on_done is not None:
            self.on_done()

    def outcome(self) -> dict:
        """The episode's result so far (JSON-able): stages, their times, perturbations, ticks."""
        w = self.world
        if w is None:
            return {"connected": False}
        stages = w.stages()
        cfg = self.config.world
        return {"task": cfg.task, "condition": cfg.condition, "seed": cfg.seed,
                "stages": {k: bool(v) for k, v in stages.items()}, "stage_times": w.stage_times(),
                "success": bool(stages["full"]),
                "obstacle_contact": bool(w.obstacle_contact), "done": bool(w.done), "sim_time_s": float(w.t),
                "ticks": self.ticks, "held_ticks": self.held_ticks, "starved_ticks": self.starved_ticks,
                "initial_wait_ticks": self.held_ticks - self.starved_ticks,
                "perturbations": [p.to_json() for p in w.perturbations],
                "actions": [[float(x) for x in a] for a in self.actions]}  # every tick's command, held ones too

    def disconnect(self) -> None:
        if self.world is not None:
            self.world.close()
        self.world = None
