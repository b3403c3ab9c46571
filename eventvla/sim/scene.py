"""The MJCF scene of the sim world and the per-episode layout sampler.

A table, a Cartesian gantry (slide joints ``x``, ``y``, ``z`` in metres, the ``z`` joint being the
height of the grasp point above the table) carrying a two-finger parallel gripper, a red cube, a
plate and a tall capsule standing for the operator's hand. The plate and the hand are mocap bodies
(moved kinematically by the perturbation protocol); the cube is a free body grasped by friction.

Usage:
    model = mujoco.MjModel.from_xml_string(scene_xml(image_size=128))
    layout = sample_layout(np.random.default_rng(3), "pick_place", "static", "default")
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

#: Physics runs at 600 Hz: 20 substeps per 30 Hz control step, 6 per 100 Hz joint-state sample.
PHYSICS_HZ = 600
CONTROL_HZ = 30
JOINT_STATE_HZ = 100
SUBSTEPS = PHYSICS_HZ // CONTROL_HZ

CUBE_HALF = 0.02          # m
PLATE_RADIUS = 0.06       # m
PLATE_HALF_HEIGHT = 0.006  # m
OBSTACLE_RADIUS = 0.025   # m
FINGER_TRAVEL = 0.04      # m per finger; opening 1.0 = fingers 0.08 m apart
#: Workspace of the grasp point (the command is clipped to it).
WORKSPACE_LOW = np.array([-0.30, -0.25, 0.015])
WORKSPACE_HIGH = np.array([0.30, 0.25, 0.30])
#: Where the hand rests when it is not in the workspace (beside the table, out of reach).
OBSTACLE_PARK = np.array([0.0, 0.48, 0.0])
TABLE_HALF = (0.45, 0.35)

TASKS = ("pick_place", "moving_target")
CONDITIONS = ("static", "dynamic")
LAYOUTS = ("default", "wide", "scatter")
STATIC_SCENES = ("standing", "clear", "transport")
INSTRUCTIONS = {
    "pick_place": "pick up the red cube and place it on the plate",
    "moving_target": "place the red cube on the plate",
}


def scene_xml(image_size: int = 128, extra_bodies: str = "") -> str:
    """The MJCF of the world; ``image_size`` sizes the offscreen framebuffer; ``extra_bodies`` (MJCF) go at
    the end of the worldbody (the world passes the distractors' bodies, :mod:`eventvla.sim.distractors`;
    without them the MJCF is the one of before)."""
    size = max(int(image_size), 64)
    xml = _SCENE_XML.format(size=size)
    if not extra_bodies:
        return xml
    return xml.replace("  </worldbody>", extra_bodies + "\n  </worldbody>", 1)


_SCENE_XML = f"""
<mujoco model="eventvla_table">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{1.0 / PHYSICS_HZ:.8f}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <!-- No shadows, no multisampling, coarse tessellation: about 0.7 ms per 128x128 view on Mesa. -->
    <quality shadowsize="0" offsamples="0" numslices="10" numstacks="4" numquads="1"/>
    <global offwidth="{{size}}" offheight="{{size}}"/>
    <headlight ambient=".45 .45 .45" diffuse=".6 .6 .6" specular=".1 .1 .1"/>
  </visual>
  <default>
    <geom solref="0.004 1" solimp="0.95 0.99 0.001" friction="1 0.005 0.0001"/>
    <default class="visual"><geom contype="0" conaffinity="0" group="1"/></default>
    <default class="finger"><geom friction="1.6 0.01 0.0005" condim="4" rgba=".15 .15 .15 1"/></default>
  </default>
  <worldbody>
    <geom name="table" type="box" size="{TABLE_HALF[0]} {TABLE_HALF[1]} .02" pos="0 0 -0.02" rgba=".62 .5 .38 1"/>
    <geom class="visual" type="box" size=".45 .015 .015" pos="0 .42 .45" rgba=".5 .5 .55 1"/>
    <camera name="front" pos="0 -0.72 0.62" xyaxes="1 0 0 0 0.651 0.759" fovy="42"/>
    <body name="carriage_x" gravcomp="1">
      <joint name="x" type="slide" axis="1 0 0" range="{WORKSPACE_LOW[0]} {WORKSPACE_HIGH[0]}" armature="0.5"/>
      <inertial pos="0 0 .45" mass="2" diaginertia=".05 .05 .05"/>
      <geom class="visual" type="box" size=".02 .42 .02" pos="0 0 .47" rgba=".45 .45 .5 1"/>
      <body name="carriage_y" gravcomp="1">
        <joint name="y" type="slide" axis="0 1 0" range="{WORKSPACE_LOW[1]} {WORKSPACE_HIGH[1]}" armature="0.5"/>
        <inertial pos="0 0 .45" mass="1" diaginertia=".01 .01 .01"/>
        <geom class="visual" type="box" size=".04 .04 .03" pos="0 0 .45" rgba=".3 .3 .35 1"/>
        <body name="hand" gravcomp="1">
          <joint name="z" type="slide" axis="0 0 1" range="{WORKSPACE_LOW[2]} {WORKSPACE_HIGH[2]}" armature="0.5"/>
          <inertial pos="0 0 .05" mass="0.5" diaginertia=".002 .002 .002"/>
          <geom class="visual" type="cylinder" size=".012 .2" pos="0 0 .25" rgba=".6 .6 .65 1"/>
          <geom name="palm" type="box" size=".022 .035 .008" pos="0 0 .042" rgba=".25 .25 .3 1"/>
          <camera name="wrist" pos="-0.07 0 0.075" xyaxes="0 -1 0 0.6 0 0.8" fovy="75"/>
          <body name="finger_left" gravcomp="1">
            <joint name="finger_left" type="slide" axis="0 1 0" range="0 {FINGER_TRAVEL}" armature="0.05"/>
            <geom name="finger_left" class="finger" type="box" size=".012 .006 .022" pos="0 .006 .01" mass="0.02"/>
          </body>
          <body name="finger_right" gravcomp="1">
            <joint name="finger_right" type="slide" axis="0 -1 0" range="0 {FINGER_TRAVEL}" armature="0.05"/>
            <geom name="finger_right" class="finger" type="box" size=".012 .006 .022" pos="0 -.006 .01" mass="0.02"/>
          </body>
        </body>
      </body>
    </body>
    <body name="cube" pos="-0.15 0 {CUBE_HALF}">
      <freejoint name="cube"/>
      <geom name="cube" type="box" size="{CUBE_HALF} {CUBE_HALF} {CUBE_HALF}" mass="0.05" rgba=".85 .12 .1 1"
            friction="1.6 0.01 0.0005" condim="4"/>
    </body>
    <body name="plate" mocap="true" pos="0.15 0 0">
      <geom name="plate" type="cylinder" size="{PLATE_RADIUS} {PLATE_HALF_HEIGHT}" pos="0 0 {PLATE_HALF_HEIGHT}"
            rgba=".92 .92 .88 1"/>
      <geom class="visual" type="cylinder" size="{PLATE_RADIUS * 0.7:.4f} .0005" pos="0 0 {2 * PLATE_HALF_HEIGHT}"
            rgba=".2 .45 .85 1"/>
    </body>
    <body name="obstacle" mocap="true" pos="{OBSTACLE_PARK[0]} {OBSTACLE_PARK[1]} 0">
      <geom name="obstacle" type="capsule" fromto="0 0 {OBSTACLE_RADIUS} 0 0 0.5" size="{OBSTACLE_RADIUS}"
            rgba=".93 .72 .6 1"/>
    </body>
  </worldbody>
  <equality>
    <joint joint1="finger_right" joint2="finger_left" polycoef="0 1 0 0 0" solref="0.004 1"/>
  </equality>
  <actuator>
    <position name="x" joint="x" kp="4000" dampratio="1"/>
    <position name="y" joint="y" kp="4000" dampratio="1"/>
    <position name="z" joint="z" kp="4000" dampratio="1"/>
    <position name="gripper" joint="finger_left" kp="400" dampratio="1" forcerange="-12 12"
              ctrlrange="0 {FINGER_TRAVEL}"/>
  </actuator>
  <sensor>
    <!-- the obstacle-contact latch (World.step): contacts of the operator's hand with the robot, the cube -->
    <contact name="obstacle_hand" geom1="obstacle" subtree2="hand" data="found" num="1"/>
    <contact name="obstacle_cube" geom1="obstacle" geom2="cube" data="found" num="1"/>
  </sensor>
</mujoco>
"""


@dataclass(frozen=True)
class Layout:
    """Initial positions of one episode (xy in metres, on the table) and its protocol draws."""

    cube_xy: np.ndarray
    plate_xy: np.ndarray
    obstacle_xy: np.ndarray   # the static obstacle's spot, or the park position
    hand_start: np.ndarray    # (3,) grasp point at t = 0
    holding: bool             # moving_target starts with the cube held
    max_moves: int            # dynamic protocol: most perturbations in the episode


def sample_layout(rng: np.random.Generator, task: str, condition: str, layout: str = "default",
                  static_scene: str = "standing") -> Layout:
    """Draws one episode's layout.

    ``default`` keeps the cube on the left and the plate on the right (the transport region in
    between); ``wide`` widens every range and mirrors half of the episodes; ``scatter`` (the base
    corpus) puts gripper, cube and plate anywhere on the reachable table, so that every direction of
    travel and every gripper-to-plate placement is demonstrated (a plate that slid away leaves the
    gripper in such a placement).

    ``static_scene`` varies a static ``pick_place`` episode (elsewhere it has no effect): ``standing``
    (the hand stands in the way from the start), ``clear`` (the hand stays parked beside the table: the
    scene a dynamic episode starts in) or ``transport`` (the episode starts with the cube held at carry
    height a little along the straight way to the plate and the hand standing ahead on that way, where
    the dynamic protocol puts it). Every standing-hand draw is made first, so ``clear`` differs from
    ``standing`` of the same seed only in the hand.
    """
    if static_scene not in STATIC_SCENES:
        raise ValueError(f"static_scene {static_scene!r}: expected one of {STATIC_SCENES}")
    if task not in TASKS or condition not in CONDITIONS or layout not in LAYOUTS:
        raise ValueError(f"task {task!r} / condition {condition!r} / layout {layout!r}: expected one of "
                         f"{TASKS} / {CONDITIONS} / {LAYOUTS}")
    if layout == "scatter":
        drawn = _scatter_layout(rng, task, condition)
    else:
        drawn = _default_layout(rng, task, condition, wide=layout == "wide")
    if task != "pick_place" or condition != "static" or static_scene == "standing":
        return drawn
    if static_scene == "clear":
        return replace(drawn, obstacle_xy=OBSTACLE_PARK[:2].copy())
    # transport: held at carry height, 0-8 cm along the way; the hand 18-25 cm ahead (half the rest
    # of the way when the plate is nearer), never on the plate.
    line = drawn.plate_xy - drawn.cube_xy
    length = float(np.linalg.norm(line))
    way = line / length
    normal = np.array([-way[1], way[0]])
    along = rng.uniform(0.0, 0.08)
    start = drawn.cube_xy + along * way
    ahead = min(rng.uniform(0.18, 0.25), 0.5 * (length - along))
    hand = start + ahead * way + normal * rng.uniform(-0.01, 0.01)
    return replace(drawn, cube_xy=start, obstacle_xy=hand, holding=True,
                   hand_start=np.array([*start, rng.uniform(0.1, 0.13)]))


def _default_layout(rng: np.random.Generator, task: str, condition: str, wide: bool) -> Layout:
    """The ``default`` and ``wide`` layouts (see :func:`sample_layout`)."""
    span = 1.5 if wide else 1.0
    sign = -1.0 if wide and rng.random() < 0.5 else 1.0
    # x ranges keep a transport region of at least 0.28 m between cube and plate.
    cube_xy = np.array([sign * rng.uniform(-0.26, -0.15), rng.uniform(-0.1, 0.1) * span])
    plate_xy = np.array([sign * rng.uniform(0.13, 0.24), rng.uniform(-0.1, 0.1) * span])
    # The gripper starts beside the cube, on the side away from the table's centre line.
    side = -np.sign(cube_xy[1]) if abs(cube_xy[1]) > 0.02 else rng.choice([-1.0, 1.0])
    hand_start = np.array([cube_xy[0] + rng.uniform(-0.04, 0.04), cube_xy[1] + side * rng.uniform(0.07, 0.12),
                           rng.uniform(0.13, 0.17)])
    holding = task == "moving_target"
    if holding:
        hand_start = np.array([cube_xy[0], cube_xy[1], rng.uniform(0.11, 0.14)])
    obstacle_xy = OBSTACLE_PARK[:2].copy()
    if task == "pick_place" and condition == "static":
        frac = rng.uniform(0.4, 0.6)
        line = plate_xy - cube_xy
        normal = np.array([-line[1], line[0]]) / np.linalg.norm(line)
        obstacle_xy = cube_xy + frac * line + normal * rng.uniform(-0.03, 0.03)
    max_moves = int(rng.integers(2, 4)) if condition == "dynamic" else 0
    return Layout(cube_xy, plate_xy, obstacle_xy, hand_start, holding, max_moves)


def _uniform_xy(rng: np.random.Generator, half: tuple[float, float]) -> np.ndarray:
    return np.array([rng.uniform(-half[0], half[0]), rng.uniform(-half[1], half[1])])


def _segment_distance(point: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    u = float(np.clip((point - a) @ (b - a) / max(float((b - a) @ (b - a)), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(point - (a + u * (b - a))))


def _scatter_layout(rng: np.random.Generator, task: str, condition: str) -> Layout:
    """The ``scatter`` layout: rejection-sampled placements anywhere on the reachable table."""
    holding = task == "moving_target"
    min_travel = 0.12 if holding else 0.28   # as far as a slid plate (moving) / the transport region (pick)
    while True:
        cube_xy = _uniform_xy(rng, (0.26, 0.15))
        plate_xy = _uniform_xy(rng, (0.24, 0.16))
        if np.linalg.norm(plate_xy - cube_xy) >= min_travel:
            break
    obstacle_xy = OBSTACLE_PARK[:2].copy()
    if task == "pick_place" and condition == "static":
        line = plate_xy - cube_xy
        normal = np.array([-line[1], line[0]]) / np.linalg.norm(line)
        obstacle_xy = cube_xy + rng.uniform(0.4, 0.6) * line + normal * rng.uniform(-0.03, 0.03)
    if holding:
        hand_start = np.array([cube_xy[0], cube_xy[1], rng.uniform(0.11, 0.14)])
    else:
        # Anywhere above the table with a standing hand clear of the straight way to the cube; when
        # the hand stands close to the cube, beside the cube away from it.
        away = (cube_xy - obstacle_xy) / max(float(np.linalg.norm(cube_xy - obstacle_xy)), 1e-9)
        hand_xy = np.clip(cube_xy + 0.08 * away, [-0.28, -0.22], [0.28, 0.22])
        for _ in range(100):
            candidate = _uniform_xy(rng, (0.26, 0.2))
            if (np.linalg.norm(candidate - cube_xy) > 0.05
                    and _segment_distance(obstacle_xy, candidate, cube_xy) > 0.1):
                hand_xy = candidate
                break
        hand_start = np.array([*hand_xy, rng.uniform(0.13, 0.17)])
    max_moves = int(rng.integers(2, 4)) if condition == "dynamic" else 0
    return Layout(cube_xy, plate_xy, obstacle_xy, hand_start, holding, max_moves)
