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
from eventvla.sim.methods import ORACLE_METHODS, SETTINGS, STAGES, check_names, scheduler_for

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
        render_size: See ``TrialSettings.render_size``.
        chunk_source: ``policy`` or ``expert`` (see ``TrialSettings.chunk_source``).
        noise_scale: The policy's flow-noise scale (see ``TrialSettings.noise_scale``).
    """

    def __init__(self, bundle: Path | str, policy: Path | str, device: str = "cpu", threads: int = 1,
                 render_size: int = 0, chunk_source: str = "policy", noise_scale: float = 1.0):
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
        from eventvla.runtime.api import Controller, policy_callable
        from eventvla.runtime.loop import run_episode
        from eventvla.sim.expert import ORACLE_THRESHOLD, ExpertChunks, PerturbationOracle
        from eventvla.sim.video import write_trial_video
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
            "time_limit_s": float(time_limit_s), "scheduler": {**dataclasses.asdict(sched), "execution_horizon": ctl.runtime.scheduler.execution_horizon},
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
