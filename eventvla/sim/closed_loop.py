"""One closed-loop trial: a fine-tuned policy and a deployment bundle drive the MuJoCo world in sim time.

One trial = one seeded episode of a setting (task + perturbation protocol) under one method (a
scheduler preset, :mod:`eventvla.sim.methods`). The runtime (``eventvla.runtime``) does every
scheduling decision; this module only wires it to the world: ``Controller(bundle, policy, scheduler,
clock="sim")`` runs inference in simulated time (a chunk arrives exactly d control steps after its
observation while the world keeps stepping), the estimator scores at its rate against the anchor
from the policy's own forward, and the world's perturbation protocol reacts to the robot's motion.
A trial records the stage-wise outcome, the runtime accounting, the executed actions and their
smoothness, and optionally an mp4 of the scene camera with the event score, the threshold and the
trigger marks drawn under it (:func:`eventvla.sim.video.write_trial_video`).

Trial records hold no wall-clock quantity, so the same seeds give byte-identical JSON on any machine.
Many trials, resumable and in parallel: :mod:`eventvla.sim.trials`.

Usage:
    replayer = Replayer("runs/sim/bundle", "runs/sim/finetune/final")
    record = replayer.run_trial("event", "dynamic_obstacle", trial=0, seed=1000)
    record["stages"], record["accounting"]["causes"]
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from eventvla.errors import InputError
from eventvla.io import rounded
from eventvla.sim.methods import (
    DISTRACTOR_SETTINGS,
    METHOD_TRIGGERS,
    ORACLE_METHODS,
    SETTINGS,
    STAGES,
    check_names,
    scheduler_for,
)

TRIAL_FORMAT = "eventvla.replay_trial/1"


class ReplayError(InputError):
    """A bundle, policy or trial folder that the closed-loop trials cannot use (the message names it)."""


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


def smoothness(actions: np.ndarray, control_hz: float = 30.0) -> dict[str, float | None]:
    """Jerk of the executed xyz targets (m/s^3, third finite difference) and its mean and max norm."""
    xyz = np.asarray(actions, dtype=np.float64)[:, :3]
    if len(xyz) < 4:
        return {"mean_jerk": None, "max_jerk": None}
    jerk = np.linalg.norm(np.diff(xyz, n=3, axis=0), axis=1) * control_hz**3
    return {"mean_jerk": float(jerk.mean()), "max_jerk": float(jerk.max())}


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
        from eventvla.sim.frames import mapped
        from eventvla.sim.record import jpeg_bytes

        def as_recorded(img: np.ndarray) -> np.ndarray:
            return decode_image(SimpleNamespace(format="jpeg", data=jpeg_bytes(img, self.quality)),
                                "sensor_msgs/msg/CompressedImage", self.size_hw)[0]

        return dataclasses.replace(obs, images=mapped(obs.images, as_recorded))  # lazy when the world is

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
        render_size: See ``TrialSettings.render_size``.
        chunk_source: ``policy`` or ``expert`` (see ``TrialSettings.chunk_source``).
        noise_scale: The policy's flow-noise scale (see ``TrialSettings.noise_scale``).
        lazy_images: Render a camera only when its frame is read (:mod:`eventvla.sim.frames`); False
            renders both cameras every tick (the same pixels and records, slower: the runner before
            lockstep trials, kept for ``benchmarks/trial_speed.py``).
    """

    def __init__(self, bundle: Path | str, policy: Path | str, device: str = "cpu", threads: int = 1,
                 render_size: int = 0, chunk_source: str = "policy", noise_scale: float = 1.0,
                 lazy_images: bool = True):
        os.environ.setdefault("MUJOCO_GL", "egl")
        import torch

        from eventvla.policy.adapter import load_policy
        from eventvla.runtime.bundle import load_bundle

        check_names([], [], chunk_source)
        if not noise_scale >= 0:
            raise ReplayError(f"config key 'noise_scale': {noise_scale}, expected >= 0")
        if threads > 0:
            torch.set_num_threads(threads)
        self.chunk_source = chunk_source
        self.lazy_images = bool(lazy_images)
        # worlds (a MuJoCo model, data and renderer each) kept between groups of trials: a reset world
        # steps exactly as a new one, and building a renderer costs about 40 ms (see :meth:`close`)
        self._worlds: dict[tuple[int, bool], list[Any]] = {}
        self.bundle = load_bundle(bundle)
        self.policy_dir = Path(policy).resolve()
        self.image_size = int(self.bundle.image_shape[1])
        self.render_size = int(render_size)
        if self.bundle.image_shape[1] != self.bundle.image_shape[2]:
            raise ReplayError(f"{self.bundle.path}: the bundle's cameras are {self.bundle.image_shape[1:]} px; "
                             "the sim world renders square images")
        if chunk_source == "expert":  # the scripted operator plans every chunk: no policy to load
            self.policy, self.policy_matches_bundle = None, True
            return
        self.policy = load_policy(policy, device=device)
        self.policy.noise_scale = float(noise_scale)
        if tuple(self.bundle.cameras) != tuple(self.policy.cameras):
            raise ReplayError(f"{self.bundle.path}: bundle cameras {self.bundle.cameras} differ from the policy's "
                             f"{list(self.policy.cameras)} ({policy})")
        recorded = self.bundle.meta.get("policy", {}).get("checkpoint")
        # the anchor features come from this policy's forward: they must be the bundle encoder's
        self.policy_matches_bundle = recorded is None or Path(recorded).resolve() == self.policy_dir

    def run_trial(self, method: str, setting: str, trial: int, seed: int = 0, time_limit_s: float = 12.0,
                  delay_steps: int | None = None, video: VideoOptions | None = None,
                  video_path: Path | str | None = None) -> dict[str, Any]:
        """Runs one closed-loop episode and returns its JSON-able record (see data/README.md).

        Args:
            method: One of :data:`eventvla.sim.methods.METHODS`.
            setting: A key of :data:`eventvla.sim.methods.SETTINGS`.
            trial: Trial index; the world layout and the flow noise use seed ``seed + trial``.
            time_limit_s: Episode time limit (sim seconds).
            delay_steps: Simulated inference delay d (None: the method's own).
            video, video_path: Write the trial's mp4 there (scene camera + score strip).
        """
        return self.run_trials(method, setting, [trial], seed, time_limit_s, delay_steps, video, [video_path])[0]

    def run_trials(self, method: str, setting: str, trials: list[int], seed: int = 0, time_limit_s: float = 12.0,
                   delay_steps: int | None = None, video: VideoOptions | None = None,
                   video_paths: list[Path | str | None] | None = None,
                   latency: Any = None, estimator_latency: Any = None) -> list[dict[str, Any]]:
        """Runs several trials of one method and setting in lockstep and returns their records.

        Each trial has its own world, runtime and seeded flow noise; the worlds step together, and on
        each tick the policy requests of every trial are answered in one batched forward
        (:class:`eventvla.runtime.api.BatchedPolicy`) and the estimator scores in one batched call
        (:func:`eventvla.runtime.loop.run_episodes`). Cameras render only when read
        (:mod:`eventvla.sim.frames`). A trial's record equals its own :meth:`run_trial` to float
        tolerance (batched matrix products may round differently).

        Args:
            trials: Trial indices; trial i uses world and flow-noise seed ``seed + i``.
            video_paths: Per trial, where to write its mp4 (None: no video).
            latency: A ``LatencyConfig`` of the simulated inference delay (None: exactly d); each trial
                draws with its own seed and records the delays (``latency.sampled``).
            estimator_latency: A ``LatencyConfig`` of each estimator evaluation's compute time (ticks,
                planned 1); None: none. Recorded as ``estimator_latency.sampled``.
            (the rest as :meth:`run_trial`)
        """
        from contextlib import ExitStack

        from eventvla.runtime.api import Controller
        from eventvla.runtime.clock import SimClock
        from eventvla.runtime.latency import ESTIMATOR_STREAM, LatencyConfig, LatencyModel
        from eventvla.runtime.loop import run_episodes
        from eventvla.sim.expert import ORACLE_THRESHOLD, PerturbationOracle
        from eventvla.sim.video import write_trial_video
        from eventvla.sim.world import WorldConfig

        check_names([method], [setting])
        task, condition = SETTINGS[setting]
        sched = scheduler_for(self.bundle, method, delay_steps)
        oracle = method in ORACLE_METHODS
        trigger = METHOD_TRIGGERS.get(method, "decoder")
        max_steps = int(round(time_limit_s * sched.control_hz))
        video_paths = list(video_paths or [None] * len(trials))
        latency = latency or LatencyConfig()
        estimator_latency = estimator_latency or LatencyConfig()
        models, estimator_models = [], []
        bundle_estimator, batcher = self._group_sources(sched, task, oracle, trigger)
        with ExitStack() as stack:
            worlds, envs, controllers, frames, hooks = [], [], [], [], []
            for trial, video_path in zip(trials, video_paths, strict=True):
                trial_seed = int(seed) + int(trial)
                wcfg = WorldConfig(task=task, condition=condition, image_size=self.render_size or self.image_size,
                                   seed=trial_seed, time_limit_s=time_limit_s,
                                   distractors=setting in DISTRACTOR_SETTINGS)
                world = self._world(len(worlds), wcfg)
                # (the oracle's anchor is the request's time: it declares anchor_from_policy = False)
                estimator = PerturbationOracle(world) if oracle else bundle_estimator
                env, policy = self._trial_policy(world, sched, trial_seed, batcher, bundle_estimator)
                models.append(LatencyModel(latency, seed=trial_seed))
                estimator_models.append(None if estimator_latency.is_fixed else
                                        LatencyModel(estimator_latency, seed=trial_seed, stream=ESTIMATOR_STREAM))
                ctl = stack.enter_context(Controller(
                    self.bundle, policy, scheduler=sched, task=task, clock=SimClock(sched.control_hz, models[-1]),
                    seed=trial_seed,
                    estimator=estimator, threshold=ORACLE_THRESHOLD if oracle else None, trigger=trigger,
                    estimator_latency=estimator_models[-1]))
                trial_frames: list[np.ndarray] = []
                hooks.append(None if video_path is None else
                             (lambda _t, obs, _a, into=trial_frames: into.append(obs.images["front"])))
                worlds.append(world), envs.append(env), controllers.append(ctl), frames.append(trial_frames)
            results = run_episodes(envs, [c.runtime for c in controllers], max_steps, on_step=hooks)
            outcomes = [_outcome(w) for w in worlds]
        out = []
        for trial, ctl, result, outcome, trial_frames, path, model, est_model in zip(
                trials, controllers, results, outcomes, frames, video_paths, models, estimator_models, strict=True):
            record = self._record(method, setting, trial, seed, time_limit_s, sched, ctl, result, outcome,
                                  "perturbation_oracle" if oracle else f"bundle:{trigger}")
            _record_latencies(record, latency, model, estimator_latency, est_model)
            if path is not None and trial_frames:
                write_trial_video(path, trial_frames, record, video or VideoOptions(enabled=True))
            out.append(record)
        return out

    def _group_sources(self, sched, task: str, oracle: bool, trigger: str):
        """What answers a group's requests: the bundle estimator shared by its trials (its scores batch;
        ``eventvla.runtime.loop.score_all``; None for the oracle and the fixed schedules) and, for policy
        chunks, the batched policy (RTC-guided where the schedule is)."""
        from eventvla.runtime.api import BatchedPolicy, BundleEstimator
        from eventvla.runtime.schedulers import build_scheduler

        bundle_estimator = BundleEstimator(self.bundle, trigger=trigger, task=task) \
            if sched.name == "event" and not oracle else None
        batcher = None
        if self.chunk_source == "policy":
            probe = build_scheduler(sched, threshold=0.0 if sched.name == "event" else None)
            handle = self.policy.rtc(enabled=True, execution_horizon=probe.execution_horizon) if probe.guided \
                else self.policy
            batcher = BatchedPolicy(handle, task)
        return bundle_estimator, batcher

    def _trial_policy(self, world, sched, trial_seed: int, batcher, bundle_estimator):
        """A trial's observation source and chunk source: the batched policy's seeded stream, or the scripted
        expert watching the world (anchored on the bundle's encoder when an estimator reads its features)."""
        from eventvla.sim.expert import ExpertChunks

        env = AsRecorded(world, self.image_size) if self.render_size else world
        if batcher is not None:
            return env, batcher.policy_fn(trial_seed)
        expert = ExpertChunks(world, sched.horizon, seed=trial_seed)
        env, policy = expert.watch(env), expert
        if bundle_estimator is not None:
            policy = _with_anchor(expert, bundle_estimator)
        return env, policy

    def _world(self, index: int, cfg: Any) -> Any:
        """The ``index``-th pooled world of ``cfg``'s image size and distractors, configured for ``cfg`` (reset
        by the run)."""
        from eventvla.sim.world import World

        pool = self._worlds.setdefault((cfg.image_size, cfg.distractors), [])
        while len(pool) <= index:
            pool.append(World(cfg, lazy_images=self.lazy_images))
        pool[index].configure(cfg)
        return pool[index]

    def close(self) -> None:
        """Closes the pooled worlds' renderers (the Replayer stays usable: worlds are built again)."""
        for pool in self._worlds.values():
            for world in pool:
                world.close()
        self._worlds.clear()

    def __enter__(self) -> Replayer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _record(self, method: str, setting: str, trial: int, seed: int, time_limit_s: float, sched: Any, ctl: Any,
                result: Any, outcome: dict, estimator: str) -> dict[str, Any]:
        """A trial's JSON-able record (data/README.md): no wall-clock quantity, so the same seeds give
        byte-identical JSON on any machine."""
        task, condition = SETTINGS[setting]
        threshold = ctl.runtime.scheduler.threshold
        records = result.records
        chunks = [{k: v for k, v in c.items() if k != "inference_s"} for c in records["chunks"]]
        summary = {k: v for k, v in records["summary"].items() if k != "mean_inference_s"}
        ticks = records["ticks"]
        stages = outcome["stages"]
        record = {
            "format": TRIAL_FORMAT, "method": method, "setting": setting, "task": task, "condition": condition,
            "chunk_source": self.chunk_source, "trial": int(trial), "seed": int(seed) + int(trial),
            "time_limit_s": float(time_limit_s),
            "scheduler": {**dataclasses.asdict(sched), "execution_horizon": ctl.runtime.scheduler.execution_horizon},
            "estimator": None if threshold is None else estimator,
            "threshold": threshold,
            "policy_matches_bundle": self.policy_matches_bundle,
            "stages": {k: bool(stages[k]) for k in STAGES}, "stage_times": outcome["stage_times"],
            "obstacle_contact": outcome["contact"], "done": outcome["done"], "steps": result.steps,
            "sim_time_s": outcome["sim_t"], "perturbations": outcome["perturbations"],
            **({"distractors": outcome["distractors"]} if outcome["distractors"] else {}),
            "accounting": summary,
            "smoothness": {**smoothness(result.actions, sched.control_hz),
                           "mean_jump": summary["jump"]["mean"], "max_jump": summary["jump"]["max"]},
            "chunks": chunks,
            "ticks": {"score": [t["score"] for t in ticks], "started": [t["started"] for t in ticks],
                      "chunk_id": [t["chunk_id"] for t in ticks], "held": [t["held"] for t in ticks]},
            "actions": result.actions,
        }
        return rounded(record)


def _outcome(world) -> dict[str, Any]:
    """What a trial's world ended with (its record's outcome fields)."""
    return {"stages": world.stages(), "stage_times": world.stage_times(),
            "perturbations": [p.to_json() for p in world.perturbations],
            "distractors": [p.to_json() for p in world.distractors], "done": bool(world.done),
            "contact": bool(world.obstacle_contact), "sim_t": world.t}


def _record_latencies(record: dict, latency, model, estimator_latency, est_model) -> None:
    """The sampled delays into a trial's record (absent for the fixed latency: the records of before stay
    byte-identical)."""
    if not latency.is_fixed:
        record["latency"] = {**dataclasses.asdict(latency), "sampled": list(model.sampled)}
    if est_model is not None:
        record["estimator_latency"] = {**dataclasses.asdict(estimator_latency), "sampled": list(est_model.sampled)}


def _with_anchor(policy_fn: Any, estimator: Any) -> Any:
    """The expert's chunks carry no vision features: encode the request's observation in its own tick
    (its lazy frames are gone by the arrival), the same anchor the runtime would encode at the arrival."""

    def call(request: Any) -> Any:
        result = policy_fn(request)
        if result.features is None:
            result = dataclasses.replace(result, features=estimator.encode(request.observation))
        return result

    return call
