"""The perturbation protocols: what the scene does to the robot in the dynamic condition.

Both controllers watch the robot's actual motion (joint positions and velocities from MuJoCo), not
any plan of the teleoperator, so they react the same way to whatever drives the world (the scripted
teleop, a policy in the closed-loop replay, a person).

- :class:`ObstacleIntruder` (``pick_place``): during transport the operator's hand is put into the
  robot's current path, a lookahead distance ahead of the gripper along its heading; whenever the
  heading turns by more than ``turn_deg`` it is put into the new path, until the gripper reaches the
  placement region or ``max_moves`` is spent.
- :class:`PlateEvader` (``moving_target``): whenever the held cube comes within ``trigger_radius`` of
  the plate, the plate slides away (random distance and direction) until it has moved ``max_moves``
  times or the cube is placed.

Usage:
    ctrl = make_protocol(task, condition, rng, layout)
    for p in ctrl.update(world): world.perturbations.append(p)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from eventvla.sim.scene import OBSTACLE_RADIUS, PLATE_RADIUS, TABLE_HALF, Layout


@dataclass(frozen=True)
class Perturbation:
    """One change of the scene: sim time ``t`` (s), ``kind`` and JSON-able ``details``."""

    t: float
    kind: str
    details: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"kind": self.kind, "t": round(self.t, 6), **self.details}


class PerturbedScene(Protocol):
    """What a perturbation protocol reads from and does to the scene: positions in m (world frame),
    sim time in s. :class:`eventvla.sim.world.World` is one; the protocols never import it, so that
    the world imports the protocols and not the other way round."""

    @property
    def t(self) -> float: ...

    def stages(self) -> dict[str, bool]: ...

    def hand_pos(self) -> np.ndarray: ...

    def hand_vel(self) -> np.ndarray: ...

    def cube_pos(self) -> np.ndarray: ...

    def plate_pos(self) -> np.ndarray: ...

    def obstacle_pos(self) -> np.ndarray: ...

    def plate_moving(self) -> bool: ...

    def grasped(self) -> bool: ...

    def in_place_region(self) -> bool: ...

    def move_obstacle(self, xy: np.ndarray) -> None: ...

    def move_plate(self, xy: np.ndarray, duration_s: float) -> None: ...


class PerturbationProtocol(Protocol):
    def update(self, world: PerturbedScene) -> list[Perturbation]:
        """Called once per control step, after physics; returns the perturbations it started."""
        ...


class NoPerturbation:
    """The static condition: the scene never changes after reset."""

    def update(self, world: PerturbedScene) -> list[Perturbation]:
        return []


def _round(v: np.ndarray) -> list[float]:
    return [round(float(x), 4) for x in v]


class ObstacleIntruder:
    """Closed-loop obstruction of the transport path (``pick_place``, dynamic)."""

    def __init__(self, rng: np.random.Generator, layout: Layout, turn_deg: float = 25.0,
                 min_interval_s: float = 0.6, min_speed: float = 0.06):
        self.max_moves = layout.max_moves
        self.lookahead = rng.uniform(0.2, 0.25, size=max(self.max_moves, 1))
        self.turn_cos = float(np.cos(np.radians(turn_deg)))
        self.min_interval_s = min_interval_s
        self.min_speed = min_speed
        self.moves = 0
        self.last_t = -np.inf
        self.last_heading: np.ndarray | None = None

    def update(self, world: PerturbedScene) -> list[Perturbation]:
        if self.moves >= self.max_moves or not world.stages()["pick"] or world.t - self.last_t < self.min_interval_s:
            return []
        hand, vel = world.hand_pos()[:2], world.hand_vel()[:2]
        speed = float(np.linalg.norm(vel))
        plate = world.plate_pos()[:2]
        if speed < self.min_speed or world.in_place_region():
            return []
        heading = vel / speed
        if self.last_heading is not None and float(heading @ self.last_heading) > self.turn_cos:
            return []  # still on the path that is already blocked
        # Closer than drawn when the plate is near, never closer than 0.18 m to the gripper.
        ahead = min(float(self.lookahead[self.moves]), float(np.linalg.norm(plate - hand)) - 0.11)
        spot = hand + heading * ahead
        # The hand never lands on the plate, on the gripper, or off the table.
        if (np.linalg.norm(spot - plate) < PLATE_RADIUS + OBSTACLE_RADIUS + 0.02
                or ahead < 0.18
                or abs(spot[0]) > TABLE_HALF[0] - 0.05 or abs(spot[1]) > TABLE_HALF[1] - 0.05):
            return []
        before = world.obstacle_pos()[:2]
        world.move_obstacle(spot)
        self.moves += 1
        self.last_t = world.t
        self.last_heading = heading
        return [Perturbation(world.t, "obstacle_moved", {
            "from": _round(before), "to": _round(spot), "robot_xy": _round(hand), "heading": _round(heading),
            "move": self.moves})]


class PlateEvader:
    """The plate slides away whenever the held cube approaches it (``moving_target``, dynamic)."""

    def __init__(self, rng: np.random.Generator, layout: Layout, speed: float = 0.6):
        self.rng = rng
        self.max_moves = layout.max_moves
        self.trigger_radius = rng.uniform(0.07, 0.1, size=max(self.max_moves, 1))
        self.speed = speed
        self.moves = 0

    def update(self, world: PerturbedScene) -> list[Perturbation]:
        if self.moves >= self.max_moves or world.plate_moving() or world.stages()["place"]:
            return []
        cube, plate = world.cube_pos(), world.plate_pos()[:2]
        if not world.grasped() or np.linalg.norm(cube[:2] - plate) > self.trigger_radius[self.moves]:
            return []
        for _ in range(64):
            dist = self.rng.uniform(0.12, 0.2)
            angle = self.rng.uniform(-np.pi, np.pi)
            target = plate + dist * np.array([np.cos(angle), np.sin(angle)])
            if (abs(target[0]) < 0.24 and abs(target[1]) < 0.18
                    and np.linalg.norm(target - cube[:2]) > 0.12):
                break
        else:
            return []
        duration = dist / self.speed
        world.move_plate(target, duration)
        self.moves += 1
        return [Perturbation(world.t, "plate_moved", {
            "from": _round(plate), "to": _round(target), "duration_s": round(duration, 4),
            "direction_deg": round(float(np.degrees(angle)), 2), "move": self.moves})]


def make_protocol(task: str, condition: str, rng: np.random.Generator, layout: Layout) -> PerturbationProtocol:
    if condition == "static":
        return NoPerturbation()
    return ObstacleIntruder(rng, layout) if task == "pick_place" else PlateEvader(rng, layout)
