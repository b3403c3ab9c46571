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

from eventvla.errors import EXIT_USAGE
from eventvla.io import rounded
from eventvla.runtime.latency import LatencyConfig
from eventvla.sim.closed_loop import Replayer, ReplayError, VideoOptions
from eventvla.sim.methods import METHOD_TRIGGERS, SETTINGS, STAGES

__all__ = ["ReplayError", "TrialJob", "TrialSettings", "VideoOptions", "detection_summary", "fingerprint", "pending",
           "run_jobs", "success_summary", "trial_detection", "trial_path", "write_summary"]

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
            normal sampling; 0 = the deterministic flow from zero noise (measured in docs/results.md).
        video: The optional mp4s (the first ``video.trials`` trials of each cell).
        latency: The simulated inference latency (``eventvla.runtime.latency``): ``fixed`` (exactly d,
            the default), ``jitter``, ``spikes`` or ``trace``; each trial draws its delays with its own seed
            and records them.
        estimator_latency: The estimator's compute time per evaluation (the same models; planned 1 tick,
            i.e. done within the tick it runs in): an evaluation that outlasts its 15 Hz slot skips the
            next (``accounting.estimator_slot_misses``); the draws are recorded per trial.
        batch_trials: Trials of one (method, setting) run in lockstep in one process, their policy
            requests and estimator scores batched (``Replayer.run_trials``); 1 = one trial at a time.
            A trial's record does not depend on it beyond float rounding.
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
    latency: LatencyConfig = dataclasses.field(default_factory=LatencyConfig)
    estimator_latency: LatencyConfig = dataclasses.field(default_factory=LatencyConfig)
    batch_trials: int = 20
    overwrite: bool = False


@dataclass(frozen=True)
class TrialJob:
    method: str
    setting: str
    trial: int


def trial_path(root: Path | str, method: str, setting: str, trial: int, ext: str = "json") -> Path:
    """``<root>/<method>/<setting>/trial_<trial:04d>.<ext>``."""
    return Path(root) / method / setting / f"trial_{trial:04d}.{ext}"


def trial_records(bench_dir: Path | str, method: str, setting: str) -> list[dict]:
    """The trial records a benchmark wrote for one cell (``<bench_dir>/trials/<method>/<setting>/``), in order.

    Raises:
        FileNotFoundError: none there (the message names the folder and the methods that did run).
    """
    trials = Path(bench_dir) / "trials"
    files = sorted((trials / method / setting).glob("trial_*.json"))
    if not files:
        raise FileNotFoundError(f"{trials / method / setting}: no trial_*.json (methods run there: "
                                f"{sorted(p.name for p in trials.glob('*'))})")
    return [json.loads(f.read_text()) for f in files]


def bundle_meta(cfg: TrialSettings) -> dict:
    """The bundle's ``bundle.json`` (no model load)."""
    meta_path = Path(cfg.bundle_dir) / "bundle.json"
    try:
        return json.loads(meta_path.read_text())
    except (OSError, ValueError) as err:
        raise ReplayError(f"{meta_path}: cannot read the bundle ({err}); write one with `eventvla export`") from err


def fingerprint(cfg: TrialSettings, legacy: bool = False) -> str:
    """What fixes a trial besides its (method, setting, trial): the bundle's files, the policy (by what its
    folder holds, :func:`eventvla.stage.identify`), the seed, the time limit, the delay, the render size
    and the noise scale (read from bundle.json, no model load). ``legacy``: the digest of trials written
    before the policy was identified by content (by its resolved path), which still resume."""
    from eventvla.stage import identify

    policy = str(Path(cfg.policy_dir).resolve()) if legacy else identify(cfg.policy_dir)
    doc = {"bundle": bundle_meta(cfg).get("files_sha256"), "policy": policy,
           "seed": cfg.seed, "time_limit_s": float(cfg.time_limit_s), "delay_steps": cfg.delay_steps,
           "render_size": cfg.render_size}
    if cfg.chunk_source != "policy":  # (absent for the policy: folders written before the key still resume)
        doc["chunk_source"] = cfg.chunk_source
    if cfg.noise_scale != 1.0:
        doc["noise_scale"] = float(cfg.noise_scale)
    if not cfg.latency.is_fixed:  # (absent for the fixed latency: folders written before the key still resume)
        doc["latency"] = dataclasses.asdict(cfg.latency)
    if not cfg.estimator_latency.is_fixed:
        doc["estimator_latency"] = dataclasses.asdict(cfg.estimator_latency)
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]


def _check_thresholds(cfg: TrialSettings, jobs: list[TrialJob]) -> None:
    """The event methods need each setting's task calibrated in the bundle (the decoder's thresholds for
    ``event``, the feature distance's for ``event_featdist``): fail before any worker starts."""
    meta = bundle_meta(cfg)
    calibrated = {"decoder": meta.get("thresholds", {}).get("tasks", {}),
                  "featdist": (meta.get("featdist") or {}).get("tasks", {})}
    for method, trigger in METHOD_TRIGGERS.items():
        tasks = calibrated[trigger]
        missing = sorted({SETTINGS[j.setting][0] for j in jobs if j.method == method} - set(tasks))
        if missing:
            raise ReplayError(f"{Path(cfg.bundle_dir) / 'bundle.json'}: no {trigger} threshold for task(s) {missing} "
                              f"(calibrated: {sorted(tasks)}); calibrate them (featdist.enabled=true for "
                              f"event_featdist) and export again, or drop method '{method}' for those settings")


def pending(cfg: TrialSettings, out_dir: Path, jobs: list[TrialJob], digest: str) -> list[TrialJob]:
    """The jobs without a trial file (all with ``overwrite``); a file of other settings is an error."""
    todo, legacy_digest = [], fingerprint(cfg, legacy=True)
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
        if found != digest and found != legacy_digest:
            raise ReplayError(f"{path}: made with other parameters (bundle, policy, chunk_source, seed, time_limit_s, "
                              f"delay_steps, render_size, noise_scale or latency; fingerprint {found} != {digest}); "
                              "pass overwrite=true to run them again there, or choose another output_dir",
                              exit_code=EXIT_USAGE)
    return todo


_WORKER: dict[str, Any] = {}


def _init_worker(cfg: TrialSettings) -> None:
    _WORKER["replayer"] = Replayer(cfg.bundle_dir, cfg.policy_dir, device=cfg.device, threads=cfg.threads,
                                   render_size=cfg.render_size, chunk_source=cfg.chunk_source,
                                   noise_scale=cfg.noise_scale)


def _run_group(cfg: TrialSettings, out_dir: Path, jobs: list[TrialJob], digest: str) -> list[Path]:
    """Runs trials of one (method, setting) in lockstep in this process (its Replayer loaded once) and
    writes each trial's JSON atomically."""
    from eventvla.io import atomic_write_text

    method, setting = jobs[0].method, jobs[0].setting
    videos = [trial_path(out_dir / "videos", j.method, j.setting, j.trial, "mp4")
              if cfg.video.enabled and j.trial < cfg.video.trials else None for j in jobs]
    records = _WORKER["replayer"].run_trials(method, setting, [j.trial for j in jobs], seed=cfg.seed,
                                             time_limit_s=cfg.time_limit_s, delay_steps=cfg.delay_steps,
                                             video=cfg.video, video_paths=videos, latency=cfg.latency,
                                             estimator_latency=cfg.estimator_latency)
    paths = []
    for job, record in zip(jobs, records, strict=True):
        record["fingerprint"] = digest
        path = trial_path(out_dir / "trials", job.method, job.setting, job.trial)
        paths.append(atomic_write_text(path, json.dumps(record, sort_keys=True) + "\n"))
    return paths


def lockstep_groups(jobs: list[TrialJob], size: int) -> list[list[TrialJob]]:
    """The jobs cut into groups of at most ``size`` trials of the same (method, setting), in job order."""
    if size < 1:
        raise ValueError(f"config key 'batch_trials': {size}, expected >= 1")
    cells: dict[tuple[str, str], list[TrialJob]] = {}
    for job in jobs:
        cells.setdefault((job.method, job.setting), []).append(job)
    return [cell[i:i + size] for cell in cells.values() for i in range(0, len(cell), size)]


def run_jobs(cfg: TrialSettings, out_dir: Path, jobs: list[TrialJob], workers: int = 1) -> list[dict]:
    """Runs the jobs without a trial file (in ``workers`` spawned processes, ``batch_trials`` of a cell in
    lockstep), then loads all records.

    Raises:
        ReplayError: an unreadable bundle, an uncalibrated task for an event method, or a trial file
            made with other settings.
    """
    from tqdm import tqdm

    digest = fingerprint(cfg)
    _check_thresholds(cfg, jobs)
    todo = pending(cfg, out_dir, jobs, digest)
    groups = lockstep_groups(todo, cfg.batch_trials)
    if groups and (workers <= 1 or len(groups) == 1):
        _init_worker(cfg)
        try:
            with tqdm(total=len(todo), desc="trials", unit="trial") as bar:
                for group in groups:
                    _run_group(cfg, out_dir, group, digest)
                    bar.update(len(group))
        finally:
            _WORKER.pop("replayer").close()
    elif groups:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # spawn: forked torch/MuJoCo-EGL state is not safe to share
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(workers, len(groups)), mp_context=ctx, initializer=_init_worker,
                                 initargs=(cfg,)) as pool, tqdm(total=len(todo), desc="trials", unit="trial") as bar:
            futures = {pool.submit(_run_group, cfg, out_dir, group, digest): group for group in groups}
            for fut in as_completed(futures):
                group = futures[fut]
                try:
                    fut.result()
                except Exception as err:
                    first = group[0]
                    raise RuntimeError(f"trials {first.method}/{first.setting}/{[j.trial for j in group]} failed: "
                                       f"{err}") from err
                bar.update(len(group))
    return [json.loads(trial_path(out_dir / "trials", j.method, j.setting, j.trial).read_text()) for j in jobs]


def trial_detection(record: dict) -> dict[str, Any] | None:
    """What a trial's estimator did about the scene (None for a method without one).

    A perturbation at sim time t is seen first by the observation of tick round(t * control_hz);
    its detection delay is the ticks from there to the first ``event`` start before the next
    perturbation (:func:`eventvla.runtime.trigger.detection_delays`; None = missed). Events before
    the first perturbation (the whole trial in a static setting) are false triggers.
    """
    from eventvla.runtime.trigger import detection_delays, false_triggers

    if record.get("estimator") is None:
        return None
    hz = float(record["scheduler"]["control_hz"])
    started = record["ticks"]["started"]
    triggers = [i for i, cause in enumerate(started) if cause == "event"]
    perturbations = [int(round(p["t"] * hz)) for p in record["perturbations"]]
    end = len(started)
    rows = detection_delays(triggers, perturbations, end)
    false, static_ticks = false_triggers(triggers, perturbations, end)
    return {"perturbations": len(rows), "detected": sum(r["trigger_delay"] is not None for r in rows),
            "delays_s": [r["trigger_delay"] / hz for r in rows if r["trigger_delay"] is not None],
            "false_triggers": false, "static_s": static_ticks / hz, "events": len(triggers)}


def detection_summary(records: list[dict]) -> dict[str, Any] | None:
    """A cell's detection diagnostics: perturbations detected and missed (with the Wilson interval of
    the detection rate), the delay from a perturbation to its first trigger, and false triggers per
    static minute, in closed loop (:func:`trial_detection`); None for a method without an estimator."""
    from eventvla.stats import wilson_interval

    rows = [d for r in records if (d := trial_detection(r)) is not None]
    if not rows:
        return None
    n = sum(d["perturbations"] for d in rows)
    k = sum(d["detected"] for d in rows)
    delays = [x for d in rows for x in d["delays_s"]]
    false = sum(d["false_triggers"] for d in rows)
    minutes = sum(d["static_s"] for d in rows) / 60.0
    return {"perturbations": n, "detected": k, "missed": n - k, "detection_rate": k / n if n else None,
            "detection_ci95": wilson_interval(k, n) if n else None,
            "delay_s_median": float(np.median(delays)) if delays else None,
            "delay_s_mean": float(np.mean(delays)) if delays else None,
            "delay_s_p90": float(np.percentile(delays, 90)) if delays else None,
            "false_triggers": false, "static_minutes": minutes,
            "false_triggers_per_static_minute": false / minutes if minutes > 0 else None}


def success_summary(records: list[dict]) -> dict[str, Any]:
    """Stage-wise success counts, rates and Wilson 95 % intervals (``ci95``, fractions), mean
    accounting/smoothness numbers and the detection diagnostics (:func:`detection_summary`) of some trials."""
    from eventvla.stats import wilson_interval

    n = len(records)
    out: dict[str, Any] = {"trials": n}
    for stage in STAGES:
        k = sum(bool(r["stages"][stage]) for r in records)
        out[stage] = {"success": k, "rate": k / n if n else None, "ci95": wilson_interval(k, n)}

    def mean(values: list) -> float | None:
        values = [v for v in values if v is not None]
        return float(np.mean(values)) if values else None

    acc = [r["accounting"] for r in records]
    out["inferences"] = mean([a["inferences"] for a in acc])
    out["events"] = mean([a["causes"].get("event", 0) for a in acc])
    out["starved_ticks"] = mean([a["starved_ticks"] for a in acc])
    out["deadline_misses"] = mean([a["deadline_misses"] for a in acc])
    out["executed_per_chunk"] = mean([a["executed_per_chunk"]["mean"] for a in acc])
    out["stopped"] = sum(bool(a.get("stopped")) for a in acc)  # runtimes that stopped safely
    for key in ("mean_jerk", "max_jerk", "mean_jump", "max_jump"):
        out[key] = mean([r["smoothness"][key] for r in records])
    out["detection"] = detection_summary(records)
    return rounded(out)


def write_summary(cfg: Any, out_dir: Path, summary: dict) -> None:
    """Writes ``summary.json``, the resolved config and the completion marker."""
    from eventvla.config import save_resolved
    from eventvla.io import atomic_write_json, mark_done

    atomic_write_json(out_dir / "summary.json", summary)
    save_resolved(cfg, out_dir)
    mark_done(out_dir, {"format": RESULTS_FORMAT})
