"""The embedded MuJoCo world: physics, cameras, perturbation protocol and stage checks.

The world knows nothing of recording or of who drives it: a 30 Hz ``step(action)`` takes a target
``[x, y, z, gripper]`` (metres, opening 0..1), runs 20 physics substeps at 600 Hz, samples the joint
state at 100 Hz (``joint_samples``), runs the static/dynamic protocol (which watches the robot's
actual motion) and renders the cameras. Everything is deterministic given ``WorldConfig.seed``.

Usage:
    world = World(WorldConfig(task="pick_place", condition="dynamic", seed=3))
    obs = world.reset()
    while not world.done:
        obs = world.step(policy(obs))
    print(world.stages(), world.perturbations)
    world.close()
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from eventvla.sim.distractors import DistractorScene, draw_schedule, scene_xml_bodies
from eventvla.sim.protocol import Perturbation, make_protocol
from eventvla.sim.scene import (
    CONDITIONS,
    CONTROL_HZ,
    CUBE_HALF,
    FINGER_TRAVEL,
    INSTRUCTIONS,
    JOINT_STATE_HZ,
    LAYOUTS,
    OBSTACLE_PARK,
    PHYSICS_HZ,
    PLATE_HALF_HEIGHT,
    PLATE_RADIUS,
    STATIC_SCENES,
    SUBSTEPS,
    TASKS,
    WORKSPACE_HIGH,
    WORKSPACE_LOW,
    Layout,
    sample_layout,
    scene_xml,
)

CAMERAS = ("front", "wrist")
JOINT_NAMES = ("x", "y", "z", "gripper")
#: The privileged scene state the recorder logs on ``/sim/scene_state`` (metres): the cube's centre,
#: the plate's centre on the table and the obstacle's (the operator's hand) foot. Training-only
#: supervision (``observation.environment_state``); no policy reads it.
SCENE_STATE_NAMES = ("cube_x", "cube_y", "cube_z", "plate_x", "plate_y", "obstacle_x", "obstacle_y")
_SAMPLE_EVERY = PHYSICS_HZ // JOINT_STATE_HZ


def _as_slice(addresses: list[int]) -> slice | list[int]:
    start = addresses[0]
    return slice(start, start + len(addresses)) if addresses == list(range(start, start + len(addresses))) else addresses


@dataclass(frozen=True)
class WorldConfig:
    """One episode's world.

    Attributes:
        task: ``pick_place`` or ``moving_target``.
        condition: ``static`` or ``dynamic`` (the perturbation protocol).
        image_size: Square camera images (pixels).
        seed: Seeds the layout and the protocol's draws.
        layout: ``default``, ``wide`` (wider ranges, mirrored half of the time) or ``scatter`` (anywhere; the base corpus).
        time_limit_s: ``done`` turns true at this sim time at the latest.
        static_scene: A static ``pick_place`` episode's scene: ``standing`` (the hand in the way),
            ``clear`` (the hand parked) or ``transport`` (starts holding the cube, the hand ahead); no
            effect elsewhere (see :func:`~eventvla.sim.scene.sample_layout`).
        settle_s: ``done`` turns true this long after every stage succeeded.
        render: Render the cameras (off for physics-only rollouts and tests).
        distractors: Scene changes that need no reaction (:mod:`eventvla.sim.distractors`): a person
            passing behind the table, an object sliding along the back edge, the light changing, on a
            schedule drawn from the seed on a stream of their own. Off: the world is bit-identical to
            one without them (MJCF, physics, renders, every draw).
    """

    task: str = "pick_place"
    condition: str = "static"
    image_size: int = 128
    seed: int = 0
    layout: str = "default"
    time_limit_s: float = 12.0
    static_scene: str = "standing"
    settle_s: float = 0.3
    render: bool = True
    distractors: bool = False

    def __post_init__(self):
        for name, value, allowed in (("task", self.task, TASKS), ("condition", self.condition, CONDITIONS),
                                     ("layout", self.layout, LAYOUTS),
                                     ("static_scene", self.static_scene, STATIC_SCENES)):
            if value not in allowed:
                raise ValueError(f"WorldConfig.{name}={value!r}: expected one of {allowed}")
        if not 16 <= self.image_size <= 1024:
            raise ValueError(f"WorldConfig.image_size={self.image_size}: expected 16..1024 pixels")


@dataclass
class Observation:
    """What a policy sees at one control step.

    Attributes:
        images: camera name -> uint8 (H, W, 3) RGB (empty when rendering is off).
        state: float32 (4,) ``[x, y, z, gripper]`` measured.
        velocity: float32 (4,) time derivative of ``state``.
        t: Sim time (s).
        instruction: The task's language instruction.
        setpoint: float32 (4,) the actuators' current target ``[x, y, z, gripper]`` in command units
            (the last command after clipping; at reset, where the robot starts). This, not ``state``,
            is what the robot must be told to hold: a gripper squeezing a cube commands 0 while it
            measures the cube's width.
    """

    images: dict[str, np.ndarray]
    state: np.ndarray
    velocity: np.ndarray
    t: float
    instruction: str
    setpoint: np.ndarray | None = None


@dataclass
class _Latches:
    pick: bool = False
    avoid: bool = False
    place: bool = False
    obstacle_contact: bool = False
    full_since: float | None = None
    stage_times: dict[str, float] = field(default_factory=dict)


class World:
    """The sim world of one episode (call :meth:`reset` before stepping)."""

    def __init__(self, cfg: WorldConfig, lazy_images: bool = False):
        import mujoco

        self.cfg = cfg
        # render a camera only when the tick's observation is read (eventvla.sim.frames); pixels are
        # the same, the physics does not depend on rendering
        self.lazy_images = bool(lazy_images)
        self._mj = mujoco
        self.model = mujoco.MjModel.from_xml_string(
            scene_xml(cfg.image_size, extra_bodies=scene_xml_bodies() if cfg.distractors else ""))
        self.data = mujoco.MjData(self.model)
        self._renderer = mujoco.Renderer(self.model, cfg.image_size, cfg.image_size) if cfg.render else None
        name = self.model
        self._qadr = [int(name.joint(j).qposadr[0]) for j in ("x", "y", "z", "finger_left", "finger_right")]
        self._vadr = [int(name.joint(j).dofadr[0]) for j in ("x", "y", "z", "finger_left", "finger_right")]
        # the five robot joints as slices when their addresses are contiguous (views: cheaper than a list index)
        self._qsel = _as_slice(self._qadr)
        self._vsel = _as_slice(self._vadr)
        # the obstacle-contact sensors (scene_xml): contacts of the obstacle with the hand's subtree, the cube
        self._contact_sensors = [int(name.sensor(s).adr[0]) for s in ("obstacle_hand", "obstacle_cube")]
        cube_joint = name.joint("cube")
        self._cube_q, self._cube_v = cube_joint.qposadr[0], cube_joint.dofadr[0]
        self._plate_mocap = name.body("plate").mocapid[0]
        self._obstacle_mocap = name.body("obstacle").mocapid[0]
        geom = {g: name.geom(g).id for g in ("cube", "plate", "obstacle", "finger_left", "finger_right", "palm")}
        self._g = geom
        self._distractor_mocap = {kind: name.body(f"distractor_{kind}").mocapid[0] for kind in ("walker", "object")} \
            if cfg.distractors else {}
        head = self.model.vis.headlight
        self._headlight = (head.ambient.copy(), head.diffuse.copy(), head.specular.copy())
        self.instruction = INSTRUCTIONS[cfg.task]
        self.layout: Layout | None = None
        self.perturbations: list[Perturbation] = []
        #: The distractors started so far (markers of scene changes that need no reaction; never perturbations).
        self.distractors: list[Perturbation] = []
        self._distraction = None
        self.joint_samples: list[tuple[float, np.ndarray, np.ndarray]] = []
        self.steps = 0
        self._substeps = 0
        # (physics step, geom pairs of its contacts): _contact_pairs' once-per-step cache
        self._pairs: tuple[int, set[tuple[int, int]]] | None = None

    # ------------------------------------------------------------------ episode
    def reset(self, cfg: WorldConfig | None = None) -> Observation:
        """Draws the layout from the seed, places everything and returns the first observation.

        Args:
            cfg: Start a new episode of another task, condition or seed in the same world (same
                ``image_size`` and ``render``): cheaper than building a new World.
        """
        if cfg is not None:
            self.configure(cfg)
        mj, m, d = self._mj, self.model, self.data
        rng = np.random.default_rng([self.cfg.seed, TASKS.index(self.cfg.task), CONDITIONS.index(self.cfg.condition)])
        self.layout = layout = sample_layout(rng, self.cfg.task, self.cfg.condition, self.cfg.layout,
                                             self.cfg.static_scene)
        mj.mj_resetData(m, d)
        hand = layout.hand_start
        d.qpos[self._qadr[:3]] = hand
        opening = CUBE_HALF / FINGER_TRAVEL if layout.holding else 1.0
        d.qpos[self._qadr[3:]] = opening * FINGER_TRAVEL
        cube = np.array([*layout.cube_xy, CUBE_HALF])
        if layout.holding:
            cube = hand.copy()
        d.qpos[self._cube_q:self._cube_q + 7] = [*cube, 1, 0, 0, 0]
        d.mocap_pos[self._plate_mocap] = [*layout.plate_xy, 0]
        d.mocap_pos[self._obstacle_mocap] = [*layout.obstacle_xy, 0]
        self._ctrl = np.array([*hand, 0.0 if layout.holding else FINGER_TRAVEL])
        d.ctrl[:] = self._ctrl
        mj.mj_forward(m, d)
        # Let the fingers settle on a held cube before the clock starts.
        for _ in range(SUBSTEPS if layout.holding else 0):
            mj.mj_step(m, d)
        d.time = 0.0
        self._plate_motion: tuple[float, float, np.ndarray, np.ndarray] | None = None
        self._latch = _Latches()
        self.perturbations = []
        self.steps = 0
        self._substeps = 0
        self._pairs = None
        self._protocol = make_protocol(self.cfg.task, self.cfg.condition, rng, layout)
        self.distractors = []
        self._distraction = None
        if self.cfg.distractors:

            self._distraction = DistractorScene(draw_schedule(self.cfg.seed, self.cfg.task, self.cfg.condition,
                                                              self.cfg.time_limit_s))
            self.distractors.extend(self._distraction.update(self, 0.0))
        self._update_stages()
        self.joint_samples = [(0.0, *self._joint_state())]
        return self._observe()

    def configure(self, cfg: WorldConfig) -> None:
        """Makes ``cfg`` the episode config of the next :meth:`reset` (same ``image_size`` and
        ``render``): a world reused for another task, condition or seed (cheaper than a new World)."""
        built = (self.cfg.image_size, self.cfg.render, self.cfg.distractors)
        if (cfg.image_size, cfg.render, cfg.distractors) != built:
            raise ValueError(f"configure/reset(cfg): image_size/render/distractors {cfg.image_size}/{cfg.render}/"
                             f"{cfg.distractors} differ from the world's {'/'.join(map(str, built))}; build a new World")
        self.cfg = cfg
        self.instruction = INSTRUCTIONS[cfg.task]

    def step(self, action: np.ndarray) -> Observation:
        """Applies one 30 Hz control step of the target ``action`` = ``[x, y, z, gripper]``.

        The target is clipped to the workspace and the gripper to 0..1.
        """
        mj, m, d = self._mj, self.model, self.data
        action = np.asarray(action, dtype=np.float64).reshape(4)
        target = np.clip(action[:3], WORKSPACE_LOW, WORKSPACE_HIGH)
        grip = float(np.clip(action[3], 0.0, 1.0)) * FINGER_TRAVEL
        d.ctrl[:] = self._ctrl = np.array([*target, grip])
        self.joint_samples = samples = []
        # the obstacle-contact latch reads the two contact sensors, which count the step's contacts of the
        # obstacle with the hand or the cube (the same contacts d.contact lists after mj_step)
        sensors, (hand_touch, cube_touch) = d.sensordata, self._contact_sensors
        latch = self._latch
        for _ in range(SUBSTEPS):
            if self._plate_motion is not None:
                self._advance_plate()
            mj.mj_step(m, d)
            self._substeps += 1
            if self._substeps % _SAMPLE_EVERY == 0:
                samples.append((self._substeps / PHYSICS_HZ, *self._joint_state()))
            if not latch.obstacle_contact and (sensors[hand_touch] or sensors[cube_touch]):
                latch.obstacle_contact = True
        self.steps += 1
        self._update_stages()
        self.perturbations.extend(self._protocol.update(self))
        if self._distraction is not None:
            self.distractors.extend(self._distraction.update(self, self.t))
        return self._observe()

    @property
    def t(self) -> float:
        """Sim time (s) of the last control step."""
        return self.steps / CONTROL_HZ

    @property
    def done(self) -> bool:
        """Every stage succeeded ``settle_s`` ago, or the time limit is reached."""
        since = self._latch.full_since
        return self.t >= self.cfg.time_limit_s - 1e-9 or (since is not None and self.t - since >= self.cfg.settle_s - 1e-9)

    def stages(self) -> dict[str, bool]:
        """Stage checks so far (latched), computed from MuJoCo state and contacts.

        ``pick``: the cube is held by both fingers and lifted; ``avoid``: it was carried into the
        placement region without any contact of cube or gripper with the obstacle; ``place``: it rests
        on the plate, released; ``full``: all three, and no obstacle contact during the episode.
        """
        la = self._latch
        return {"pick": la.pick, "avoid": la.avoid, "place": la.place,
                "full": la.pick and la.avoid and la.place and not la.obstacle_contact}

    def stage_times(self) -> dict[str, float]:
        """Sim time at which each stage first succeeded."""
        return dict(self._latch.stage_times)

    @property
    def obstacle_contact(self) -> bool:
        return self._latch.obstacle_contact

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------ scene queries
    def hand_pos(self) -> np.ndarray:
        return self.data.qpos[self._qadr[:3]].copy()

    def hand_vel(self) -> np.ndarray:
        return self.data.qvel[self._vadr[:3]].copy()

    def cube_pos(self) -> np.ndarray:
        return self.data.qpos[self._cube_q:self._cube_q + 3].copy()

    def plate_pos(self) -> np.ndarray:
        return self.data.mocap_pos[self._plate_mocap].copy()

    def obstacle_pos(self) -> np.ndarray:
        return self.data.mocap_pos[self._obstacle_mocap].copy()

    def obstacle_active(self) -> bool:
        return bool(np.linalg.norm(self.obstacle_pos()[:2] - OBSTACLE_PARK[:2]) > 1e-6)

    def plate_moving(self) -> bool:
        return self._plate_motion is not None

    def scene_snapshot(self) -> dict[str, np.ndarray]:
        """Positions a (scripted) operator perceives: cube, plate, obstacle (copies)."""
        return {"cube": self.cube_pos(), "plate": self.plate_pos(), "obstacle": self.obstacle_pos()}

    def scene_state(self) -> np.ndarray:
        """The privileged scene state, float32 in :data:`SCENE_STATE_NAMES` order."""
        return np.array([*self.cube_pos(), *self.plate_pos()[:2], *self.obstacle_pos()[:2]], np.float32)

    def grasped(self) -> bool:
        """Both fingers touch the cube."""
        pairs = self._contact_pairs()
        cube = self._g["cube"]
        return all(((cube, f) in pairs or (f, cube) in pairs) for f in (self._g["finger_left"], self._g["finger_right"]))

    def in_place_region(self) -> bool:
        """The cube is above the plate (xy within the plate's radius plus 2 cm)."""
        return bool(np.linalg.norm(self.cube_pos()[:2] - self.plate_pos()[:2]) < PLATE_RADIUS + 0.02)

    # -------------------------------------------------- protocol actuation hooks
    def move_obstacle(self, xy: np.ndarray) -> None:
        """Puts the operator's hand at ``xy`` (it appears there at once)."""
        self.data.mocap_pos[self._obstacle_mocap] = [xy[0], xy[1], 0.0]

    def move_plate(self, xy: np.ndarray, duration_s: float) -> None:
        """Slides the plate to ``xy`` over ``duration_s`` (smoothstep in time)."""
        start = self._substeps / PHYSICS_HZ
        self._plate_motion = (start, max(duration_s, 1e-3), self.plate_pos()[:2], np.asarray(xy, float))

    def move_distractor(self, kind: str, xyz: np.ndarray) -> None:
        """Puts the distractor body ``kind`` (``walker`` or ``object``) at ``xyz`` (visual only)."""
        self.data.mocap_pos[self._distractor_mocap[kind]] = xyz

    def set_light(self, factor: float) -> None:
        """Scales the headlight's ambient, diffuse and specular light (1 = the scene's own)."""
        head = self.model.vis.headlight
        for now, base in zip((head.ambient, head.diffuse, head.specular), self._headlight, strict=True):
            now[:] = np.clip(base * factor, 0.0, 1.0)

    # ------------------------------------------------------------------ internals
    def _advance_plate(self) -> None:
        if self._plate_motion is None:
            return
        start, duration, src, dst = self._plate_motion
        u = min(((self._substeps + 1) / PHYSICS_HZ - start) / duration, 1.0)
        s = u * u * (3 - 2 * u)
        self.data.mocap_pos[self._plate_mocap, :2] = src + s * (dst - src)
        if u >= 1.0:
            self._plate_motion = None

    def _joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        x, y, z, left, right = self.data.qpos[self._qsel].tolist()
        vx, vy, vz, vleft, vright = self.data.qvel[self._vsel].tolist()
        pos = np.array([x, y, z, (left + right) / (2 * FINGER_TRAVEL)], dtype=np.float32)
        vel = np.array([vx, vy, vz, (vleft + vright) / (2 * FINGER_TRAVEL)], dtype=np.float32)
        return pos, vel

    def _contact_pairs(self) -> set[tuple[int, int]]:
        # the geom pairs of the last physics step's contacts, computed once per step (reset clears them)
        if self._pairs is None or self._pairs[0] != self._substeps:
            n = self.data.ncon
            self._pairs = (self._substeps, {tuple(p) for p in self.data.contact.geom[:n].tolist()} if n else set())
        return self._pairs[1]

    def _update_stages(self) -> None:
        la, t = self._latch, self.t
        cube = self.cube_pos()
        grasped = self.grasped()
        rest_z = CUBE_HALF if self.cfg.task == "pick_place" else 0.0
        lifted = cube[2] > rest_z + 0.03 if self.cfg.task == "pick_place" else cube[2] > 2 * PLATE_HALF_HEIGHT + CUBE_HALF + 0.02
        if not la.pick and grasped and lifted:
            la.pick = True
            la.stage_times["pick"] = t
        if la.pick and not la.avoid and grasped and self.in_place_region() and not la.obstacle_contact:
            la.avoid = True
            la.stage_times["avoid"] = t
        if not la.place and not grasped and self._resting_on_plate(cube):
            la.place = True
            la.stage_times["place"] = t
        if la.full_since is None and all(self.stages().values()):
            la.full_since = t
            la.stage_times["full"] = t

    def _resting_on_plate(self, cube: np.ndarray) -> bool:
        pairs = self._contact_pairs()
        cube_g, plate_g = self._g["cube"], self._g["plate"]
        on_plate = (cube_g, plate_g) in pairs or (plate_g, cube_g) in pairs
        centred = np.linalg.norm(cube[:2] - self.plate_pos()[:2]) < PLATE_RADIUS
        low = cube[2] < 2 * PLATE_HALF_HEIGHT + CUBE_HALF + 0.008
        slow = np.linalg.norm(self.data.qvel[self._cube_v:self._cube_v + 3]) < 0.05
        return bool(on_plate and centred and low and slow)

    def _render(self, cam: str) -> np.ndarray:
        self._renderer.update_scene(self.data, camera=cam)
        return self._renderer.render().copy()

    def _observe(self) -> Observation:
        state, vel = self._joint_state()
        images = {}
        if self._renderer is not None and self.lazy_images:
            from eventvla.sim.frames import LazyFrames

            steps = self.steps
            images = LazyFrames({cam: (lambda c=cam: self._render(c)) for cam in CAMERAS},
                                alive=lambda: self.steps == steps and self._renderer is not None)
        elif self._renderer is not None:
            images = {cam: self._render(cam) for cam in CAMERAS}
        setpoint = np.array([*self._ctrl[:3], self._ctrl[3] / FINGER_TRAVEL], dtype=np.float32)
        return Observation(images, state, vel, self.t, self.instruction, setpoint)
