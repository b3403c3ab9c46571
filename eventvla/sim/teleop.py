"""A scripted teleoperator that completes both tasks and reacts to scene changes like a person.

The operator perceives the scene (cube, plate, hand positions) with a reaction delay: every plan
is made from the snapshot taken ``reaction_delay_s`` ago, so after a perturbation the commanded
path keeps going where it went for the delay, then changes. Motion is smooth: the command follows
the plan's waypoint with bounded speed and acceleration (drawn per episode, with a little low-pass
hand tremor), and the xy path detours around the operator's hand when it blocks the way.

Usage:
    teleop = ScriptedTeleop(world, reaction_delay_s=0.3, seed=3)
    obs = world.reset()
    while not world.done:
        obs = world.step(teleop.act(obs))
"""

from __future__ import annotations

import copy
from collections import deque

import numpy as np

from eventvla.sim.scene import CONTROL_HZ, CUBE_HALF, OBSTACLE_PARK, PLATE_HALF_HEIGHT
from eventvla.sim.world import Observation, World

_DT = 1.0 / CONTROL_HZ
#: The scripted operator's perception delay (s): the recorder's and the expert chunk source's default.
REACTION_DELAY_S = 0.3
#: How the operator picks the side to pass a hand that moved into its path (``ScriptedTeleop(moved_hand_side=)``):
#: ``swerve``, the side the path already runs; ``glance``, the standing hand's rule (in front, or left).
MOVED_HAND_SIDES = ("swerve", "glance")


def _pass_side(obstacle: np.ndarray, normal: np.ndarray, offset: float,
               path_offset: np.ndarray | None = None) -> float:
    """Which side of the hand the operator passes: ``+1`` along ``normal``, ``-1`` against it.

    A hand that stands in the scene from the start is passed by one rule read at a glance: in front
    of it (toward the front camera, smaller y) or, on a path that runs front to back, on its left
    (smaller x). A rule that hangs on the centimetres by which the hand sits off the straight path
    makes the demonstrations bimodal, and a cloned policy averages the two modes into the hand. A
    hand that moves into the path (``path_offset``: the path's closest point minus the hand) is
    passed on the side the path already runs, as a person swerves; the hand is put on the gripper's
    heading, so that side hangs on centimetres too and a cloned policy's mean goes into the hand
    (``ScriptedTeleop(moved_hand_side="glance")`` passes it by the standing hand's rule instead, by
    passing no ``path_offset``). Either way the other side is taken only when the first leaves the
    workspace.
    """
    if path_offset is None:
        side = -np.sign(normal[1]) if abs(normal[1]) >= 0.35 else -np.sign(normal[0])
    else:
        side = np.sign(normal @ path_offset) or -np.sign(normal @ obstacle)
    side = float(side) or 1.0
    via = obstacle + side * normal * offset
    if abs(via[1]) > 0.23 or abs(via[0]) > 0.28:
        side = -side
    return side


class ScriptedTeleop:
    """Phase machine (approach, descend, close, lift, transport, lower, release, retreat).

    Args:
        world: The world it operates; only its scene snapshot is read (through the delay).
        reaction_delay_s: Perception delay (s); rounded to whole control steps.
        seed: Per-episode variation of speed, acceleration, heights, clearance and dwell times.
        moved_hand_side: How a hand moved into the path is passed: ``swerve`` (the side the path
            already runs) or ``glance`` (the standing hand's rule): :func:`_pass_side`.

    Attributes:
        plan_log: ``(t, waypoint xyz, phase)`` per control step: the plan the command follows.
        phase: Current phase name.
    """

    def __init__(self, world: World, reaction_delay_s: float = REACTION_DELAY_S, seed: int = 0,
                 moved_hand_side: str = "swerve"):
        if reaction_delay_s < 0:
            raise ValueError(f"reaction_delay_s={reaction_delay_s}: expected >= 0")
        if moved_hand_side not in MOVED_HAND_SIDES:
            raise ValueError(f"moved_hand_side={moved_hand_side!r}: expected one of {MOVED_HAND_SIDES}")
        self.world = world
        self.moved_hand_side = moved_hand_side
        self.delay_steps = int(round(reaction_delay_s * CONTROL_HZ))
        rng = np.random.default_rng([seed, 7919])
        self.rng = rng
        self.vmax = rng.uniform(0.2, 0.25)             # m/s
        self.amax = rng.uniform(1.2, 1.6)              # m/s^2
        self.hover_dz = rng.uniform(0.06, 0.08)        # above the cube before descending
        self.carry_z = rng.uniform(0.1, 0.125)
        self.clearance = rng.uniform(0.085, 0.095)       # gripper centre to hand centre (m)
        self.close_s = rng.uniform(0.25, 0.4)
        self.release_s = rng.uniform(0.2, 0.3)
        self.tremor = rng.uniform(0.0005, 0.0015)      # m, low-pass noise amplitude
        self._snapshots: deque = deque(maxlen=self.delay_steps + 1)
        self.plan_log: list[tuple[float, np.ndarray, str]] = []
        self.phase = ""
        self._cmd: np.ndarray | None = None
        self._vel = np.zeros(3)
        self._noise = np.zeros(3)
        self._grip = 1.0
        self._phase_t = 0.0
        self._side: tuple[tuple[float, float], float] | None = None
        self._lower_xy: np.ndarray | None = None

    # ------------------------------------------------------------------ public
    def act(self, obs: Observation) -> np.ndarray:
        """The command ``[x, y, z, gripper]`` for this control step."""
        self._snapshots.append(self.world.scene_snapshot())
        seen = self._snapshots[0]  # the oldest kept = reaction_delay_s ago (or the first one)
        return self.command(obs, seen)

    def command(self, obs: Observation, seen: dict[str, np.ndarray]) -> np.ndarray:
        """The command for this control step given the scene as perceived (``seen``: a scene snapshot).

        :meth:`act` perceives through the reaction delay; a planner that imagines the operator's
        next steps (``eventvla.sim.expert``) calls this with the snapshots it has.
        """
        if self._cmd is None:
            self._cmd = obs.state[:3].astype(np.float64).copy()
            self._grip = float(obs.state[3] > 0.75)
            self._enter("transport" if self.world.layout.holding else "approach", obs.t)
            if self.world.layout.holding:
                self.carry_z = float(obs.state[2])
                self._grip = 0.0
        waypoint, speed_dist = self._plan(obs, seen)
        self._move(waypoint, speed_dist)
        self.plan_log.append((obs.t, waypoint.copy(), self.phase))
        self._noise = 0.85 * self._noise + 0.15 * self.rng.normal(0.0, self.tremor, 3)
        return np.array([*(self._cmd + self._noise), self._grip], dtype=np.float32)

    def resume_from(self, command_xyz: np.ndarray, velocity_xyz: np.ndarray) -> None:
        """Continues the current phase from where the robot's command really is (and moves).

        Used when the operator's own commands were not executed as given (blended, dropped, held):
        the mind keeps its phase and timers, the motion restarts from the executed command.
        """
        if self._cmd is None:
            return
        self._cmd = np.asarray(command_xyz, np.float64)[:3] - self._noise
        self._vel = np.asarray(velocity_xyz, np.float64)[:3].copy()

    def clone(self) -> ScriptedTeleop:
        """An independent copy of the operator's mind (phase, command, motion, noise state), same world."""
        twin = copy.copy(self)
        twin.rng = copy.deepcopy(self.rng)
        twin._snapshots = deque(self._snapshots, maxlen=self._snapshots.maxlen)
        twin.plan_log = []
        return twin

    # ---------------------------------------------------------------- planning
    def _enter(self, phase: str, t: float) -> None:
        self.phase, self._phase_t = phase, t

    def _plan(self, obs: Observation, seen: dict[str, np.ndarray]) -> tuple[np.ndarray, float]:
        t, state = obs.t, obs.state
        cube, plate, obstacle = seen["cube"], seen["plate"][:2], seen["obstacle"][:2]
        here = self._cmd
        place_z = 2 * PLATE_HALF_HEIGHT + CUBE_HALF + 0.006
        if self.phase in ("lift", "transport", "lower") and state[3] < 0.2 and not self.world.layout.holding:
            self._grip = 1.0  # the cube slipped out: start over
            self._enter("approach", t)
        phase = self.phase
        if phase == "approach":
            goal = np.array([cube[0], cube[1], cube[2] + self.hover_dz])
            if self._arrived(goal):
                self._enter("descend", t)
            return self._detour(goal, obstacle)
        if phase == "descend":
            goal = np.array([cube[0], cube[1], cube[2]])
            if self._arrived(goal) and abs(state[2] - goal[2]) < 0.004:
                self._grip = 0.0
                self._enter("close", t)
            return goal, self._dist(goal)
        if phase == "close":
            if t - self._phase_t >= self.close_s:
                self._enter("lift", t)
            return here.copy(), 0.0
        if phase == "lift":
            goal = np.array([here[0], here[1], self.carry_z])
            if here[2] > self.carry_z - 0.02:
                self._enter("transport", t)
            return goal, self._dist(goal)
        if phase == "transport":
            goal = np.array([plate[0], plate[1], self.carry_z])
            if self._arrived(goal, tol=0.006):
                self._lower_xy = plate.copy()
                self._enter("lower", t)
            return self._detour(goal, obstacle)
        if phase == "lower":
            if np.linalg.norm(plate - self._lower_xy) > 0.015:  # the plate went away: follow it
                self._enter("transport", t)
                return self._plan(obs, seen)
            goal = np.array([plate[0], plate[1], place_z])
            if self._arrived(goal) and abs(state[2] - place_z) < 0.006:
                self._grip = 1.0
                self._enter("release", t)
            return goal, self._dist(goal)
        if phase == "release":
            if t - self._phase_t >= self.release_s:
                self._enter("retreat", t)
            return here.copy(), 0.0
        goal = np.array([here[0], here[1], place_z + 0.08])  # retreat, then hold
        return goal, self._dist(goal)

    def _detour(self, goal: np.ndarray, obstacle: np.ndarray) -> tuple[np.ndarray, float]:
        """The waypoint toward ``goal``: a point beside the hand when it blocks the straight xy path."""
        here = self._cmd
        if np.linalg.norm(obstacle - OBSTACLE_PARK[:2]) < 1e-6:
            return goal, self._dist(goal)
        p, g = here[:2], goal[:2]
        seg = g - p
        length = float(np.linalg.norm(seg))
        if length < 1e-6:
            return goal, self._dist(goal)
        u = float(np.clip((obstacle - p) @ seg / length**2, 0.0, 1.0))
        closest = p + u * seg
        if np.linalg.norm(obstacle - closest) >= self.clearance or np.linalg.norm(obstacle - g) < 1e-6:
            return goal, self._dist(goal)
        normal = np.array([-seg[1], seg[0]]) / length
        key = (round(float(obstacle[0]), 2), round(float(obstacle[1]), 2))
        if self._side is None or self._side[0] != key:
            standing = bool(np.linalg.norm(obstacle - self.world.layout.obstacle_xy[:2]) < 1e-6)
            glance = standing or self.moved_hand_side == "glance"
            self._side = (key, _pass_side(obstacle, normal, self.clearance * 1.3, None if glance else closest - obstacle))
        via_xy = obstacle + self._side[1] * normal * self.clearance * 1.3
        via = np.array([via_xy[0], via_xy[1], goal[2]])
        # Near a hand in the way people slow down: brake as if the goal were close.
        caution = max(float(np.linalg.norm(obstacle - p)) - self.clearance, 0.0) * 2.0 + 0.02
        return via, min(self._dist(via) + float(np.linalg.norm(goal - via)), caution)

    # ------------------------------------------------------------------ motion
    def _dist(self, goal: np.ndarray) -> float:
        return float(np.linalg.norm(goal - self._cmd))

    def _arrived(self, goal: np.ndarray, tol: float = 0.002) -> bool:
        return self._dist(goal) < tol and float(np.linalg.norm(self._vel)) < 0.03

    def _move(self, waypoint: np.ndarray, speed_dist: float) -> None:
        """Advances the command toward ``waypoint`` with bounded speed and acceleration."""
        delta = waypoint - self._cmd
        dist = float(np.linalg.norm(delta))
        if dist < 1e-5:
            want = np.zeros(3)
        else:
            # Brake in time for the final goal (speed_dist), and creep in proportionally at the end.
            speed = min(self.vmax, np.sqrt(2 * self.amax * 0.8 * max(speed_dist, 0.0)), 6.0 * max(speed_dist, dist))
            want = delta / dist * min(speed, dist / _DT)
        dv = want - self._vel
        norm = float(np.linalg.norm(dv))
        if norm > self.amax * _DT:
            dv *= self.amax * _DT / norm
        self._vel = self._vel + dv
        self._cmd = self._cmd + self._vel * _DT
