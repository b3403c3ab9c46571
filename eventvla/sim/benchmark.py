"""The paper's comparison in simulation: every method x setting x trial, resumable and in parallel.

Each (method, setting, trial) is one closed-loop trial (``eventvla.sim.replay``) whose record is
written atomically to ``trials/<method>/<setting>/trial_<i>.json``; a rerun skips the trials that
exist (and refuses a folder made with other parameters). Worker processes (spawned, one bundle and
policy load each, one torch thread each) run the missing trials; the aggregation is a pure function
of the trial files, so the same seeds give the same tables whatever the machine or worker count.

Outputs (``output_dir``): ``table2.csv|md`` (Task 1 stage-wise and full-task success, static and
dynamic obstacle, the layout of the paper's Table II), ``task2.csv|md`` (moving-target success),
``smoothness.csv|md``, ``results.json``, ``figures/aggregate.png``, ``figures/execution_horizon.png``,
``config.yaml``, ``run_info.json`` (wall times: the one non-deterministic file), ``_SUCCESS``.

Usage:
    benchmark(BenchmarkConfig(bundle_dir="runs/sim/bundle", policy_dir="runs/sim/finetune/final", trials=20))
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from eventvla.sim.replay import (
    METHODS,
    SETTINGS,
    STAGES,
    Replayer,
    VideoOptions,
    check_names,
    method_label,
    rounded,
    success_summary,
    trial_path,
)

RESULTS_FORMAT = "eventvla.benchmark/1"
STAGE_LABELS = {"pick": "Pick", "avoid": "Avoid", "place": "Place", "full": "Full"}


@dataclass(frozen=True)
class BenchmarkConfig:
    """``eventvla benchmark`` (``conf/benchmark.yaml``).

    Attributes:
        run_dir: Pipeline run folder; ``bundle_dir``, ``policy_dir`` and ``output_dir`` default into it.
        bundle_dir: Deployment bundle folder.
        policy_dir: Fine-tuned policy checkpoint.
        output_dir: Result folder (resumable).
        methods: Keys of ``eventvla.sim.replay.METHODS``.
        settings: Keys of ``eventvla.sim.replay.SETTINGS``.
        chunk_source: ``policy`` (the fine-tuned policy) or ``expert`` (the scripted teleoperator
            plans each chunk from the scene at the request; see ``eventvla.sim.expert``).
        trials: Trials per (method, setting) (the paper: 20); trial i uses seed ``seed + i``.
        seed: First trial seed; the default 1000 is held out from the recorder's demonstration seeds
            (0 up) and the base corpus' (100000 up).
        time_limit_s: Episode time limit (sim seconds).
        delay_steps: Simulated inference delay d for every method (None: each method's own).
        workers: Worker processes (1: in this process).
        device: Policy device.
        threads: torch CPU threads per worker.
        render_size: Size the world renders at before the recorder's JPEG and the importer's resize
            (see ``ReplayConfig.render_size``); 0 = render at the bundle's size.
        video: Optional mp4s (the first ``video.trials`` trials of each cell).
        horizon_setting: Setting of the execution-horizon plot (one trial per method).
        horizon_trial: Trial of the execution-horizon plot; -1 (default) = the first trial in which
            the event method (else any method) saw a perturbation and triggered on it, so the plot
            shows what the method does about one.
        overwrite: Recompute every trial.
    """

    run_dir: str = "runs/sim"
    bundle_dir: str = "${run_dir}/bundle"
    policy_dir: str = "${run_dir}/finetune/final"
    output_dir: str = "${run_dir}/benchmark"
    methods: list[str] = field(default_factory=lambda: list(METHODS))
    settings: list[str] = field(default_factory=lambda: list(SETTINGS))
    chunk_source: str = "policy"
    trials: int = 20
    seed: int = 1000
    time_limit_s: float = 12.0
    delay_steps: int | None = None
    workers: int = 2
    device: str = "cpu"
    threads: int = 1
    render_size: int = 128
    video: VideoOptions = field(default_factory=VideoOptions)
    horizon_setting: str = "dynamic_obstacle"
    horizon_trial: int = -1
    overwrite: bool = False


@dataclass(frozen=True)
class TrialJob:
    method: str
    setting: str
    trial: int


# ----------------------------------------------------------------------------- running trials


def _bundle_meta(cfg: Any) -> dict:
    meta_path = Path(cfg.bundle_dir) / "bundle.json"
    try:
        return json.loads(meta_path.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"{meta_path}: cannot read the bundle ({err}); write one with `eventvla export`") from err


def fingerprint(cfg: Any) -> str:
    """What fixes a trial besides its (method, setting, trial): the bundle's files, the policy, the seed,
    the time limit and the delay (read from bundle.json, no model load)."""
    doc = {"bundle": _bundle_meta(cfg).get("files_sha256"), "policy": str(Path(cfg.policy_dir).resolve()),
           "seed": cfg.seed, "time_limit_s": float(cfg.time_limit_s), "delay_steps": cfg.delay_steps,
           "render_size": cfg.render_size}
    if cfg.chunk_source != "policy":  # (absent for the policy: folders written before the key still resume)
        doc["chunk_source"] = cfg.chunk_source
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]


def _check_thresholds(cfg: Any, jobs: list[TrialJob]) -> None:
    """The event method needs each setting's task calibrated in the bundle: fail before any worker starts."""
    tasks = _bundle_meta(cfg).get("thresholds", {}).get("tasks", {})
    missing = sorted({SETTINGS[j.setting][0] for j in jobs if j.method == "event"} - set(tasks))
    if missing:
        raise ValueError(f"{Path(cfg.bundle_dir) / 'bundle.json'}: no event threshold for task(s) {missing} "
                         f"(calibrated: {sorted(tasks)}); calibrate them or drop method 'event' for those settings")


_WORKER: dict[str, Any] = {}


def _init_worker(bundle: str, policy: str, device: str, threads: int, render_size: int, chunk_source: str) -> None:
    _WORKER["replayer"] = Replayer(bundle, policy, device=device, threads=threads, render_size=render_size,
                                   chunk_source=chunk_source)


def _run_one(cfg: Any, job: TrialJob, digest: str) -> Path:
    """Runs one trial in this process (its Replayer loaded once) and writes its JSON atomically."""
    from eventvla.io import atomic_write_text

    root = Path(cfg.output_dir)
    video = None
    if cfg.video.enabled and job.trial < cfg.video.trials:
        video = trial_path(root / "videos", job.method, job.setting, job.trial, "mp4")
    record = _WORKER["replayer"].run_trial(job.method, job.setting, job.trial, seed=cfg.seed,
                                           time_limit_s=cfg.time_limit_s, delay_steps=cfg.delay_steps,
                                           video=cfg.video, video_path=video)
    record["fingerprint"] = digest
    path = trial_path(root / "trials", job.method, job.setting, job.trial)
    return atomic_write_text(path, json.dumps(record, sort_keys=True) + "\n")


def _pending(cfg: Any, jobs: list[TrialJob], digest: str) -> list[TrialJob]:
    todo = []
    for job in jobs:
        path = trial_path(Path(cfg.output_dir) / "trials", job.method, job.setting, job.trial)
        if cfg.overwrite or not path.is_file():
            todo.append(job)
            continue
        try:
            found = json.loads(path.read_text()).get("fingerprint")
        except ValueError:
            todo.append(job)  # a torn file cannot exist (atomic writes), but a hand-edited one can
            continue
        if found != digest:
            raise ValueError(f"{path}: made with other parameters (bundle, policy, chunk_source, seed, time_limit_s, "
                             f"delay_steps or render_size; fingerprint {found} != {digest}); use another output_dir or "
                             "overwrite=true")
    return todo


def run_jobs(cfg: Any, jobs: list[TrialJob], workers: int = 1) -> list[dict]:
    """Runs the jobs without a trial file (in ``workers`` spawned processes), then loads all records.

    ``cfg`` is a ``ReplayConfig`` or a ``BenchmarkConfig`` (the same trial keys).
    """
    from tqdm import tqdm

    digest = fingerprint(cfg)
    _check_thresholds(cfg, jobs)
    todo = _pending(cfg, jobs, digest)
    if todo and (workers <= 1 or len(todo) == 1):
        _init_worker(cfg.bundle_dir, cfg.policy_dir, cfg.device, cfg.threads, cfg.render_size, cfg.chunk_source)
        for job in tqdm(todo, desc="trials", unit="trial"):
            _run_one(cfg, job, digest)
    elif todo:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # spawn: forked torch/MuJoCo-EGL state is not safe to share
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=ctx, initializer=_init_worker,
                                 initargs=(cfg.bundle_dir, cfg.policy_dir, cfg.device, cfg.threads, cfg.render_size,
                                           cfg.chunk_source)) as pool:
            futures = {pool.submit(_run_one, cfg, job, digest): job for job in todo}
            for fut in tqdm(as_completed(futures), total=len(futures), desc="trials", unit="trial"):
                job = futures[fut]
                try:
                    fut.result()
                except Exception as err:
                    raise RuntimeError(f"trial {job.method}/{job.setting}/{job.trial} failed: {err}") from err
    return [json.loads(trial_path(Path(cfg.output_dir) / "trials", j.method, j.setting, j.trial).read_text())
            for j in jobs]


def write_summary(cfg: Any, out: Path, summary: dict, run_info: dict | None = None) -> None:
    """Writes ``summary.json`` (replay) and the resolved config."""
    from eventvla.config import save_resolved
    from eventvla.io import atomic_write_json, mark_done

    atomic_write_json(out / "summary.json", summary)
    save_resolved(cfg, out)
    if run_info is not None:
        atomic_write_json(out / "run_info.json", run_info)
    mark_done(out, {"format": RESULTS_FORMAT})


# ----------------------------------------------------------------------------- tables


def _pct(cell: dict | None, stage: str) -> str:
    if not cell or cell[stage]["rate"] is None:
        return "-"
    return f"{100 * cell[stage]['rate']:.0f}"


def _table(header: list[str], rows: list[list[str]]) -> tuple[str, str]:
    """(CSV, Markdown) of one table."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    md = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    md += ["| " + " | ".join(r) + " |" for r in rows]
    return buf.getvalue(), "\n".join(md) + "\n"


def tables(cells: dict[str, dict[str, dict]], methods: list[str],
           chunk_source: str = "policy") -> dict[str, tuple[str, str]]:
    """``table2`` (Task 1 static/dynamic stage-wise + full), ``task2`` and ``smoothness`` tables (success in %).

    The first column names the chunk source when it is not the policy (``Method [expert]``).
    """
    first = "Method" if chunk_source == "policy" else f"Method [{chunk_source} chunks]"

    def label(m: str) -> str:
        return method_label(m, chunk_source)

    t1 = [s for s in ("static_obstacle", "dynamic_obstacle") if any(s in cells[m] for m in methods)]
    header = [first] + [f"{s.split('_')[0].capitalize()} {STAGE_LABELS[st]} (%)" for s in t1 for st in STAGES]
    rows = [[label(m)] + [_pct(cells[m].get(s), st) for s in t1 for st in STAGES] for m in methods]
    out = {}
    if t1:
        out["table2"] = _table(header + ["Trials"],
                               [r + [str(_trials(cells[m], t1))] for r, m in zip(rows, methods, strict=True)])
    t2 = [s for s in ("moving_target", "moving_target_static") if any(s in cells[m] for m in methods)]
    if t2:
        names = {"moving_target": "Moving target", "moving_target_static": "Static target"}
        rows = [[label(m)] + [_pct(cells[m].get(s), "full") for s in t2] + [str(_trials(cells[m], t2))]
                for m in methods]
        out["task2"] = _table([first] + [f"{names[s]} success (%)" for s in t2] + ["Trials"], rows)
    keys = ("mean_jerk", "max_jerk", "mean_jump", "max_jump", "executed_per_chunk", "inferences", "events")
    rows = []
    for m in methods:
        pooled = _pooled(cells[m])
        rows.append([label(m)] + ["-" if pooled[k] is None else f"{pooled[k]:.4g}" for k in keys])
    out["smoothness"] = _table([first, "Mean jerk (m/s^3)", "Max jerk (m/s^3)", "Mean transition jump",
                                "Max transition jump", "Executed actions per chunk", "Inferences per trial",
                                "Events per trial"], rows)
    return out


def _trials(cells: dict, settings: list[str]) -> int:
    counts = {cells[s]["trials"] for s in settings if s in cells}
    return min(counts) if counts else 0


def _pooled(cells: dict[str, dict]) -> dict[str, float | None]:
    """Trial-weighted means over a method's settings."""
    out = {}
    for key in ("mean_jerk", "max_jerk", "mean_jump", "max_jump", "executed_per_chunk", "inferences", "events"):
        pairs = [(c[key], c["trials"]) for c in cells.values() if c.get(key) is not None]
        out[key] = sum(v * n for v, n in pairs) / sum(n for _, n in pairs) if pairs else None
    return out


# ----------------------------------------------------------------------------- eventvla benchmark


def _jobs(cfg: BenchmarkConfig) -> Iterator[TrialJob]:
    for setting in cfg.settings:
        for method in cfg.methods:
            for trial in range(cfg.trials):
                yield TrialJob(method, setting, trial)


def _telling_trial(by_cell: dict[tuple[str, str], list[dict]], cfg: BenchmarkConfig) -> int:
    """The first trial of ``horizon_setting`` with a perturbation and an event (event methods first)."""
    order = [m for m in ("event", "event_oracle") if m in cfg.methods] + list(cfg.methods)
    for method in order:
        for rec in by_cell.get((method, cfg.horizon_setting), []):
            if rec["perturbations"] and rec["accounting"]["causes"].get("event", 0):
                return int(rec["trial"])
    for rec in by_cell.get((order[0], cfg.horizon_setting), []):
        if rec["perturbations"]:
            return int(rec["trial"])
    return 0


def benchmark(cfg: BenchmarkConfig) -> dict[str, Any]:
    """``eventvla benchmark``: runs the missing trials and writes tables, figures and ``results.json``.

    Returns:
        ``results.json``'s content.

    Raises:
        ValueError: Unknown method/setting, bad counts, or a resumed folder of other parameters.
    """
    from eventvla.config import save_resolved
    from eventvla.io import atomic_write_json, atomic_write_text, mark_done
    from eventvla.sim import figures

    check_names(cfg.methods, cfg.settings, cfg.chunk_source)
    if cfg.trials < 1 or not cfg.methods or not cfg.settings:
        raise ValueError(f"config keys 'trials' ({cfg.trials}), 'methods', 'settings': need >= 1 of each")
    if cfg.horizon_setting not in SETTINGS:
        raise ValueError(f"config key 'horizon_setting': {cfg.horizon_setting!r}, expected one of {list(SETTINGS)}")
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "_SUCCESS").unlink(missing_ok=True)  # complete again only once this run's outputs are written
    start = time.perf_counter()
    jobs = list(_jobs(cfg))
    records = run_jobs(cfg, jobs, workers=cfg.workers)
    wall_s = time.perf_counter() - start
    by_cell: dict[tuple[str, str], list[dict]] = {}
    for rec in records:
        by_cell.setdefault((rec["method"], rec["setting"]), []).append(rec)
    cells = {m: {s: success_summary(by_cell[(m, s)]) for s in cfg.settings} for m in cfg.methods}
    results = rounded({"format": RESULTS_FORMAT, "chunk_source": cfg.chunk_source,
                       "methods": list(cfg.methods), "settings": list(cfg.settings),
                       "trials": cfg.trials, "seed": cfg.seed, "time_limit_s": cfg.time_limit_s,
                       "delay_steps": cfg.delay_steps, "fingerprint": fingerprint(cfg), "cells": cells,
                       "smoothness": {m: _pooled(cells[m]) for m in cfg.methods}})
    for name, (csv_text, md_text) in tables(cells, list(cfg.methods), cfg.chunk_source).items():
        atomic_write_text(out / f"{name}.csv", csv_text)
        atomic_write_text(out / f"{name}.md", md_text)
    atomic_write_json(out / "results.json", results)
    figures.aggregate_bars(cells, list(cfg.methods), list(cfg.settings), out / "figures" / "aggregate.png",
                           chunk_source=cfg.chunk_source)
    trial = cfg.horizon_trial if cfg.horizon_trial >= 0 else _telling_trial(by_cell, cfg)
    horizon = {m: by_cell[(m, cfg.horizon_setting)][min(trial, cfg.trials - 1)]
               for m in cfg.methods if (m, cfg.horizon_setting) in by_cell}
    if horizon:
        figures.execution_horizon(horizon, out / "figures" / "execution_horizon.png", chunk_source=cfg.chunk_source)
    save_resolved(cfg, out)
    sim_s = sum(r["sim_time_s"] for r in records)
    atomic_write_json(out / "run_info.json", {"wall_s": wall_s, "trials_total": len(records),
                                              "sim_time_s": sim_s, "workers": cfg.workers})
    mark_done(out, {"format": RESULTS_FORMAT, "trials": len(records)})
    return results
