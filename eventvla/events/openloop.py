"""Open-loop replay of a recorded episode through the bundle: where does the estimator fire?

The recorded frames play back as they were (the robot's actions change nothing), while the runtime
runs the ``event`` scheduler on them exactly as it would live: the initial inference at frame 0,
then the estimator every ``estimator_every`` frames against the anchor, an event after
``consecutive`` scores above the task threshold (a new inference and anchor, d frames later), and
otherwise a new inference H - d frames after each arrival. The "policy" returns the recorded
actions from the inference frame on (the chunks do not matter here; the anchors and triggers do),
so the anchor is the bundle's own encoding of the inference frame.

Outputs: ``<output_dir>/episode_<i>.json`` (scores, triggers, perturbations, the delay from each
perturbation to the next event) and ``episode_<i>.png`` (score over time, threshold, trigger and
perturbation marks).

Usage:
    result = replay_log(ReplayLogConfig(bundle_dir="runs/sim/bundle", dataset_dir="runs/sim/dataset", episode=41))
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from eventvla.errors import UsageError
from eventvla.keys import ACTION

LOG_FORMAT = "eventvla.replay_log/1"


@dataclass(frozen=True)
class ReplayLogConfig:
    """``eventvla replay-log`` (``conf/replay_log.yaml``).

    Attributes:
        run_dir: Pipeline run folder; ``bundle_dir``, ``dataset_dir`` and ``output_dir`` default into it.
        bundle_dir: Deployment bundle folder.
        dataset_dir: LeRobot v3 dataset folder with the eventvla sidecar (``eventvla import-logs``).
        episode: Episode index; None = the first dynamic episode of the sidecar.
        threshold_task: Whose threshold applies; None = the episode's task.
        output_dir: Where the JSON and the PNG go.
        match_window_s: An event within this long after a perturbation counts as its detection.
    """

    run_dir: str = "runs/sim"
    bundle_dir: str = "${run_dir}/bundle"
    dataset_dir: str = "${run_dir}/dataset"
    episode: int | None = None
    threshold_task: str | None = None
    output_dir: str = "${run_dir}/replay/open_loop"
    match_window_s: float = 1.5


class RecordedEpisode:
    """A list of recorded observations as an environment: ``step`` ignores the action."""

    def __init__(self, frames: list[Any]):
        if not frames:
            raise ValueError("a recorded episode needs at least one frame")
        self.frames, self.index = frames, 0

    def reset(self) -> Any:
        self.index = 0
        return self.frames[0]

    def step(self, action: np.ndarray) -> Any:
        self.index += 1
        return self.frames[min(self.index, len(self.frames) - 1)]

    @property
    def done(self) -> bool:
        """True once the last frame has been handed to the runtime (every frame is one tick)."""
        return self.index >= len(self.frames)


def score_episode(bundle: Any, frames: list[Any], actions: np.ndarray, threshold: float) -> dict[str, Any]:
    """Runs the ``event`` scheduler of ``bundle`` over recorded frames; returns the accounting rows.

    Args:
        bundle: A loaded bundle (``eventvla.runtime.bundle.load_bundle``).
        frames: Observations (dataset frame dicts with ``observation.images.*``, ``observation.state``).
        actions: (T, action_dim) recorded actions (returned as the chunks).
        threshold: The event threshold.
    """
    from eventvla.runtime.api import BundleEstimator
    from eventvla.runtime.clock import SimClock
    from eventvla.runtime.loop import ChunkResult, Runtime, run_episode
    from eventvla.runtime.schedulers import build_scheduler

    cfg = bundle.scheduler_config(name="event")
    actions = np.asarray(actions, np.float32)

    def recorded_chunk(request) -> ChunkResult:
        idx = np.minimum(np.arange(request.tick, request.tick + cfg.horizon), len(actions) - 1)
        return ChunkResult(actions=actions[idx])  # features None: the anchor is the bundle's encoding

    # before the first chunk the robot holds the command it was recorded executing
    runtime = Runtime(build_scheduler(cfg, threshold), recorded_chunk, BundleEstimator(bundle), SimClock(cfg.control_hz),
                      hold_fn=lambda frame: np.asarray(frame[ACTION], np.float32))
    result = run_episode(RecordedEpisode(frames), runtime, max_steps=len(frames))
    return {"scheduler": cfg, "records": result.records}


def _load_episode(dataset_root: Path, episode: int | None) -> tuple[list[dict], np.ndarray, Any, float]:
    from eventvla.episodes import read_episode_infos
    from eventvla.events.build import episode_actions, episode_ranges
    from eventvla.lerobot_datasets import lerobot_dataset

    infos = {e.episode_index: e for e in read_episode_infos(dataset_root)}
    if episode is None:
        dynamic = [i for i, e in sorted(infos.items()) if e.condition == "dynamic"]
        if not dynamic:
            raise UsageError(f"{dataset_root}/meta/eventvla_episodes.jsonl: no dynamic episode; set episode=")
        episode = dynamic[0]
    if episode not in infos:
        raise UsageError(f"config key 'episode': {episode} is not in {dataset_root} (episodes {sorted(infos)})")
    dataset = lerobot_dataset(f"local/{dataset_root.name}", root=dataset_root)
    start, stop = episode_ranges(dataset)[episode]
    frames = [dataset[i] for i in range(start, stop)]
    return frames, episode_actions(dataset, start, stop), infos[episode], float(dataset.fps)


def replay_log(cfg: ReplayLogConfig) -> dict[str, Any]:
    """``eventvla replay-log``: scores one recorded episode and writes its JSON and PNG.

    Raises:
        UsageError: Unknown episode or no dynamic episode (the message names the key).
        BundleError: an uncalibrated task.
    """
    from eventvla.config import save_resolved
    from eventvla.io import atomic_write_json, rounded
    from eventvla.runtime.bundle import load_bundle

    bundle = load_bundle(cfg.bundle_dir)
    root = Path(cfg.dataset_dir)
    frames, actions, info, fps = _load_episode(root, cfg.episode)
    task = cfg.threshold_task or info.task
    threshold = bundle.threshold(task)
    scored = score_episode(bundle, frames, actions, threshold)
    doc = open_loop_report(scored["records"], list(info.perturbation_frames), list(info.perturbation_kinds), fps,
                           threshold, cfg.match_window_s)
    doc = rounded({"format": LOG_FORMAT, "dataset": str(root.resolve()), "episode": info.episode_index,
                   "task": info.task, "threshold_task": task, "condition": info.condition, "fps": fps,
                   "scheduler": {k: getattr(scored["scheduler"], k) for k in
                                 ("horizon", "delay_steps", "estimator_hz", "consecutive")}, **doc})
    out = Path(cfg.output_dir)
    stem = f"episode_{info.episode_index:06d}"
    atomic_write_json(out / f"{stem}.json", doc)
    score_timeline([s["t"] for s in doc["scores"]], [s["score"] for s in doc["scores"]], threshold,
                   [e["t"] for e in doc["triggers"]], [p["t"] for p in doc["perturbations"]],
                   out / f"{stem}.png", title=f"{root.name} episode {info.episode_index} ({info.task}, "
                   f"{info.condition}): open-loop event scores")
    save_resolved(cfg, out)
    return doc


def open_loop_report(records: dict, perturbation_frames: list[int], kinds: list[str], fps: float,
                     threshold: float, match_window_s: float) -> dict[str, Any]:
    """Scores, event triggers and perturbations with times, and each perturbation's detection delay."""
    ticks = records["ticks"]
    scores = [{"frame": t["tick"], "t": t["tick"] / fps, "score": t["score"]} for t in ticks if t["score"] is not None]
    triggers = [{"frame": t["tick"], "t": t["tick"] / fps} for t in ticks if t["started"] == "event"]
    gaps = [t["tick"] / fps for t in ticks if t["started"] == "gap"]
    perts = []
    for i, f in enumerate(perturbation_frames):
        t = f / fps
        after = [e["t"] - t for e in triggers if 0 <= e["t"] - t <= match_window_s]
        perts.append({"frame": int(f), "t": t, "kind": kinds[i] if i < len(kinds) else "",
                      "detected_after_s": min(after) if after else None})
    unmatched = [e for e in triggers if not any(0 <= e["t"] - p["t"] <= match_window_s for p in perts)]
    return {"threshold": threshold, "scores": scores, "triggers": triggers, "gap_starts_s": gaps,
            "perturbations": perts, "detected": sum(p["detected_after_s"] is not None for p in perts),
            "unmatched_triggers": len(unmatched), "frames": len(ticks)}


def score_timeline(times_s: list[float], scores: list[float], threshold: float | None,
                   triggers_s: list[float], perturbations_s: list[float], path: Path | str,
                   title: str = "") -> Path:
    """Event score over time with the threshold, trigger marks (red) and perturbation marks (orange)."""
    from eventvla.plots import pyplot, save_png

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 2.8))
    ax.plot(times_s, scores, color="#1F77B4", linewidth=1, marker=".", markersize=2, label="event score")
    if threshold is not None:
        ax.axhline(threshold, color="#BCBD22", linestyle="--", linewidth=1, label=f"threshold {threshold:.3g}")
    for i, t in enumerate(triggers_s):
        ax.axvline(t, color="#D62728", linewidth=1, label="trigger" if i == 0 else None)
    for i, t in enumerate(perturbations_s):
        ax.axvline(t, color="#FF9F1C", linewidth=2, alpha=0.6, label="perturbation" if i == 0 else None)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("score")
    ax.legend(fontsize=7, loc="upper right")
    ax.set_title(title, fontsize=9)
    return save_png(fig, path)
