"""``eventvla calibrate``: per-task P90 thresholds of the event decoder, what the two-consecutive
rule does with them, and the Fig. 3-style score distributions.

Threshold: per task, the ``percentile``-th percentile (numpy's ``linear`` method) of the decoder's
scores over every pair of the task's static episodes held out from decoder training (the
``split.json`` of ``train-decoder``); when a task has no held-out static episode, all its static
episodes are used and a warning is recorded in ``thresholds.json``. A task without any static
episode is an error.

Runtime simulation (:func:`simulate_episode`, one held-out episode at a time, decoder scores from
stored features, no policy; it drives ``eventvla.runtime.loop.Runtime`` itself, with an estimator
that looks the features up by frame, so the timing is the runtime's own): an inference starts from
frame a (the anchor, a = 0 first); its chunk arrives d steps later, and from that arrival the
estimator scores (anchor, frame a + k) every e = ``estimator_every`` steps, k = d, d + e, ... < H
(estimation never overlaps inference). The :class:`~eventvla.runtime.trigger.EventTrigger` rule
fires on ``consecutive`` exceedances in a row: an inference starts at once from that frame, the
next anchor. Without an event the next inference starts H - d steps after the arrival (the
largest stall-free gap), i.e. at a + H. Reported: false triggers per minute on static episodes and, per
perturbation frame p of a dynamic episode, the delay to the first trigger after p (and to the first
new inference of any kind, which is when the policy sees the change).

Usage:
    eventvla calibrate decoder_dir=runs/sim/decoder thresholds=runs/sim/thresholds.json
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from eventvla.events.decoder import DecoderError

log = logging.getLogger(__name__)

PERCENTILE_METHOD = "linear"


class CalibrationError(DecoderError):
    """Calibration cannot be done from these inputs (the message says which task and file)."""


@dataclass(frozen=True)
class FeatDistOptions:
    """The training-free feature-distance estimator (``event_featdist``; :mod:`eventvla.events.featdist`).

    Attributes:
        enabled: Calibrate it beside the decoder (its thresholds, cameras and trigger simulation go
            into ``thresholds.json["featdist"]`` and from there into the bundle).
        cameras: Camera names to use (e.g. ``[observation.images.front]`` or ``[all]``); empty = per
            task, the camera subset with the best AUROC on the decoder's training episodes.
    """

    enabled: bool = True
    cameras: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class CalibrateConfig:
    """``eventvla calibrate``.

    Attributes:
        decoder_dir: Output of ``eventvla train-decoder``.
        events_dir: Event shards; empty = the directory recorded in the decoder's metadata.
        output_dir: Figures, tables and the trigger simulation.
        thresholds: Where ``thresholds.json`` is written (also copied into ``output_dir``); the key was
            ``thresholds_path`` (still read, with a warning, for one release).
        percentile: Percentile of the static scores used as the threshold.
        consecutive: Consecutive exceedances that declare an event.
        held_out_only: Use the decoder's validation episodes where possible (else every episode).
        estimator_every: Control steps between estimator evaluations (2 = 15 Hz at 30 Hz).
        fps: Control / camera rate used when the events manifest records none.
        anchor_stride: Threshold on the static pairs of every n-th anchor (1 = all pairs).
        dynamic_anchor_stride: Dynamic episodes' pairs (figures and tables only) of every n-th anchor;
            dynamic episodes outnumber static ones 4:1 in the paper's protocol, so this bounds the cost.
        batch_size: Pairs per decoder forward pass.
        hist_bins: Histogram bins of the score-distribution figures.
        threads: torch CPU threads.
        featdist: The training-free estimator calibrated beside the decoder.
        overwrite: Replace an existing ``output_dir``.
    """

    decoder_dir: str = "runs/sim/decoder"
    events_dir: str = ""
    output_dir: str = "runs/sim/calibration"
    thresholds: str = "runs/sim/thresholds.json"
    RENAMED_KEYS: ClassVar[dict[str, str]] = {"thresholds_path": "thresholds"}
    percentile: float = 90.0
    consecutive: int = 2
    held_out_only: bool = True
    estimator_every: int = 2
    fps: float = 30.0
    anchor_stride: int = 1
    dynamic_anchor_stride: int = 3
    batch_size: int = 512
    hist_bins: int = 40
    threads: int = 2
    featdist: FeatDistOptions = field(default_factory=FeatDistOptions)
    overwrite: bool = False


@dataclass
class SimulatedEpisode:
    """What the simulated runtime did on one episode (frames are 0-based indices)."""

    anchors: list[int] = field(default_factory=list)
    triggers: list[int] = field(default_factory=list)
    evaluations: int = 0


# ------------------------------------------------------------------------------------ pure logic
def percentile_threshold(scores: np.ndarray, percentile: float = 90.0) -> float:
    """The ``percentile``-th percentile of ``scores`` (numpy ``linear`` interpolation).

    Raises:
        CalibrationError: no scores, or a percentile outside [0, 100].
    """
    scores = np.asarray(scores, dtype=np.float64).ravel()
    if not 0.0 <= percentile <= 100.0:
        raise CalibrationError(f"percentile = {percentile}: expected 0..100")
    if len(scores) == 0:
        raise CalibrationError("no static scores to take a percentile of")
    return float(np.percentile(scores, percentile, method=PERCENTILE_METHOD))


def static_episodes_for(episodes: list[dict], task: str, held_out: set[int] | None) -> tuple[list[int], str, str | None]:
    """The static episodes a task's threshold is computed on.

    Returns:
        ``(episode indices, source, warning)``: source ``validation`` (held-out episodes) or
        ``all_static`` (fallback, with a warning saying why).

    Raises:
        CalibrationError: the task has no static episode at all.
    """
    static = sorted(int(e["episode_index"]) for e in episodes if e["task"] == task and e["condition"] == "static")
    if not static:
        raise CalibrationError(
            f"task {task!r} has no static episodes in the event shards (episodes.parquet): its threshold is the "
            "percentile of the decoder's scores on static demonstrations; record static demonstrations of it "
            "and rebuild the events")
    if held_out is None:
        return static, "all_static", None
    val = [e for e in static if e in held_out]
    if val:
        return val, "validation", None
    return static, "all_static", (f"task {task!r}: no static episode was held out from decoder training; the "
                                  f"threshold uses all {len(static)} static episodes (training episodes included, "
                                  "so it is likely optimistic)")


def evaluation_offsets(chunk_size: int, delay_steps: int, estimator_every: int) -> list[int]:
    """Steps after an anchor at which the runtime's estimator scores when no event fires: from the
    chunk's arrival (d) every e steps, up to and including H, the tick the scheduled next inference
    starts (the runtime scores before it schedules within a tick, so a score there can still make
    that inference an event): d, d + e, ... <= H. With H = 50, d = 5, e = 2 the last one is 49."""
    if estimator_every < 1 or not 0 < delay_steps < chunk_size:
        raise CalibrationError(f"estimator_every={estimator_every}, H={chunk_size}, d={delay_steps}: "
                               "expected estimator_every >= 1 and 0 < d < H")
    return list(range(delay_steps, chunk_size + 1, estimator_every))


def simulate_episode(score_fn: Callable[[int, np.ndarray], np.ndarray], num_frames: int, threshold: float,
                     chunk_size: int, delay_steps: int, estimator_every: int = 2,
                     consecutive: int = 2) -> SimulatedEpisode:
    """Replays the event-triggered schedule on one episode with precomputed-frame scores.

    Args:
        score_fn: ``score_fn(anchor_frame, current_frames) -> scores`` (decoder scores).
        num_frames: Frames of the episode.
        threshold: The task's threshold.
        chunk_size: H.
        delay_steps: d.
        estimator_every: Steps between evaluations.
        consecutive: Exceedances needed to fire.

    Returns:
        The anchors (inference observations), the trigger frames and the number of evaluations.
    """
    from eventvla.events.openloop import RecordedEpisode
    from eventvla.runtime.clock import SimClock
    from eventvla.runtime.loop import ChunkResult, Runtime, run_episode
    from eventvla.runtime.schedulers import SchedulerConfig, build_scheduler

    evaluation_offsets(chunk_size, delay_steps, estimator_every)  # checks the parameters
    control_hz = 30.0  # any rate: only the ratio estimator_every matters here
    cfg = SchedulerConfig(name="event", horizon=chunk_size, delay_steps=delay_steps, consecutive=consecutive,
                          control_hz=control_hz, estimator_hz=control_hz / estimator_every)

    class FrameScores:  # the estimator over stored features: an observation is a frame index
        def encode(self, frame: int) -> int:
            return int(frame)

        def score(self, anchor: int, frame: int) -> float:
            return float(score_fn(anchor, np.asarray([frame]))[0])

    def no_chunk(request) -> ChunkResult:  # the actions do not matter here, the timing does
        return ChunkResult(actions=np.zeros((chunk_size, 1), np.float32))

    runtime = Runtime(build_scheduler(cfg, threshold), no_chunk, FrameScores(), SimClock(control_hz),
                      hold_fn=lambda frame: np.zeros(1, np.float32))
    ticks = run_episode(RecordedEpisode(list(range(num_frames))), runtime, max_steps=num_frames).records["ticks"]
    return SimulatedEpisode(anchors=[t["tick"] for t in ticks if t["started"] and t["tick"] < num_frames - 1],
                            triggers=[t["tick"] for t in ticks if t["started"] == "event"],
                            evaluations=sum(t["score"] is not None for t in ticks))


def perturbation_delays(sim: SimulatedEpisode, perturbations: list[int], num_frames: int) -> list[dict]:
    """Per perturbation frame p: frames to the first trigger >= p and to the first new anchor >= p,
    both before the next perturbation (None = none before it / the end); the closed-loop trials use
    the same rule (:func:`eventvla.runtime.trigger.detection_delays`)."""
    from eventvla.runtime.trigger import detection_delays

    return [{"perturbation_frame": row["perturbation"], "trigger_delay_frames": row["trigger_delay"],
             "reanchor_delay_frames": row["reanchor_delay"]}
            for row in detection_delays(sim.triggers, perturbations, num_frames, reanchors=sim.anchors)]


# ------------------------------------------------------------------------------------ stage
def calibrate(cfg: CalibrateConfig) -> dict[str, Any]:
    """Writes ``thresholds.json`` and the calibration report; returns the thresholds document.

    Raises:
        CalibrationError: a task without static episodes, a decoder without a split, bad settings.
    """

    import torch

    from eventvla import stage
    from eventvla.config import save_resolved, to_dict
    from eventvla.events.decoder import load_decoder
    from eventvla.events.train import load_pairs, predict_pairs
    from eventvla.io import atomic_dir, atomic_write_json, is_done

    out = Path(cfg.output_dir)
    resumable = ("overwrite", "threads", "batch_size")
    fp = stage.fingerprint(cfg, resumable=resumable, inputs=("decoder_dir", "events_dir"),
                           outputs=("output_dir", "thresholds"))
    state = stage.answer(out, fp, overwrite=cfg.overwrite, error=CalibrationError,
                         legacy=stage.legacy_record(to_dict(cfg), resumable, CalibrateConfig.RENAMED_KEYS),
                         finished=is_done(out) and Path(cfg.thresholds).is_file(), atomic=True)
    if state == "done":
        return json.loads(Path(cfg.thresholds).read_text())
    if cfg.consecutive < 1:
        raise CalibrationError(f"consecutive = {cfg.consecutive}: expected >= 1")
    torch.set_num_threads(cfg.threads)
    model, dcfg, meta = load_decoder(cfg.decoder_dir)
    store, events_dir, fps, H, d = _open_events(cfg, meta)
    held_out = set(meta["split"]["val"]) if cfg.held_out_only and "split" in meta else None
    warnings: list[str] = []
    if cfg.held_out_only and held_out is None:
        warnings.append(f"{cfg.decoder_dir}: no train/validation split in the decoder metadata; using all episodes")

    def score(episodes: list[int], stride: int, desc: str) -> dict[str, np.ndarray]:
        pairs = load_pairs(store, episodes, stride)
        pairs["pred"] = predict_pairs(model, store, pairs["episode_index"], pairs["anchor_frame"],
                                      pairs["current_frame"], cfg.batch_size, desc=desc)
        return pairs

    _check_featdist_cameras(cfg, store, events_dir)  # a bad camera name fails before any work
    tasks = sorted({e["task"] for e in store.episodes})
    by_index = {int(e["episode_index"]): e for e in store.episodes}
    entries, distributions, sims, fd_entries, fd_sims = {}, {}, {}, {}, {}
    for task in tasks:
        static_eps, source, warning = static_episodes_for(store.episodes, task, held_out)
        if warning:
            warnings.append(warning)
            log.warning(warning)
        static = score(static_eps, cfg.anchor_stride, f"{task} static")
        threshold = percentile_threshold(static["pred"], cfg.percentile)
        dyn_eps = _dynamic_episodes(by_index, task, held_out, warnings)
        dynamic = score(dyn_eps, cfg.dynamic_anchor_stride, f"{task} dynamic")
        entries[task] = {"threshold": threshold, "n_static_pairs": int(len(static["pred"])),
                         "n_static_episodes": len(static_eps), "static_episodes": static_eps, "source": source,
                         "warning": warning,
                         "label_threshold": percentile_threshold(static["score"], cfg.percentile),
                         "anchor_stride": cfg.anchor_stride, "dynamic_episodes": dyn_eps,
                         # the decoder's held-out AUROC (train-decoder's metrics), beside featdist's
                         "auroc_event_vs_static": meta.get("metrics", {}).get("per_task", {}).get(task, {}).get(
                             "auroc_event_vs_static")}
        distributions[task] = {"static": static, "dynamic": dynamic}
        sims[task] = _simulate_task(model, store, static_eps, dyn_eps, by_index, threshold, H, d, fps, cfg)
        if cfg.featdist.enabled:
            fd_entries[task], fd_sims[task] = _calibrate_featdist(store, task, static, static_eps, dyn_eps, by_index,
                                                                  meta, held_out, H, d, fps, cfg)

    doc = _thresholds_doc(cfg, entries, warnings, sims, fd_entries, fd_sims, dcfg, meta, events_dir, H, d, fps)
    with atomic_dir(out, overwrite=True) as tmp:
        write_report(tmp, distributions, entries, sims, cfg.percentile, cfg.hist_bins, fd_entries, fd_sims)
        atomic_write_json(tmp / "trigger_simulation.json", sims)
        if fd_sims:
            atomic_write_json(tmp / "trigger_simulation_featdist.json", fd_sims)
        atomic_write_json(tmp / "thresholds.json", doc)
        save_resolved(cfg, tmp)
        stage.record(tmp, fp)
        atomic_write_json(tmp / "_SUCCESS", {"tasks": tasks})
    atomic_write_json(cfg.thresholds, doc)
    return doc


def _dynamic_episodes(by_index: dict[int, dict], task: str, held_out: set[int] | None, warnings: list[str]) -> list[int]:
    """The task's dynamic episodes the detections are read on (held out, where any are); warns when none
    has perturbation frames."""
    dyn_all = sorted(i for i, e in by_index.items() if e["task"] == task and e["condition"] == "dynamic")
    dyn_eps = [i for i in dyn_all if held_out is None or i in held_out] or dyn_all
    if dyn_eps and not any(list(by_index[i]["perturbation_frames"] or []) for i in dyn_eps):
        warnings.append(f"task {task!r}: its {len(dyn_eps)} dynamic episode(s) have no perturbation frames: "
                        "detections and trigger delays are absent (null); give the frames with "
                        "`eventvla tag-episodes DATASET perturbations={EPISODE:[FRAMES]}` and rebuild the events")
    return dyn_eps


def _open_events(cfg: CalibrateConfig, meta: dict):
    """The decoder's event pairs (``events_dir``, else the decoder's own): the store, its folder, fps and
    the H and d it was built with (build-events records them; thresholds.json carries them on to export)."""
    from eventvla.events.shards import EventStore

    events_dir = cfg.events_dir or meta.get("events_dir", "")
    if not events_dir:
        raise CalibrationError(f"{cfg.decoder_dir}: no events_dir in its metadata; set events_dir=")
    store = EventStore(events_dir)
    fps = float(store.manifest.get("fps", cfg.fps))
    H, d = int(store.manifest.get("chunk_size") or 0), int(store.manifest.get("delay_steps") or 0)
    if H <= 0 or d <= 0:
        raise CalibrationError(f"{events_dir}/manifest.json: fields 'chunk_size' and 'delay_steps' missing; "
                               "rebuild the events with `eventvla build-events`")
    return store, events_dir, fps, H, d


def _check_featdist_cameras(cfg: CalibrateConfig, store, events_dir: str) -> None:
    if not (cfg.featdist.enabled and cfg.featdist.cameras):
        return
    from eventvla.events.featdist import camera_subsets, choose_cameras

    try:
        choose_cameras({}, list(cfg.featdist.cameras), camera_subsets(store.cameras))
    except ValueError as err:
        raise CalibrationError(f"{err} (cameras of {events_dir}: {list(store.cameras)})") from err


def _thresholds_doc(cfg: CalibrateConfig, entries: dict, warnings: list[str], sims: dict, fd_entries: dict,
                    fd_sims: dict, dcfg, meta: dict, events_dir: str, H: int, d: int, fps: float) -> dict[str, Any]:
    """``thresholds.json``: the per-task thresholds with what they were calibrated with, and provenance."""
    import datetime

    from eventvla.events.decoder import WEIGHTS_FILE
    from eventvla.provenance import git_commit, sha256_file, versions

    decoder_dir = Path(cfg.decoder_dir)
    return {"percentile": cfg.percentile, "percentile_method": PERCENTILE_METHOD, "consecutive": cfg.consecutive,
            "score_units": "Algorithm 1 event score (prefix MSE, policy-normalised action space)",
            "estimator_every_steps": cfg.estimator_every, "chunk_size": H, "delay_steps": d, "fps": fps,
            "tasks": entries, "warnings": warnings,
            "trigger_simulation": {t: s["summary"] for t, s in sims.items()},
            "featdist": None if not cfg.featdist.enabled else {
                "score": "RMS feature difference (anchor vs current) over the task's cameras (eventvla.events.featdist)",
                "selection": "cameras by AUROC on the decoder's training episodes; held-out AUROC on its validation "
                             f"episodes; threshold the P{cfg.percentile:g} of static held-out scores",
                "tasks": fd_entries, "trigger_simulation": {t: s["summary"] for t, s in fd_sims.items()}},
            "decoder": {"dir": str(decoder_dir.resolve()), "weights_sha256": sha256_file(decoder_dir / WEIGHTS_FILE),
                        "steps": meta.get("steps"), "score_scale": dcfg.score_scale},
            "events": {"dir": str(Path(events_dir).resolve()),
                       "manifest_sha256": sha256_file(Path(events_dir) / "manifest.json")},
            "created_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "versions": versions(), "git": git_commit()}


def _calibrate_featdist(store, task: str, static: dict[str, np.ndarray], static_eps: list[int], dyn_eps: list[int],
                        by_index: dict[int, dict],
                        meta: dict, held_out: set[int] | None, H: int, d: int, fps: float,
                        cfg: CalibrateConfig) -> tuple[dict[str, Any], dict[str, Any]]:
    """One task's feature-distance estimator: cameras chosen by AUROC on the decoder's training
    episodes (all episodes without a split), the threshold as the percentile of static held-out scores
    (the decoder's static pairs ``static``, index columns as loaded for its threshold), the held-out AUROC of
    every camera subset, the trigger simulation."""
    from eventvla.events.featdist import (
        FeatureDistance,
        camera_subsets,
        choose_cameras,
        pair_camera_ms,
        scores_from_ms,
        subset_aurocs,
    )
    from eventvla.events.train import event_pair_mask, load_pairs

    delay_frames = int(meta.get("reaction_delay_frames", 0))
    subsets = camera_subsets(store.cameras)
    mine = sorted(i for i, e in by_index.items() if e["task"] == task)
    train_eps = [i for i in mine if held_out is None or i not in held_out]
    val_eps = [i for i in mine if held_out is None or i in held_out]

    def aurocs(episodes: list[int]) -> dict[str, float]:
        pairs = load_pairs(store, episodes, cfg.dynamic_anchor_stride,
                           columns=("episode_index", "anchor_frame", "current_frame", "condition"))
        positives = event_pair_mask(pairs, store.episodes, delay_frames)
        return subset_aurocs(pair_camera_ms(store, pairs), positives, pairs["condition"] == "static", subsets)

    selection = aurocs(train_eps)
    try:
        chosen = choose_cameras(selection, list(cfg.featdist.cameras), subsets)
    except ValueError as err:
        raise CalibrationError(str(err)) from err
    cams = subsets[chosen]
    heldout = aurocs(val_eps) if held_out is not None else selection
    threshold = percentile_threshold(scores_from_ms(pair_camera_ms(store, static), cams), cfg.percentile)
    sim = _simulate_task(FeatureDistance(len(store.cameras), cams), store, static_eps, dyn_eps, by_index, threshold,
                         H, d, fps, cfg)
    entry = {"threshold": threshold, "cameras": [store.cameras[i] for i in cams], "camera_indices": cams,
             "subset": chosen, "selection_auroc": selection, "selection_episodes": len(train_eps),
             "heldout_auroc": heldout, "auroc_event_vs_static": heldout[chosen], "heldout_episodes": len(val_eps),
             "n_static_pairs": int(len(static["anchor_frame"])), "fixed": bool(cfg.featdist.cameras)}
    return entry, sim


def _simulate_task(model, store, static_eps: list[int], dyn_eps: list[int], by_index: dict[int, dict],
                   threshold: float, H: int, d: int, fps: float, cfg: CalibrateConfig) -> dict[str, Any]:
    """Runs :func:`simulate_episode` on a task's held-out episodes and summarises it."""
    import torch

    from eventvla.events.train import gather_features

    def run(ep: int) -> SimulatedEpisode:
        n = int(by_index[ep]["num_frames"])

        def score_fn(anchor: int, frames: np.ndarray) -> np.ndarray:
            eps = np.full(len(frames), ep)
            with torch.no_grad():
                return model(gather_features(store, eps, np.full(len(frames), anchor)),
                             gather_features(store, eps, frames)).numpy()

        return simulate_episode(score_fn, n, threshold, H, d, cfg.estimator_every, cfg.consecutive)

    episodes, static_triggers, static_minutes, delays = [], 0, 0.0, []
    for ep in [*static_eps, *dyn_eps]:
        info, sim = by_index[ep], run(ep)
        minutes = info["num_frames"] / fps / 60.0
        row = {"episode_index": ep, "condition": info["condition"], "num_frames": int(info["num_frames"]),
               "anchors": sim.anchors, "triggers": sim.triggers, "evaluations": sim.evaluations,
               "triggers_per_minute": len(sim.triggers) / minutes}
        if info["condition"] == "static":
            static_triggers += len(sim.triggers)
            static_minutes += minutes
        else:
            row["perturbations"] = perturbation_delays(sim, list(info["perturbation_frames"] or []),
                                                       int(info["num_frames"]))
            delays += row["perturbations"]
        episodes.append(row)
    trig = [x["trigger_delay_frames"] for x in delays if x["trigger_delay_frames"] is not None]
    re = [x["reanchor_delay_frames"] for x in delays if x["reanchor_delay_frames"] is not None]
    summary = {
        "static_episodes": len(static_eps), "static_minutes": static_minutes,
        "false_triggers": static_triggers,
        "false_triggers_per_minute": static_triggers / static_minutes if static_minutes else None,
        "dynamic_episodes": len(dyn_eps), "perturbations": len(delays), "detected": len(trig),
        "detection_rate": len(trig) / len(delays) if delays else None,
        "trigger_delay_s_median": float(np.median(trig)) / fps if trig else None,
        "trigger_delay_s_mean": float(np.mean(trig)) / fps if trig else None,
        "reanchor_delay_s_median": float(np.median(re)) / fps if re else None,
        "reanchor_delay_s_mean": float(np.mean(re)) / fps if re else None,
    }
    return {"summary": summary, "episodes": episodes}


# ------------------------------------------------------------------------------------ report
SUMMARY_QUANTILES = (10, 50, 90, 99)


def summary_rows(distributions: dict[str, dict[str, dict[str, np.ndarray]]], entries: dict[str, dict]) -> list[dict]:
    """One row per (task, condition, score kind): counts, quantiles, mean, fraction above the threshold."""
    rows = []
    for task, by_cond in distributions.items():
        for cond, pairs in by_cond.items():
            for kind, column, thr in (("decoder", "pred", entries[task]["threshold"]),
                                      ("label", "score", entries[task]["label_threshold"])):
                x = np.asarray(pairs[column], dtype=np.float64)
                row = {"task": task, "condition": cond, "score": kind, "n_pairs": len(x),
                       "n_episodes": len(set(pairs["episode_index"].tolist())), "threshold": thr}
                for q in SUMMARY_QUANTILES:
                    row[f"p{q}"] = float(np.percentile(x, q)) if len(x) else float("nan")
                row["mean"] = float(x.mean()) if len(x) else float("nan")
                row["frac_above_threshold"] = float((x > thr).mean()) if len(x) else float("nan")
                rows.append(row)
    return rows


def write_report(out_dir: Path, distributions: dict, entries: dict, sims: dict, percentile: float,
                 bins: int, fd_entries: dict | None = None, fd_sims: dict | None = None) -> None:
    """Fig. 3-style PNGs (one per task), ``score_summary.{csv,md}`` and ``score_histogram.csv``."""
    import csv

    from eventvla.io import atomic_write_text
    from eventvla.plots import pyplot, save_png

    rows = summary_rows(distributions, entries)
    with open(out_dir / "score_summary.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    hist_rows = []
    for task, by_cond in distributions.items():
        fig, axes = pyplot().subplots(1, 2, figsize=(10, 3.6))
        for ax, (kind, column, thr) in zip(axes, (("decoder score", "pred", entries[task]["threshold"]),
                                                  ("Algorithm 1 label", "score", entries[task]["label_threshold"])),
                                           strict=True):
            # Scores span decades, so the histogram is over log10(score).
            logs = {c: np.log10(np.clip(np.asarray(p[column], dtype=np.float64), 1e-12, None))
                    for c, p in by_cond.items() if len(p[column])}
            if not logs:
                continue
            edges = np.histogram_bin_edges(np.concatenate(list(logs.values())), bins=bins)
            for cond, x in logs.items():
                counts, _ = np.histogram(x, bins=edges)
                ax.hist(x, bins=edges, density=True, alpha=0.55, label=f"{cond} ({len(x)} pairs)")
                hist_rows += [{"task": task, "score": column, "condition": cond, "log10_lo": float(lo),
                               "log10_hi": float(hi), "count": int(c)}
                              for lo, hi, c in zip(edges[:-1], edges[1:], counts, strict=True)]
            ax.axvline(np.log10(max(thr, 1e-12)), color="k", linestyle="--", label=f"P{percentile:g} static")
            ax.set_xlabel(f"log10 {kind}")
            ax.set_ylabel("density")
            ax.legend(fontsize=8)
        fig.suptitle(f"{task}: event scores, static vs dynamic (held-out episodes)")
        fig.tight_layout()
        save_png(fig, out_dir / f"scores_{task}.png", tight=False)
    with open(out_dir / "score_histogram.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["task", "score", "condition", "log10_lo", "log10_hi", "count"])
        writer.writeheader()
        writer.writerows(hist_rows)
    atomic_write_text(out_dir / "score_summary.md", _markdown(rows, entries, sims, percentile, fd_entries or {},
                                                            fd_sims or {}))


def _markdown(rows: list[dict], entries: dict, sims: dict, percentile: float, fd_entries: dict,
              fd_sims: dict) -> str:
    def fmt(v) -> str:
        return f"{v:.4g}" if isinstance(v, float) else ("-" if v is None else str(v))

    lines = [f"# Event-score calibration (P{percentile:g} of static held-out scores)", "",
             "| task | threshold | static pairs | static episodes | source |", "|---|---|---|---|---|"]
    lines += [f"| {t} | {fmt(e['threshold'])} | {e['n_static_pairs']} | {e['n_static_episodes']} | {e['source']} |"
              for t, e in entries.items()]
    cols = ["task", "condition", "score", "n_pairs", "n_episodes", *[f"p{q}" for q in SUMMARY_QUANTILES], "mean",
            "frac_above_threshold"]
    lines += ["", "## Score distributions", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r[c]) for c in cols) + " |" for r in rows]
    keys = ["false_triggers_per_minute", "false_triggers", "static_minutes", "perturbations", "detected",
            "detection_rate", "trigger_delay_s_median", "reanchor_delay_s_median"]
    lines += ["", "## Two-consecutive rule, simulated runtime (held-out episodes)", "",
              "| task | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
    lines += [f"| {t} | " + " | ".join(fmt(s["summary"][k]) for k in keys) + " |" for t, s in sims.items()]
    if fd_entries:
        lines += ["", "## Training-free feature distance (event_featdist) beside the decoder", "",
                  "| task | estimator | cameras | threshold | held-out AUROC | " + " | ".join(keys) + " |",
                  "|---|---|---|---|---|" + "---|" * len(keys)]
        for t, e in entries.items():
            auroc = e.get("auroc_event_vs_static")
            lines.append(f"| {t} | decoder | all | {fmt(e['threshold'])} | {fmt(auroc)} | "
                         + " | ".join(fmt(sims[t]["summary"][k]) for k in keys) + " |")
            if t in fd_entries:
                f = fd_entries[t]
                lines.append(f"| {t} | featdist | {f['subset']} | {fmt(f['threshold'])} | "
                             f"{fmt(f['auroc_event_vs_static'])} | "
                             + " | ".join(fmt(fd_sims[t]["summary"][k]) for k in keys) + " |")
        lines += ["", "Held-out AUROC of every camera subset (selection on the decoder's training episodes):", ""]
        lines += [f"- {t}: " + ", ".join(f"{k} {fmt(v)} (selection {fmt(f['selection_auroc'][k])})"
                                         for k, v in f["heldout_auroc"].items()) for t, f in fd_entries.items()]
    return "\n".join(lines) + "\n"
