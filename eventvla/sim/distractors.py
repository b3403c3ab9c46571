"""Distractors: scene changes that need no reaction (a person passing behind the table, an object
sliding along the table's back edge out of the arm's reach, the light changing).

The paper's case for a learned event estimator is that it learns which changes matter for the running
chunk. In the world's task perturbations every visual change calls for a reaction; distractors are
the changes that do not. They are kinematic and visual only (no geom of theirs collides with
anything), they follow a schedule drawn from the episode's seed at reset on a random stream of their
own (so the layout, the protocol and the teleoperator draw exactly what they draw without them), and
nobody reacts to them: the scripted operator's scene snapshot, the perturbation protocol and the
perturbation oracle never read them. They are recorded as distractors (``World.distractors``,
``/sim/distractor``), never as perturbations (``World.perturbations``).

With distractors off the world's MJCF, physics and renders are bit-identical to a world without this
module: :func:`scene_xml_bodies` adds the bodies only when asked.

Usage:
    schedule = draw_schedule(seed=3, task="pick_place", condition="static", time_limit_s=12.0)
    scene = DistractorScene(schedule)
    for event in scene.update(world, t): world.distractors.append(event)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from eventvla.sim.protocol import Perturbation

#: The kinds of distractor: a person passing behind the table (the front camera's top strip), an
#: object sliding along the table's back edge outside the workspace, the headlight dimming or brightening.
DISTRACTOR_KINDS = ("walker", "object", "light")
#: The random stream of the distractor schedule (beside the layout's seed words): its own, so that
#: distractors change no other draw of the episode.
_STREAM = 271828
#: Where the distractor bodies wait out of every camera's view (m).
PARK = {"walker": np.array([0.0, 1.6, 0.0]), "object": np.array([0.0, 1.6, 0.0])}
#: The person's path: behind the table's back edge (y = 0.35 m), the gantry's beam and the parked hand.
WALKER_Y = (0.5, 0.58)
WALKER_X = 0.95
#: The object's lane: the table's back edge (0.35 m), its near side 4.5 cm beyond the workspace's y
#: limit (0.25 m) and 1.5 cm beyond the open fingers' reach (0.30 m).
OBJECT_Y = 0.315
OBJECT_HALF = 0.03
LIGHT_RAMP_S = 0.2


@dataclass(frozen=True)
class Distractor:
    """One scheduled distractor: ``kind`` starts at ``t`` (s) and lasts ``duration_s``.

    ``path`` holds the kind's draws: the start and end xy of a walker or object (m), or the light's
    intensity factor (``[factor]``)."""

    kind: str
    t: float
    duration_s: float
    path: tuple[float, ...]

    def marker(self) -> Perturbation:
        """The log record of its start (a :class:`Perturbation` record, kept apart from the perturbations)."""
        details: dict[str, Any] = {"duration_s": round(self.duration_s, 4), "distractor": True}
        if self.kind == "light":
            details["factor"] = round(self.path[0], 4)
        else:
            details["from"] = [round(v, 4) for v in self.path[:2]]
            details["to"] = [round(v, 4) for v in self.path[2:]]
        return Perturbation(self.t, self.kind, details)


def draw_schedule(seed: int, task: str, condition: str, time_limit_s: float) -> tuple[Distractor, ...]:
    """The distractors of one episode: two or three of different kinds, the first 0.8-2 s in, then
    every 2-3.5 s while they start at least 1 s before the time limit.

    Deterministic in (seed, task, condition); drawn from a stream of their own (:data:`_STREAM`).
    """
    from eventvla.sim.scene import CONDITIONS, TASKS

    rng = np.random.default_rng([int(seed), TASKS.index(task), CONDITIONS.index(condition), _STREAM])
    count = int(rng.integers(2, 4))
    kinds = [DISTRACTOR_KINDS[i] for i in rng.permutation(len(DISTRACTOR_KINDS))[:count]]
    out, t = [], float(rng.uniform(0.8, 2.0))
    for kind in kinds:
        if t > time_limit_s - 1.0:
            break
        if kind == "walker":
            sign = 1.0 if rng.random() < 0.5 else -1.0
            y = float(rng.uniform(*WALKER_Y))
            path, duration = (-sign * WALKER_X, y, sign * WALKER_X, y), float(rng.uniform(1.5, 2.5))
        elif kind == "object":
            start = float(rng.uniform(-0.4, 0.4))
            end = float(np.clip(start + rng.choice([-1.0, 1.0]) * rng.uniform(0.25, 0.5), -0.4, 0.4))
            path, duration = (start, OBJECT_Y, end, OBJECT_Y), float(rng.uniform(1.0, 2.0))
        else:
            factor = float(rng.uniform(0.6, 0.75) if rng.random() < 0.5 else rng.uniform(1.25, 1.4))
            path, duration = (factor,), float(rng.uniform(1.5, 3.0))
        out.append(Distractor(kind, round(t, 4), round(duration, 4), tuple(round(v, 5) for v in path)))
        t += float(rng.uniform(2.0, 3.5))
    return tuple(out)


def scene_xml_bodies() -> str:
    """The distractor bodies' MJCF (inside ``<worldbody>``): visual-only mocap bodies, parked out of view."""
    walker, obj = PARK["walker"], PARK["object"]
    return f"""
    <body name="distractor_walker" mocap="true" pos="{walker[0]} {walker[1]} {walker[2]}">
      <geom class="visual" type="capsule" fromto="0 0 0.05 0 0 0.95" size="0.1" rgba=".25 .32 .5 1"/>
      <geom class="visual" type="sphere" size="0.1" pos="0 0 1.1" rgba=".9 .7 .55 1"/>
    </body>
    <body name="distractor_object" mocap="true" pos="{obj[0]} {obj[1]} {obj[2]}">
      <geom class="visual" type="cylinder" size="{OBJECT_HALF} .035" pos="0 0 .035" rgba=".15 .6 .25 1"/>
    </body>"""


def _smoothstep(u: float) -> float:
    u = min(max(u, 0.0), 1.0)
    return u * u * (3 - 2 * u)


class DistractorScene:
    """Moves the distractor bodies and the light along a schedule, once per control step.

    Args:
        schedule: :func:`draw_schedule`'s distractors.
    """

    def __init__(self, schedule: tuple[Distractor, ...]):
        self.schedule = schedule
        self._started = 0

    def update(self, world: Any, t: float) -> list[Perturbation]:
        """Puts every distractor where it is at sim time ``t`` (s); returns the markers of those starting now.

        Args:
            world: Has ``move_distractor(kind, xyz)`` and ``set_light(factor)``.
        """
        started = []
        while self._started < len(self.schedule) and self.schedule[self._started].t <= t + 1e-9:
            started.append(self.schedule[self._started].marker())
            self._started += 1
        light = 1.0
        for d in self.schedule:
            u = (t - d.t) / d.duration_s
            if d.kind == "light":
                ramp_in = _smoothstep((t - d.t) / LIGHT_RAMP_S)
                ramp_out = _smoothstep((t - d.t - d.duration_s) / LIGHT_RAMP_S)
                light *= 1.0 + (d.path[0] - 1.0) * (ramp_in - ramp_out)
            elif d.kind == "object" or 0.0 <= u <= 1.0:
                # the object stands at its start from the reset and stays where it slid to; the person
                # walks through the picture at a steady pace
                s = _smoothstep(u) if d.kind == "object" else u
                xy = np.array(d.path[:2]) + s * (np.array(d.path[2:]) - np.array(d.path[:2]))
                world.move_distractor(d.kind, np.array([xy[0], xy[1], 0.0]))
            else:
                world.move_distractor(d.kind, PARK[d.kind])  # out of the picture
        world.set_light(light)
        return started
