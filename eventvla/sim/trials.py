"""Closed-loop trials as resumable jobs: the part ``eventvla replay`` and ``eventvla benchmark`` share.

A job is one (method, setting, trial); its record (``eventvla.sim.closed_loop.Replayer.run_trial``)
is written atomically to ``<output_dir>/trials/<method>/<setting>/trial_<i>.json`` with the
fingerprint of the settings that fix it (bundle files, policy, seed, time limit, delay, render
size, chunk source). A rerun skips the jobs whose file exists and refuses a folder made with other
settings. Missing jobs run in this process or in spawned worker processes (one bundle and policy
load each); the records are a pure function of the job and the settings, so the summaries are the
same whatever the machine or worker count.

Usage:
    jobs = [TrialJob("event", "dynamic_obstacle", i) for i in range(5)]
    records = run_jobs(cfg, Path(cfg.output_dir), jobs, workers=2)   # cfg: a TrialSettings
    success_summary(records)["full"]["rate"]
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from eventvla.io import rounded
from eventvla.sim.closed_loop import Replayer, ReplayError, VideoOptions
from eventvla.sim.methods import SETTINGS, STAGES

__all__ = ["ReplayError", "TrialJob", "TrialSettings", "VideoOptions", "fingerprint", "pending", "run_jobs",
           "success_summary", "trial_path", "write_summary"]

RESULTS_FORMAT = "eventvla.benchmark/1"


@dataclass(frozen=True)
class TrialSettings:
    """What fixes a closed-loop trial besides its (method, setting, trial): the keys ``eventvla replay``
    and ``eventvla benchmark`` share (their configs extend this schema).

    Attributes:
        run_dir: Pipeline run folder; ``bundle_dir``, ``policy_dir`` and ``output_dir`` default into it.
        bundle_dir: Deployment bundle folder (``eventvla export``).
        policy_dir: Fine-tuned policy checkpoint (``eventvla finetune`` output).
        chunk_source: ``policy`` (the fine-tuned policy) or ``expert`` (the scripted teleoperator
            plans each chunk from the scene at the request; isolates the scheduler from the policy;
            ``eventvla.sim.expert``).
        seed: First trial seed; trial i uses world and flow-noise seed ``seed + i`` (the same seeds
            give every method the same layouts). The default 1000 is held out from the recorder's
            demonstration seeds (0 up) and the base corpus' (100000 up).
        time_limit_s: Episode time limit (sim seconds); the world also stops after success.
        delay_steps: Simulated inference delay d in control steps for every method; None = each
            method's own (the bundle's d; RTC's preset 8).
        device: Policy device (``cpu``, ``cuda``, ``auto``).
        threads: torch CPU threads per process (1 keeps results independent of the machine).
        render_size: Size (px) the world renders at, as when the training logs were recorded; each
            image then goes through the recorder's JPEG and the importer's decode and resize, so the
            policy sees what it was trained on. 0 = render at the bundle's size, no JPEG.
        noise_scale: Scale of the policy's flow noise (``PolicyHandle.noise_scale``): 1 = pi05's standard
            normal sampling; 0 = the deterministic flow from zero noise (measured in the README).
        video: The optional mp4s (the first ``video.trials`` trials of each cell).
        overwrite: Recompute trials that already have a JSON (else they are skipped: resume).
    """

    run_dir: str = "runs/sim"
    bundle_dir: str = "${run_dir}/bundle"
    policy_dir: str = "${run_dir}/finetune/final"
    chunk_source: str = "policy"
    seed: int = 1000
    time_limit_s: float = 12.0
    delay_steps: int | None = None
    device: str = "cpu"
    threads: int = 1
    render_size: int = 128
    noise_scale: float = 1.0
    video: VideoOptions = dataclasses.field(default_factory=VideoOptions)
    overwrite: bool = False


@dataclass(frozen=True)
class TrialJob:
    method: str
    setting: str
    trial: int


def trial_path(root: Path | str, method: str, setting: str, trial: int, ext: str = "json") -> Path:
    """``<root>/<method>/<setting>/trial_<trial:04d>.<ext>``."""
    return Path(root) / method / setting / f"trial_{trial:04d}.{ext}"


def bundle_meta(cfg: TrialSettings) -> dict:
    """The bundle's ``bundle.json`` (no model load)."""
    meta_path = Path(cfg.bundle_dir) / "bundle.json"
    try:
        return json.loads(meta_path.read_text())
    except (OSError, ValueError) as err:
        raise ReplayError(f"{meta_path}: cannot read the bundle ({err}); write one with `eventvla export`") from err


def fingerprint(cfg: TrialSettings) -> str:
    """What fixes a trial besides its (method, setting, trial): the bundle's files, the policy, the seed,
    the time limit, the delay, the render size and the noise scale (read from bundle.json, no model load)."""
    doc = {"bundle": bundle_meta(cfg).get("files_sha256"), "policy": str(Path(cfg.policy_dir).resolve()),
           "seed": cfg.seed, "time_limit_s": float(cfg.time_limit_s), "delay_steps": cfg.delay_steps,
           "render_size": cfg.render_size}
    if cfg.chunk_source != "policy":  # (absent for the policy: folders written before the key still resume)
        doc["chunk_source"] = cfg.chunk_source
    if cfg.noise_scale != 1.0:
        doc["noise_scale"] = float(cfg.noise_scale)
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]


def _check_thresholds(cfg: TrialSettings, jobs: list[TrialJob]) -> None:
    """The event method needs each setting's task calibrated in the bundle: fail before any worker starts."""
    tasks = bundle_meta(cfg).get("thresholds", {}).get("tasks", {})
    missing = sorted({SETTINGS[j.setting][0] for j in jobs if j.method == "event"} - set(tasks))
    if missing:
        raise ReplayError(f"{Path(cfg.bundle_dir) / 'bundle.json'}: no event threshold for task(s) {missing} "
                          f"(calibrated: {sorted(tasks)}); calibrate them or drop method 'event' for those settings")


def pending(cfg: TrialSettings, out_dir: Path, jobs: list[TrialJob], digest: str) -> list[TrialJob]:
    """The jobs without a trial file (all with ``overwrite``); a file of other settings is an error."""
    todo = []
    for job in jobs:
        path = trial_path(out_dir / "trials", job.method, job.setting, job.trial)
        if cfg.overwrite or not path.is_file():
            todo.append(job)
            continue
        try:
            found = json.loads(path.read_text()).get("fingerprint")
        except ValueError:
            todo.append(job)  # a torn file cannot exist (atomic writes), but a hand-edited one can
            continue
        if found != digest:
            raise ReplayError(f"{path}: made with other parameters (bundle, policy, chunk_source, seed, time_limit_s, "
                              f"delay_steps, render_size or noise_scale; fingerprint {found} != {digest}); use another output_dir "
                              "or overwrite=true")
    return todo


_WORKER: dict[str, Any] = {}


def _init_worker(cfg: TrialSettings) -> None:
    _WORKER["replayer"] = Replayer(cfg.bundle_dir, cfg.policy_dir, device=cfg.device, threads=cfg.threads,
                                   render_size=cfg.render_size, chunk_source=cfg.chunk_source,
                                   noise_scale=cfg.noise_scale)


def _run_one(cfg: TrialSettings, out_dir: Path, job: TrialJob, digest: str) -> Path:
    """Runs one trial in this process (its Replayer loaded once) and writes its JSON atomically."""
    from eventvla.io import atomic_write_text

    video = None
    if cfg.video.enabled and job.trial < cfg.video.trials:
        video = trial_path(out_dir / "videos", job.method, job.setting, job.trial, "mp4")
    record = _WORKER["replayer"].run_trial(job.method, job.setting, job.trial, seed=cfg.seed,
                                           time_limit_s=cfg.time_limit_s, delay_steps=cfg.delay_steps,
                                           video=cfg.video, video_path=video)
    record["fingerprint"] = digest
    path = trial_path(out_dir / "trials", job.method, job.setting, job.trial)
    return atomic_write_text(path, json.dumps(record, sort_keys=True) + "\n")


def run_jobs(cfg: TrialSettings, out_dir: Path, jobs: list[TrialJob], workers: int = 1) -> list[dict]:
    """Runs the jobs without a trial file (in ``workers`` spawned processes), then loads all records.

    Raises:
        ReplayError: an unreadable bundle, an uncalibrated task for ``event``, or a trial file made
            with other settings.
    """
    from tqdm import tqdm

    digest = fingerprint(cfg)
    _check_thresholds(cfg, jobs)
    todo = pending(cfg, out_dir, jobs, digest)
    if todo and (workers <= 1 or len(todo) == 1):
        _init_worker(cfg)
        for job in tqdm(todo, desc="trials", unit="trial"):
            _run_one(cfg, out_dir, job, digest)
    elif todo:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # spawn: forked torch/MuJoCo-EGL state is not safe to share
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=ctx, initializer=_init_worker,
                                 initargs=(cfg,)) as pool:
            futures = {pool.submit(_run_one, cfg, out_dir, job, digest): job for job in todo}
            for fut in tqdm(as_completed(futures), total=len(futures), desc="trials", unit="trial"):
                job = futures[fut]
                try:
                    fut.result()
                except Exception as err:
                    raise RuntimeError(f"trial {job.method}/{job.setting}/{job.trial} failed: {err}") from err
    return [json.loads(trial_path(out_dir / "trials", j.method, j.setting, j.trial).read_text()) for j in jobs]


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


def write_summary(cfg: Any, out_dir: Path, summary: dict) -> None:
    """Writes ``summary.json``, the resolved config and the completion marker."""
    from eventvla.config import save_resolved
    from eventvla.io import atomic_write_json, mark_done

    atomic_write_json(out_dir / "summary.json", summary)
    save_resolved(cfg, out_dir)
    mark_done(out_dir, {"format": RESULTS_FORMAT})
