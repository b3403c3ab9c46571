"""Closed-loop replay: a fine-tuned policy and a deployment bundle drive the MuJoCo world in sim time.

One trial = one seeded episode of a setting (task + perturbation protocol) under one method (a
scheduler preset). The runtime (``eventvla.runtime``) does every scheduling decision; this module
only wires it to the world: ``Controller(bundle, policy, scheduler, clock="sim")`` runs inference
in simulated time (a chunk arrives exactly d control steps after its observation while the world
keeps stepping), the estimator scores at its rate against the anchor from the policy's own forward,
and the world's perturbation protocol reacts to the robot's motion. A trial records the stage-wise
outcome, the runtime accounting, the executed actions and their smoothness, and optionally an mp4
of the scene camera with the event score, the threshold and the trigger marks drawn under it.

Trial records hold no wall-clock quantity, so the same seeds give byte-identical JSON on any machine.

Usage:
    replayer = Replayer("runs/sim/bundle", "runs/sim/finetune/final")
    record = replayer.run_trial("event", "dynamic_obstacle", trial=0, seed=0)
    record["stages"], record["accounting"]["causes"]
    replay(ReplayConfig(bundle_dir="runs/sim/bundle", policy_dir="runs/sim/finetune/final", trials=5))
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

TRIAL_FORMAT = "eventvla.replay_trial/1"
#: The paper's methods as scheduler presets (fields of ``SchedulerConfig`` over the bundle's own).
METHODS: dict[str, dict[str, Any]] = {
    "sync": {"name": "sync"},
    "dynamicvla": {"name": "dynamicvla", "gap_steps": 0},
    "rtc": {"name": "rtc", "delay_steps": 8, "gap_steps": 20, "execution_horizon": 28},
    "gap0": {"name": "fixed_gap", "gap_steps": 0},
    "gap5": {"name": "fixed_gap", "gap_steps": 5},
    "gap25": {"name": "fixed_gap", "gap_steps": 25},
    "gap45": {"name": "fixed_gap", "gap_steps": 45},
    "event": {"name": "event"},
    # the event scheduler triggered by the world's own perturbation messages (an upper bound of the
    # learned estimator; eventvla.sim.expert.PerturbationOracle)
    "event_oracle": {"name": "event"},
}
#: Methods whose estimator is the world's perturbation oracle instead of the bundle's decoder.
ORACLE_METHODS: tuple[str, ...] = ("event_oracle",)
METHOD_LABELS = {"sync": "Synchronous", "dynamicvla": "DynamicVLA", "rtc": "RTC", "gap0": "Fixed g=0",
                 "gap5": "Fixed g=5", "gap25": "Fixed g=25", "gap45": "Fixed g=45", "event": "Ours (event)",
                 "event_oracle": "Event oracle"}
#: Where a chunk comes from: the fine-tuned policy, or the scripted teleoperator (eventvla.sim.expert).
CHUNK_SOURCES: tuple[str, ...] = ("policy", "expert")
#: The paper's three evaluation settings, and Task 2 without the plate moving: (task, condition).
SETTINGS: dict[str, tuple[str, str]] = {
    "static_obstacle": ("pick_place", "static"),
    "dynamic_obstacle": ("pick_place", "dynamic"),
    "moving_target": ("moving_target", "dynamic"),
    "moving_target_static": ("moving_target", "static"),
}


def method_label(method: str, chunk_source: str = "policy") -> str:
    """The table/figure label of a method; an expert RTC row says it runs RTC's schedule unguided."""
    if chunk_source == "expert" and METHODS[method].get("name") == "rtc":
        return "RTC (schedule only, no guidance)"
    return METHOD_LABELS[method]
STAGES = ("pick", "avoid", "place", "full")


@dataclass(frozen=True)
class VideoOptions:
    """The optional mp4 per trial.

    Attributes:
        enabled: Write ``videos/<method>/<setting>/trial_<i>.mp4``.
        trials: Only the first this many trials of each (method, setting) get a video.
        size: Pixels of the (upscaled) scene camera in the video.
        strip_px: Height of the score strip under the frame.
        crf: H.264 quality.
    """

    enabled: bool = False
    trials: int = 1
    size: int = 256
    strip_px: int = 64
    crf: int = 23


@dataclass(frozen=True)
class ReplayConfig:
    """``eventvla replay`` (``conf/replay.yaml``): N seeded trials of one method in one setting.

    Attributes:
        run_dir: Pipeline run folder; ``bundle_dir``, ``policy_dir`` and ``output_dir`` default into it.
        bundle_dir: Deployment bundle folder (``eventvla export``).
        policy_dir: Fine-tuned policy checkpoint (``eventvla finetune`` output).
        output_dir: Where trial JSONs, ``summary.json`` and videos go.
        method: One of ``sync dynamicvla rtc gap0 gap5 gap25 gap45 event event_oracle``.
        setting: ``static_obstacle``, ``dynamic_obstacle``, ``moving_target`` or ``moving_target_static``.
        chunk_source: ``policy`` (the fine-tuned policy) or ``expert`` (the scripted teleoperator
            plans each chunk from the scene at the request; isolates the scheduler from the policy).
        trials: Number of trials; trial i uses world and flow-noise seed ``seed + i``.
        seed: First trial seed (the same seeds give every method the same layouts). The default 1000
            is held out from the recorder's demonstration seeds (0 up) and the base corpus' (100000 up).
        time_limit_s: Episode time limit (sim seconds); the world also stops after success.
        delay_steps: Simulated inference delay d in control steps; None = the method's own (bundle's
            d; RTC's preset 8).
        device: Policy device (``cpu``, ``cuda``, ``auto``).
        threads: torch CPU threads per process (1 keeps results independent of the machine).
        render_size: Size (px) the world renders at, as when the training logs were recorded; each
            image then goes through the recorder's JPEG and the importer's decode and resize, so the
            policy sees what it was trained on. 0 = render at the bundle's size, no JPEG.
        video: The optional mp4 per trial.
        overwrite: Recompute trials that already have a JSON (else they are skipped: resume).
    """

    run_dir: str = "runs/sim"
    bundle_dir: str = "${run_dir}/bundle"
    policy_dir: str = "${run_dir}/finetune/final"
    output_dir: str = "${run_dir}/replay/${method}_${setting}"
    method: str = "event"
    setting: str = "dynamic_obstacle"
    chunk_source: str = "policy"
    trials: int = 5
    seed: int = 1000
    time_limit_s: float = 12.0
    delay_steps: int | None = None
    device: str = "cpu"
    threads: int = 1
    render_size: int = 128
    video: VideoOptions = dataclasses.field(default_factory=VideoOptions)
    overwrite: bool = False


def check_names(methods: list[str] | tuple[str, ...], settings: list[str] | tuple[str, ...],
                chunk_source: str = "policy") -> None:
    """Raises ValueError naming the unknown method, setting or chunk source and the allowed ones."""
    if chunk_source not in CHUNK_SOURCES:
        raise ValueError(f"config key 'chunk_source': unknown source {chunk_source!r}; expected one of "
                         f"{list(CHUNK_SOURCES)}")
    for m in methods:
        if m not in METHODS:
            raise ValueError(f"config key 'method(s)': unknown method {m!r}; expected one of {list(METHODS)}")
    for s in settings:
        if s not in SETTINGS:
            raise ValueError(f"config key 'setting(s)': unknown setting {s!r}; expected one of {list(SETTINGS)}")


def scheduler_for(bundle: Any, method: str, delay_steps: int | None = None):
    """The ``SchedulerConfig`` of ``method``: the bundle's recorded parameters with the method's preset."""
    check_names([method], [])
    overrides = dict(METHODS[method])
    if delay_steps is not None:
        overrides["delay_steps"] = int(delay_steps)
    return bundle.scheduler_config(**overrides)


def smoothness(actions: np.ndarray, control_hz: float = 30.0) -> dict[str, float | None]:
    """Jerk of the executed xyz targets (m/s^3, third finite difference) and its mean and max norm."""
    xyz = np.asarray(actions, dtype=np.float64)[:, :3]
    if len(xyz) < 4:
        return {"mean_jerk": None, "max_jerk": None}
    jerk = np.linalg.norm(np.diff(xyz, n=3, axis=0), axis=1) * control_hz**3
    return {"mean_jerk": float(jerk.mean()), "max_jerk": float(jerk.max())}


def rounded(obj: Any, digits: int = 6) -> Any:
    """Floats rounded (JSON-stable across runs and last-bit noise); containers recursively."""
    if isinstance(obj, float | np.floating):
        value = float(obj)
        return round(value, digits) if math.isfinite(value) else None
    if isinstance(obj, dict):
        return {str(k): rounded(v, digits) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [rounded(v, digits) for v in obj]
    if isinstance(obj, np.ndarray):
        return rounded(obj.tolist(), digits)
    if isinstance(obj, np.integer | np.bool_):
        return obj.item()
    return obj


def trial_path(root: Path | str, method: str, setting: str, trial: int, ext: str = "json") -> Path:
    """``<root>/<method>/<setting>/trial_<trial:04d>.<ext>``."""
    return Path(root) / method / setting / f"trial_{trial:04d}.{ext}"


class AsRecorded:
    """The world seen through the recording and import pipeline: each rendered image is encoded as the
    recorder writes it (:func:`eventvla.sim.record.jpeg_bytes`) and decoded and resized as the importer
    reads it (:func:`eventvla.ingest.messages.decode_image`), so a policy trained on imported logs sees
    the same kind of pixels in closed loop (rendering at the policy's size directly aliases and lacks
    the JPEG and resampling it was trained on)."""

    def __init__(self, world: Any, image_size: int, jpeg_quality: int = 90):
        self.world, self.size_hw, self.quality = world, (int(image_size), int(image_size)), int(jpeg_quality)

    def _convert(self, obs: Any) -> Any:
        from types import SimpleNamespace

        from eventvla.ingest.messages import decode_image
        from eventvla.sim.record import jpeg_bytes

        images = {cam: decode_image(SimpleNamespace(format="jpeg", data=jpeg_bytes(img, self.quality)),
                                    "sensor_msgs/msg/CompressedImage", self.size_hw)[0]
                  for cam, img in obs.images.items()}
        return dataclasses.replace(obs, images=images)

    def reset(self) -> Any:
        return self._convert(self.world.reset())

    def step(self, action: np.ndarray) -> Any:
        return self._convert(self.world.step(action))

    @property
    def done(self) -> bool:
        return self.world.done


class Replayer:
    """A loaded bundle and policy that run closed-loop trials (load once per process).

    Args:
        bundle: Bundle folder (``eventvla export``).
        policy: Policy checkpoint (``eventvla.policy.adapter.load_policy``); not loaded when
            ``chunk_source="expert"``.
        device: Policy device.
        threads: torch CPU threads (1: the same floating-point results on every machine).
        render_size: See ``ReplayConfig.render_size``.
        chunk_source: ``policy`` or ``expert`` (see ``ReplayConfig.chunk_source``).
    """

    def __init__(self, bundle: Path | str, policy: Path | str, device: str = "cpu", threads: int = 1,
                 render_size: int = 0, chunk_source: str = "policy"):
        os.environ.setdefault("MUJOCO_GL", "egl")
        import torch

        from eventvla.policy.adapter import load_policy
        from eventvla.runtime.bundle import load_bundle

        check_names([], [], chunk_source)
        if threads > 0:
            torch.set_num_threads(threads)
        self.chunk_source = chunk_source
        self.bundle = load_bundle(bundle)
        self.policy_dir = Path(policy).resolve()
        self.image_size = int(self.bundle.image_shape[1])
        self.render_size = int(render_size)
        if self.bundle.image_shape[1] != self.bundle.image_shape[2]:
            raise ValueError(f"{self.bundle.path}: the bundle's cameras are {self.bundle.image_shape[1:]} px; "
                             "the sim world renders square images")
        if chunk_source == "expert":  # the scripted operator plans every chunk: no policy to load
            self.policy, self.policy_matches_bundle = None, True
            return
        self.policy = load_policy(policy, device=device)
        if tuple(self.bundle.cameras) != tuple(self.policy.cameras):
            raise ValueError(f"{self.bundle.path}: bundle cameras {self.bundle.cameras} differ from the policy's "
                             f"{list(self.policy.cameras)} ({policy})")
        recorded = self.bundle.meta.get("policy", {}).get("checkpoint")
        # the anchor features come from this policy's forward: they must be the bundle encoder's
        self.policy_matches_bundle = recorded is None or Path(recorded).resolve() == self.policy_dir

    def run_trial(self, method: str, setting: str, trial: int, seed: int = 0, time_limit_s: float = 12.0,
                  delay_steps: int | None = None, video: VideoOptions | None = None,
                  video_path: Path | str | None = None) -> dict[str, Any]:
        """Runs one closed-loop episode and returns its JSON-able record (see data/README.md).

        Args:
            method: A key of :data:`METHODS`.
            setting: A key of :data:`SETTINGS`.
            trial: Trial index; the world layout and the flow noise use seed ``seed + trial``.
            time_limit_s: Episode time limit (sim seconds).
            delay_steps: Simulated inference delay d (None: the method's own).
            video, video_path: Write the trial's mp4 there (scene camera + score strip).
        """
        from eventvla.runtime.api import Controller, policy_callable
        from eventvla.runtime.loop import run_episode
        from eventvla.sim.expert import ORACLE_THRESHOLD, ExpertChunks, PerturbationOracle
        from eventvla.sim.world import World, WorldConfig

        check_names([method], [setting])
        task, condition = SETTINGS[setting]
        sched = scheduler_for(self.bundle, method, delay_steps)
        trial_seed = int(seed) + int(trial)
        oracle = method in ORACLE_METHODS
        frames: list[np.ndarray] = []
        max_steps = int(round(time_limit_s * sched.control_hz))
        wcfg = WorldConfig(task=task, condition=condition, image_size=self.render_size or self.image_size,
                           seed=trial_seed, time_limit_s=time_limit_s)
        with World(wcfg) as world:
            env = AsRecorded(world, self.image_size) if self.render_size else world
            policy: Any = self.policy
            if self.chunk_source == "expert":
                policy = ExpertChunks(world, sched.horizon, seed=trial_seed)
                env = policy.watch(env)
            elif oracle:  # the oracle's anchor is the request's time, not the policy's vision features
                policy = _without_features(policy_callable(self.policy, seed=trial_seed, task=task))
            ctl = Controller(self.bundle, policy, scheduler=sched, task=task, clock="sim", seed=trial_seed,
                             estimator=PerturbationOracle(world) if oracle else None,
                             threshold=ORACLE_THRESHOLD if oracle else None)
            threshold = ctl.runtime.scheduler.threshold
            if video_path is not None:
                def on_step(_tick: int, obs: Any, _action: np.ndarray) -> None:
                    frames.append(obs.images["front"])
            else:
                on_step = None
            with ctl:
                result = run_episode(env, ctl.runtime, max_steps=max_steps, on_step=on_step)
            stages, stage_times = world.stages(), world.stage_times()
            perturbations = [p.to_json() for p in world.perturbations]
            done, contact, sim_t = bool(world.done), bool(world.obstacle_contact), world.t
        records = result.records
        chunks = [{k: v for k, v in c.items() if k != "inference_s"} for c in records["chunks"]]
        summary = {k: v for k, v in records["summary"].items() if k != "mean_inference_s"}
        ticks = records["ticks"]
        record = {
            "format": TRIAL_FORMAT, "method": method, "setting": setting, "task": task, "condition": condition,
            "chunk_source": self.chunk_source, "trial": int(trial), "seed": trial_seed,
            "time_limit_s": float(time_limit_s), "scheduler": dataclasses.asdict(sched),
            "estimator": None if threshold is None else ("perturbation_oracle" if oracle else "bundle"),
            "threshold": threshold,
            "policy_matches_bundle": self.policy_matches_bundle,
            "stages": {k: bool(stages[k]) for k in STAGES}, "stage_times": stage_times,
            "obstacle_contact": contact, "done": done, "steps": result.steps, "sim_time_s": sim_t,
            "perturbations": perturbations,
            "accounting": summary,
            "smoothness": {**smoothness(result.actions, sched.control_hz),
                           "mean_jump": summary["jump"]["mean"], "max_jump": summary["jump"]["max"]},
            "chunks": chunks,
            "ticks": {"score": [t["score"] for t in ticks], "started": [t["started"] for t in ticks],
                      "chunk_id": [t["chunk_id"] for t in ticks], "held": [t["held"] for t in ticks]},
            "actions": result.actions,
        }
        record = rounded(record)
        if video_path is not None and frames:
            write_trial_video(video_path, frames, record, video or VideoOptions(enabled=True))
        return record


def _without_features(policy_fn: Any) -> Any:
    def call(request: Any) -> Any:
        return dataclasses.replace(policy_fn(request), features=None)

    return call


# ----------------------------------------------------------------------------- video


def _strip(record: dict, tick: int, width: int, height: int) -> np.ndarray:
    """The score strip up to ``tick``: score trace, threshold line, trigger and perturbation marks."""
    import cv2

    strip = np.full((height, width, 3), 24, np.uint8)
    scores = record["ticks"]["score"]
    n = max(len(scores), 1)
    thr = record["threshold"]
    top = max([s for s in scores if s is not None] + [thr or 0.0, 1e-6]) * 1.15

    def xy(i: int, s: float) -> tuple[int, int]:
        return int(i * (width - 1) / max(n - 1, 1)), int((height - 4) - s / top * (height - 8))

    for p in record["perturbations"]:
        i = int(round(p["t"] * record["scheduler"]["control_hz"]))
        if i <= tick:
            cv2.line(strip, (xy(i, 0)[0], 0), (xy(i, 0)[0], height - 1), (255, 150, 0), 1)
    for i, cause in enumerate(record["ticks"]["started"][: tick + 1]):
        if cause is not None:
            colour = (230, 40, 40) if cause == "event" else (120, 120, 120)
            x = xy(i, 0)[0]
            cv2.line(strip, (x, height - 10 if cause != "event" else 0), (x, height - 1), colour, 1)
    if thr is not None:
        y = xy(0, thr)[1]
        cv2.line(strip, (0, y), (width - 1, y), (240, 220, 60), 1)
    pts = [xy(i, s) for i, s in enumerate(scores[: tick + 1]) if s is not None]
    if len(pts) >= 2:
        cv2.polylines(strip, [np.array(pts, np.int32)], False, (80, 200, 255), 1, cv2.LINE_AA)
    cv2.putText(strip, f"{record['method']} t={tick / record['scheduler']['control_hz']:.1f}s", (3, 11),
                cv2.FONT_HERSHEY_SIMPLEX, 0.35, (230, 230, 230), 1, cv2.LINE_AA)
    # legend under the title: what each colour is
    labels = [("score", (80, 200, 255)), ("threshold", (240, 220, 60)), ("event start", (230, 40, 40)),
              ("gap start", (120, 120, 120)), ("perturbation", (255, 150, 0))]
    if thr is None:
        labels = [lb for lb in labels if lb[0] not in ("score", "threshold", "event start")]
    x = 3
    for text, colour in labels:
        (w, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.28, 1)
        if x + w > width - 2:
            break
        cv2.putText(strip, text, (x, 21), cv2.FONT_HERSHEY_SIMPLEX, 0.28, colour, 1, cv2.LINE_AA)
        x += w + 6
    return strip


def write_trial_video(path: Path | str, frames: list[np.ndarray], record: dict, opts: VideoOptions) -> Path:
    """Encodes the scene frames, upscaled to ``opts.size``, with the score strip under each frame."""
    import cv2

    from eventvla.sim.video import write_mp4

    out = []
    for tick, frame in enumerate(frames):
        big = cv2.resize(frame, (opts.size, opts.size), interpolation=cv2.INTER_NEAREST)
        out.append(np.concatenate([big, _strip(record, tick, opts.size, opts.strip_px)], axis=0))
    return write_mp4(path, out, fps=int(record["scheduler"]["control_hz"]), crf=opts.crf)


# ----------------------------------------------------------------------------- eventvla replay


def success_summary(records: list[dict]) -> dict[str, Any]:
    """Stage-wise success counts and rates, and mean accounting/smoothness numbers, of some trials."""
    n = len(records)
    out: dict[str, Any] = {"trials": n}
    for stage in STAGES:
        k = sum(bool(r["stages"][stage]) for r in records)
        out[stage] = {"success": k, "rate": k / n if n else None}

    def mean(values: list) -> float | None:
        values = [v for v in values if v is not None]
        return float(np.mean(values)) if values else None

    acc = [r["accounting"] for r in records]
    out["inferences"] = mean([a["inferences"] for a in acc])
    out["events"] = mean([a["causes"].get("event", 0) for a in acc])
    out["starved_ticks"] = mean([a["starved_ticks"] for a in acc])
    out["deadline_misses"] = mean([a["deadline_misses"] for a in acc])
    out["executed_per_chunk"] = mean([a["executed_per_chunk"]["mean"] for a in acc])
    for key in ("mean_jerk", "max_jerk", "mean_jump", "max_jump"):
        out[key] = mean([r["smoothness"][key] for r in records])
    return rounded(out)


def replay(cfg: ReplayConfig) -> dict[str, Any]:
    """``eventvla replay``: runs (or resumes) ``cfg.trials`` trials and writes ``summary.json``.

    Returns:
        The summary (also written to ``<output_dir>/summary.json``).

    Raises:
        ValueError: Unknown method/setting, bad trial count, or a resumed folder of other parameters.
    """
    from eventvla.sim.benchmark import TrialJob, run_jobs, write_summary

    check_names([cfg.method], [cfg.setting])
    if cfg.trials < 1:
        raise ValueError(f"config key 'trials': {cfg.trials}, expected >= 1")
    jobs = [TrialJob(cfg.method, cfg.setting, i) for i in range(cfg.trials)]
    records = run_jobs(cfg, jobs, workers=1)
    per_trial = [{"trial": r["trial"], "seed": r["seed"], "stages": r["stages"], "steps": r["steps"],
                  "inferences": r["accounting"]["inferences"], "events": r["accounting"]["causes"].get("event", 0),
                  "perturbations": len(r["perturbations"])} for r in records]
    summary = {"method": cfg.method, "setting": cfg.setting, **success_summary(records), "per_trial": per_trial}
    write_summary(cfg, Path(cfg.output_dir), summary)
    return summary
