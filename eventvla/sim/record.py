"""``eventvla sim record``: teleop episodes of the sim world written as ROS 2 MCAP and ROS 1 bags.

The recorder drives :class:`~eventvla.sim.world.World` with :class:`~eventvla.sim.teleop.ScriptedTeleop`
and turns each control step into the messages of data/README.md section 1: jpeg images of both
cameras at 30 Hz, joint states at 100 Hz, the teleop command at 30 Hz, ``/episode/info`` at the start
and ``/sim/perturbation`` on every event. Header stamps get a few ms of seeded jitter; log time is
the sim clock from a fixed epoch. Episodes run in worker processes; every file is written under a
temporary name and renamed, and a rerun skips the episodes whose file is complete.

Usage:
    cfg = RecordConfig(task="pick_place", condition="dynamic", episodes=EpisodeCounts(2, 2))
    summary = record(cfg)
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from eventvla.errors import UsageError
from eventvla.sim.logs import EPOCH_NS, Message, is_complete, read_metadata, write_bag, write_mcap
from eventvla.sim.scene import CONDITIONS, CONTROL_HZ, LAYOUTS, TASKS
from eventvla.sim.teleop import MOVED_HAND_SIDES, REACTION_DELAY_S

FORMATS = ("mcap", "bag", "both")
#: The topic of the distractor markers (std_msgs/String JSON, one per distractor as it starts); a
#: distractor episode's ``/episode/info`` names it as ``distractor_topic``.
DISTRACTOR_TOPIC = "/sim/distractor"


@dataclass(frozen=True)
class EpisodeCounts:
    """Episodes per task and condition.

    Attributes:
        static: Static episodes per task.
        dynamic: Dynamic episodes per task.
        static_clear: More static ``pick_place`` episodes, with the hand parked beside the table (a clear
            path: the scene a dynamic episode starts in, which the static ones never show).
        static_transport: More static ``pick_place`` episodes that start with the cube held partway to
            the plate and the hand standing ahead (the state a dynamic episode is in after the hand
            moved into the path).
        Both are recorded after the static ones (seeds continue: clear, then transport) into the same
        folder; their ``/episode/info`` names the scene (``"static_scene": "clear"|"transport"``).
        distractor_static: More static episodes per task with distractors (scene changes that need no
            reaction, :mod:`eventvla.sim.distractors`; the operator does not react to them), recorded
            after every other static episode (seeds continue) into the same folder.
        distractor_dynamic: More dynamic episodes per task with distractors, after the dynamic ones.
        A distractor episode's ``/episode/info`` names its marker topic (``"distractor_topic":
        "/sim/distractor"``), which carries one JSON message per distractor as it starts.
    """

    static: int = 20
    dynamic: int = 40
    static_clear: int = 0
    static_transport: int = 0
    distractor_static: int = 0
    distractor_dynamic: int = 0


@dataclass(frozen=True)
class DartNoise:
    """DART-style recording (Laskey et al. 2017): the world executes the operator's command plus a
    smooth random offset while the log's command topic carries the operator's clean command.

    The operator plans from its own command, not from where the robot is pushed, so every frame
    shows the robot a little off the clean path with the action that leads back to it: the
    demonstrations contain recoveries. The offset is recorded on its own topic
    (``/teleop/dart_offset``, JointState ``x y z gripper``, gripper always 0), so a log says what
    the robot really executed (command + offset).

    Attributes:
        sigma_m: Standard deviation of the xyz offset (m); 0 = off.
        tau_s: Correlation time of the offset (s; an Ornstein-Uhlenbeck process at the control rate).
    """

    sigma_m: float = 0.0
    tau_s: float = 0.4


class DartOffsets:
    """The DART offset of one episode (:class:`DartNoise`): an Ornstein-Uhlenbeck process at the control
    rate on a random stream of its own, seeded by the episode's seed (a re-simulation draws the same)."""

    def __init__(self, dart: DartNoise, seed: int):
        self.on, self.sigma_m = dart.sigma_m > 0, float(dart.sigma_m)
        self.rng = np.random.default_rng([int(seed), 15485863])
        self.keep = float(np.exp(-1.0 / (CONTROL_HZ * dart.tau_s)))
        self.offset = np.zeros(3)

    def step(self) -> np.ndarray:
        """The next control step's xyz offset (m)."""
        self.offset = self.keep * self.offset + np.sqrt(1 - self.keep**2) * self.sigma_m * self.rng.standard_normal(3)
        return self.offset


@dataclass(frozen=True)
class RecordConfig:
    """What ``eventvla sim record`` records.

    Attributes:
        output_dir: Root of the logs; files go to ``<output_dir>/<task>/<condition>/ep<seed:06d>.<ext>``.
        task: ``pick_place``, ``moving_target`` or ``all``.
        condition: ``static``, ``dynamic`` or ``all``.
        episodes: Episodes per condition (for each task).
        seed: Seed of the first episode; episode ``i`` of a (task, condition) uses ``seed + i``.
        dynamic_seed: Seed of the first dynamic episode (-1: ``seed``, so that static and dynamic
            episode ``i`` share a layout draw); the base corpus sets its own, so that its dynamic
            layouts are not its static ones.
        format: ``mcap``, ``bag`` or ``both``.
        image_size: Square camera images (pixels).
        layout: ``default``, ``wide`` (wider, mirrored) or ``scatter`` (anywhere; the base corpus).
        jpeg_quality: JPEG quality of the compressed images (0..100).
        reaction_delay_s: The scripted operator's reaction delay.
        moved_hand_side: How the operator passes a hand moved into its path: ``swerve`` (the side
            its path already runs) or ``glance`` (the standing hand's rule, readable from one frame).
        time_limit_s: Longest episode (s of sim time).
        stamp_jitter_ms: Standard deviation of the header stamp jitter (clipped at 3 sigma).
        dart: DART-style corrective noise (off by default): see :class:`DartNoise`.
        workers: Worker processes (1 records in this process).
        start_method: ``spawn`` or ``forkserver`` (MuJoCo/EGL state must not be forked).
    """

    output_dir: str = "runs/sim/logs"
    task: str = "all"
    condition: str = "all"
    episodes: EpisodeCounts = field(default_factory=EpisodeCounts)
    seed: int = 0
    dynamic_seed: int = -1
    format: str = "mcap"
    image_size: int = 128
    layout: str = "default"
    jpeg_quality: int = 90
    reaction_delay_s: float = REACTION_DELAY_S
    moved_hand_side: str = "swerve"
    time_limit_s: float = 12.0
    stamp_jitter_ms: float = 2.0
    dart: DartNoise = field(default_factory=DartNoise)
    workers: int = 2
    start_method: str = "spawn"


@dataclass(frozen=True)
class Job:
    task: str
    condition: str
    seed: int
    episode: int
    stem: str  # output path without extension
    static_scene: str = "standing"
    distractors: bool = False


def _choices(value: str, allowed: tuple[str, ...], key: str) -> tuple[str, ...]:
    if value == "all":
        return allowed
    if value not in allowed:
        raise UsageError(f"config key '{key}': {value!r}, expected one of {(*allowed, 'all')}")
    return (value,)


def validate(cfg: RecordConfig) -> None:
    """Raises ValueError naming the config key when a value is out of range."""
    _choices(cfg.task, TASKS, "task")
    _choices(cfg.condition, CONDITIONS, "condition")
    checks = [("format", cfg.format in FORMATS, f"one of {FORMATS}"),
              ("layout", cfg.layout in LAYOUTS, f"one of {LAYOUTS}"),
              ("image_size", 16 <= cfg.image_size <= 1024, "16..1024"),
              ("jpeg_quality", 1 <= cfg.jpeg_quality <= 100, "1..100"),
              ("workers", cfg.workers >= 1, ">= 1"),
              ("episodes", min(dataclasses.astuple(cfg.episodes)) >= 0,
               ">= 0 per condition"),
              ("start_method", cfg.start_method in ("spawn", "forkserver"), "spawn or forkserver"),
              ("reaction_delay_s", cfg.reaction_delay_s >= 0, ">= 0"),
              ("moved_hand_side", cfg.moved_hand_side in MOVED_HAND_SIDES, f"one of {MOVED_HAND_SIDES}"),
              ("dart.sigma_m", 0 <= cfg.dart.sigma_m <= 0.05, "0..0.05 m"),
              ("dart.tau_s", cfg.dart.tau_s > 0, "> 0 s")]
    for key, ok, expected in checks:
        if not ok:
            value = cfg
            for part in key.split("."):
                value = getattr(value, part)
            raise UsageError(f"config key '{key}': {value!r}, expected {expected}")


def extensions(fmt: str) -> tuple[str, ...]:
    return {"mcap": (".mcap",), "bag": (".bag",), "both": (".mcap", ".bag")}[fmt]


def jobs(cfg: RecordConfig) -> list[Job]:
    """Every episode of the config, in a stable order."""
    out = []
    for task in _choices(cfg.task, TASKS, "task"):
        for condition in _choices(cfg.condition, CONDITIONS, "condition"):
            scenes = [("standing", False)] * getattr(cfg.episodes, condition)
            if (task, condition) == ("pick_place", "static"):
                scenes += [("clear", False)] * cfg.episodes.static_clear
                scenes += [("transport", False)] * cfg.episodes.static_transport
            scenes += [("standing", True)] * getattr(cfg.episodes, f"distractor_{condition}")
            first = cfg.dynamic_seed if condition == "dynamic" and cfg.dynamic_seed >= 0 else cfg.seed
            for i, (scene, distractors) in enumerate(scenes):
                seed = first + i
                stem = str(Path(cfg.output_dir) / task / condition / f"ep{seed:06d}")
                out.append(Job(task, condition, seed, i, stem, static_scene=scene, distractors=distractors))
    return out


def _jitter(rng: np.random.Generator, sigma_ms: float) -> int:
    return int(round(float(np.clip(rng.normal(0.0, sigma_ms), -3 * sigma_ms, 3 * sigma_ms)) * 1e6))


def jpeg_bytes(rgb: np.ndarray, quality: int = 90) -> bytes:
    """The camera message payload the recorder writes for an RGB uint8 image (OpenCV JPEG)."""
    import cv2

    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [int(cv2.IMWRITE_JPEG_QUALITY), quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def run_episode(cfg: RecordConfig, job: Job) -> tuple[list[Message], dict]:
    """Simulates one teleop episode and returns its messages and a summary (stages, events, time)."""

    from eventvla.sim.teleop import ScriptedTeleop
    from eventvla.sim.world import JOINT_NAMES, SCENE_STATE_NAMES, WorldConfig

    wcfg = WorldConfig(task=job.task, condition=job.condition, image_size=cfg.image_size, seed=job.seed,
                       layout=cfg.layout, time_limit_s=cfg.time_limit_s, static_scene=job.static_scene,
                       distractors=job.distractors)
    rng = np.random.default_rng([job.seed, 104729])  # stamp jitter only
    info = {"instruction": "", "task": job.task, "condition": job.condition, "seed": job.seed,
            "episode": job.episode}
    if job.static_scene != "standing":  # standing-hand logs keep the info they always had
        info["static_scene"] = job.static_scene
    if job.distractors:  # (absent without: the logs of before keep their info)
        info["distractor_topic"] = DISTRACTOR_TOPIC
    msgs: list[Message] = []

    def ns(t: float) -> int:
        return EPOCH_NS + int(round(t * 1e9))

    def joints(topic: str, t: float, pos, vel) -> Message:
        return Message(topic, ns(t), ns(t) + _jitter(rng, cfg.stamp_jitter_ms), names=JOINT_NAMES,
                       position=tuple(float(x) for x in pos), velocity=tuple(float(x) for x in vel))

    world = _world(wcfg)
    obs = world.reset(wcfg)
    teleop = ScriptedTeleop(world, reaction_delay_s=cfg.reaction_delay_s, seed=job.seed,
                            moved_hand_side=cfg.moved_hand_side)
    info["instruction"] = obs.instruction
    msgs.append(Message("/episode/info", ns(0.0), text=json.dumps(info, sort_keys=True)))
    n_events, n_distractors, last_cmd = 0, 0, None
    dart = DartOffsets(cfg.dart, job.seed)
    while True:
        for cam, img in obs.images.items():
            msgs.append(Message(f"/camera/{cam}/compressed", ns(obs.t), ns(obs.t) + _jitter(rng, cfg.stamp_jitter_ms),
                                frame_id=f"{cam}_camera", data=jpeg_bytes(img, cfg.jpeg_quality)))
        for t, pos, vel in world.joint_samples:
            msgs.append(joints("/joint_states", t, pos, vel))
        msgs.append(Message("/sim/scene_state", ns(obs.t), ns(obs.t), names=SCENE_STATE_NAMES,
                            position=tuple(float(x) for x in world.scene_state()), velocity=()))
        for p in world.perturbations[n_events:]:
            msgs.append(Message("/sim/perturbation", ns(p.t), text=json.dumps(p.to_json(), sort_keys=True)))
        n_events = len(world.perturbations)
        for p in world.distractors[n_distractors:]:
            msgs.append(Message(DISTRACTOR_TOPIC, ns(p.t), text=json.dumps(p.to_json(), sort_keys=True)))
        n_distractors = len(world.distractors)
        if world.done:
            break
        action = teleop.act(obs)
        cmd_vel = np.zeros(4) if last_cmd is None else (action - last_cmd) * 30.0
        msgs.append(joints("/teleop/command", obs.t, action, cmd_vel))
        last_cmd = action
        executed = action
        if dart.on:
            offset = dart.step()
            msgs.append(joints("/teleop/dart_offset", obs.t, [*offset, 0.0], np.zeros(4)))
            executed = np.array([*(action[:3] + offset), action[3]], np.float32)
        obs = world.step(executed)
    summary = {"task": job.task, "condition": job.condition, "seed": job.seed, "episode": job.episode,
               "static_scene": job.static_scene, "duration_s": round(world.t, 4), "stages": world.stages(),
               "stage_times": world.stage_times(),
               "obstacle_contact": world.obstacle_contact,
               "perturbations": [p.to_json() for p in world.perturbations]}
    if job.distractors:
        summary["distractors"] = [p.to_json() for p in world.distractors]
    return msgs, summary


_WORLDS: dict[tuple[int, bool], object] = {}


def _world(wcfg):
    """One World per image size, distractors and process, reset for every episode (building one costs ~0.3 s)."""
    from eventvla.sim.world import World

    key = (wcfg.image_size, wcfg.distractors)
    if key not in _WORLDS:
        import atexit

        _WORLDS[key] = world = World(wcfg)
        atexit.register(world.close)
    return _WORLDS[key]


def record_job(cfg: RecordConfig, job: Job) -> dict:
    """Records one episode into every requested format; skips the formats already complete."""
    todo = [ext for ext in extensions(cfg.format) if not is_complete(job.stem + ext)]
    if not todo:
        return {**_summary_from_file(job, cfg.format), "skipped": True}
    Path(job.stem).parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    msgs, summary = run_episode(cfg, job)
    sim_s = time.perf_counter() - start
    info = json.loads(msgs[0].text)
    for ext in todo:
        if ext == ".mcap":
            write_mcap(job.stem + ext, msgs, {"episode": info, "eventvla": _outcome(summary, cfg)})
        else:
            write_bag(job.stem + ext, msgs)
    return {**summary, "skipped": False, "sim_wall_s": round(sim_s, 4),
            "wall_s": round(time.perf_counter() - start, 4), "files": [job.stem + ext for ext in todo]}


def _outcome(summary: dict, cfg: RecordConfig) -> dict[str, str]:
    return {"stages": json.dumps(summary["stages"], sort_keys=True), "duration_s": str(summary["duration_s"]),
            "perturbations": str(len(summary["perturbations"])), "image_size": str(cfg.image_size),
            "layout": cfg.layout, "reaction_delay_s": str(cfg.reaction_delay_s), "moved_hand_side": cfg.moved_hand_side,
            "dart_sigma_m": str(cfg.dart.sigma_m), "dart_tau_s": str(cfg.dart.tau_s),
            **({"distractors": str(len(summary["distractors"]))} if "distractors" in summary else {})}


def _summary_from_file(job: Job, fmt: str) -> dict:
    """What a skipped episode's MCAP metadata says of its outcome (unknown for bags only)."""
    base = {"task": job.task, "condition": job.condition, "seed": job.seed, "episode": job.episode,
            "static_scene": job.static_scene}
    if job.distractors:
        base["distractor_episode"] = True
    if fmt == "bag":
        return base
    meta = read_metadata(job.stem + ".mcap").get("eventvla", {})
    if "stages" in meta:
        base.update(stages=json.loads(meta["stages"]), duration_s=float(meta["duration_s"]))
    return base


def _worker(args: tuple[RecordConfig, Job]) -> dict:
    os.environ.setdefault("MUJOCO_GL", "egl")
    return record_job(*args)


def _results(cfg: RecordConfig, todo: list[Job]) -> Iterator[dict]:
    if cfg.workers == 1 or len(todo) <= 1:
        for job in todo:
            yield record_job(cfg, job)
        return
    import multiprocessing as mp

    with ProcessPoolExecutor(cfg.workers, mp_context=mp.get_context(cfg.start_method)) as pool:
        futures = [pool.submit(_worker, (cfg, job)) for job in todo]
        for fut in as_completed(futures):
            yield fut.result()


def success_table(results: list[dict]) -> dict[str, dict[str, dict]]:
    """Success rate (``full`` stage) per task and condition over the episodes with a known outcome
    (the static_clear / static_transport episodes under those names, distractor episodes with the
    suffix ``_distractor``)."""
    table: dict[str, dict[str, dict]] = {}
    for r in results:
        if "stages" not in r:
            continue
        scene = r.get("static_scene", "standing")
        condition = r["condition"] + ("" if scene == "standing" else f"_{scene}")
        if "distractors" in r or r.get("distractor_episode"):
            condition += "_distractor"
        cell = table.setdefault(r["task"], {}).setdefault(condition, {"episodes": 0, "success": 0})
        cell["episodes"] += 1
        cell["success"] += int(r["stages"]["full"])
    for conds in table.values():
        for cell in conds.values():
            cell["rate"] = round(cell["success"] / cell["episodes"], 4)
    return table


def record(cfg: RecordConfig) -> dict:
    """Records every episode of ``cfg`` and writes ``record_summary.json`` + ``config.yaml``.

    Returns:
        The summary: per-episode results, success table, wall time and sim time.
    """
    from tqdm import tqdm

    from eventvla.config import save_resolved, to_dict
    from eventvla.io import atomic_write_json
    from eventvla.provenance import git_commit, versions

    os.environ.setdefault("MUJOCO_GL", "egl")
    validate(cfg)
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    all_jobs = jobs(cfg)
    start = time.perf_counter()
    results = []
    for result in tqdm(_results(cfg, all_jobs), total=len(all_jobs), desc="sim record", unit="ep"):
        results.append(result)
    wall = time.perf_counter() - start
    results.sort(key=lambda r: (r["task"], r["condition"], r["seed"]))
    recorded = [r for r in results if not r.get("skipped")]
    sim_s = sum(r["duration_s"] for r in recorded)
    summary = {"config": to_dict(cfg), "versions": versions(), "git": git_commit(),
               "episodes": len(results), "recorded": len(recorded), "skipped": len(results) - len(recorded),
               "wall_s": round(wall, 3), "sim_s": round(sim_s, 3),
               "realtime_factor": round(sim_s / wall, 3) if recorded and wall > 0 else None,
               "success": success_table(results), "results": results}
    save_resolved(cfg, out)
    atomic_write_json(out / "record_summary.json", summary)
    return summary
