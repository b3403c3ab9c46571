"""The paper's comparison in simulation: every method x setting x trial, resumable and in parallel.

Each (method, setting, trial) is one closed-loop trial (``eventvla.sim.closed_loop``, run as jobs by ``eventvla.sim.trials``) whose record is
written atomically to ``trials/<method>/<setting>/trial_<i>.json``; a rerun skips the trials that
exist (and refuses, exit 2, trials made with other parameters). A finished folder of the same config
(``run_config.json``, :mod:`eventvla.stage`) is left as it is; other methods, settings or trial counts
on it run only their missing trials and rewrite the tables. Worker processes (spawned, one bundle and
policy load each, one torch thread each) run the missing trials; the aggregation is a pure function
of the trial files, so the same seeds give the same tables whatever the machine or worker count.

Outputs (``output_dir``): ``table2.csv|md`` (Task 1 stage-wise and full-task success, static and
dynamic obstacle, the layout of the paper's Table II), ``task2.csv|md`` (moving-target success),
``smoothness.csv|md``, ``detection.csv|md`` (per estimator method and setting: perturbations detected,
delay to the first trigger, false triggers per static minute), ``distractors.csv|md`` (per method on
the distractor settings: full success beside the distractor-free setting's, inferences per trial,
false triggers per minute), ``results.json`` (every rate with its
Wilson 95 % interval, ``ci95``), ``figures/aggregate.png``, ``figures/success.png`` (full-task success
per setting with the intervals as error bars), ``figures/execution_horizon.png``,
``config.yaml``, ``run_info.json`` (wall times: the one non-deterministic file), ``_SUCCESS``.

Usage:
    benchmark(BenchmarkConfig(bundle_dir="runs/sim/bundle", policy_dir="runs/sim/finetune/final", trials=20))
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from eventvla import stage
from eventvla.errors import UsageError
from eventvla.io import is_done, rounded
from eventvla.sim.methods import (
    DEFAULT_METHODS,
    DISTRACTOR_SETTINGS,
    SETTINGS,
    STAGES,
    check_names,
    method_label,
)
from eventvla.sim.trials import (
    RESULTS_FORMAT,
    TrialJob,
    TrialSettings,
    fingerprint,
    pending,
    run_jobs,
    success_summary,
)
from eventvla.stats import format_rate

log = logging.getLogger(__name__)
#: Keys that do not change a trial's record: where and how fast the work runs.
RUNTIME_FIELDS = ("workers", "overwrite", "threads", "batch_trials")
STAGE_LABELS = {"pick": "Pick", "avoid": "Avoid", "place": "Place", "full": "Full"}


@dataclass(frozen=True)
class RobustnessSettings:
    """The robustness table: methods under other simulated latency models (``eventvla.runtime.latency``).

    Attributes:
        latencies: Latency kinds to run (each with the ``latency.*`` parameters of the benchmark, e.g.
            ``latency.sigma``); empty = no robustness table.
        methods: Methods of the table (``event_adaptive`` plans its gap with the measured delays).
        settings: Settings of the table.
        trials: Trials per (latency, method, setting), seeds ``seed`` up as in the main cells.
    """

    latencies: list[str] = field(default_factory=list)
    methods: list[str] = field(default_factory=lambda: ["event", "event_adaptive", "gap45", "gap25", "rtc"])
    settings: list[str] = field(default_factory=lambda: ["dynamic_obstacle", "moving_target"])
    trials: int = 20


@dataclass(frozen=True)
class BenchmarkConfig(TrialSettings):
    """``eventvla benchmark`` (``conf/benchmark.yaml``); the shared trial keys: :class:`TrialSettings`.

    Attributes:
        output_dir: Result folder (resumable).
        methods: Names of ``eventvla.sim.methods.METHODS``.
        settings: Keys of ``eventvla.sim.methods.SETTINGS``.
        trials: Trials per (method, setting) (the paper: 20); trial i uses seed ``seed + i``.
        workers: Worker processes (1: in this process).
        horizon_setting: Setting of the execution-horizon plot (one trial per method).
        horizon_trial: Trial of the execution-horizon plot; -1 (default) = the first trial in which
            the event method (else any method) saw a perturbation and triggered on it, so the plot
            shows what the method does about one.
        robustness: The robustness table (off unless ``robustness.latencies`` names latency kinds):
            ``robustness/<kind>/trials/<method>/<setting>/trial_*.json``, ``robustness.csv|md`` and
            ``results.json["robustness"]``.
    """

    output_dir: str = "${run_dir}/benchmark"
    methods: list[str] = field(default_factory=lambda: list(DEFAULT_METHODS))
    settings: list[str] = field(default_factory=lambda: list(SETTINGS))
    trials: int = 20
    workers: int = 2
    horizon_setting: str = "dynamic_obstacle"
    horizon_trial: int = -1
    robustness: RobustnessSettings = field(default_factory=RobustnessSettings)


# ----------------------------------------------------------------------------- tables


def _pct(cell: dict | None, stage: str) -> str:
    """``"50 [30-70]"``: the stage's success in % and its Wilson 95 % interval (``-`` without trials)."""
    if not cell or not cell.get("trials"):
        return "-"
    return format_rate(cell[stage]["success"], cell["trials"])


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
    det = detection_table(cells, methods, chunk_source)
    if det is not None:
        out["detection"] = det
    distracted = distractor_table(cells, methods, chunk_source)
    if distracted is not None:
        out["distractors"] = distracted
    keys = ("mean_jerk", "max_jerk", "mean_jump", "max_jump", "executed_per_chunk", "inferences", "events")
    rows = []
    for m in methods:
        pooled = _pooled(cells[m])
        rows.append([label(m)] + ["-" if pooled[k] is None else f"{pooled[k]:.4g}" for k in keys])
    out["smoothness"] = _table([first, "Mean jerk (m/s^3)", "Max jerk (m/s^3)", "Mean transition jump",
                                "Max transition jump", "Executed actions per chunk", "Inferences per trial",
                                "Events per trial"], rows)
    return out


def _fmt(value: float | None, spec: str = ".2f") -> str:
    return "-" if value is None else format(value, spec)


def detection_table(cells: dict[str, dict[str, dict]], methods: list[str],
                    chunk_source: str = "policy") -> tuple[str, str] | None:
    """Per (estimator method, setting): perturbations detected (rate and Wilson 95 % interval), the
    delay from a perturbation to its first trigger (median and P90, s), and false triggers per static
    minute in closed loop; None when no method has an estimator."""
    rows = []
    for m in methods:
        for setting, cell in cells[m].items():
            d = cell.get("detection")
            if not d:
                continue
            detected = "-" if not d["perturbations"] else \
                f"{d['detected']}/{d['perturbations']} ({format_rate(d['detected'], d['perturbations'])} %)"
            rows.append([method_label(m, chunk_source), setting, str(cell["trials"]), detected,
                         _fmt(d["delay_s_median"]), _fmt(d["delay_s_p90"]),
                         f"{d['false_triggers']} in {d['static_minutes']:.1f} min",
                         _fmt(d["false_triggers_per_static_minute"], ".1f")])
    if not rows:
        return None
    first = "Method" if chunk_source == "policy" else f"Method [{chunk_source} chunks]"
    return _table([first, "Setting", "Trials", "Perturbations detected", "Delay median (s)", "Delay P90 (s)",
                   "False triggers (static time)", "False triggers / static min"], rows)


def false_triggers_per_minute(cell: dict) -> float | None:
    """Event-triggered inferences per minute of a cell without perturbations (each one false): the detection
    diagnostics' rate for a method with an estimator, 0 for one without (it never triggers); None
    without trials."""
    if not cell or not cell.get("trials"):
        return None
    d = cell.get("detection")
    if d:
        return d["false_triggers_per_static_minute"]
    return 0.0 if not cell.get("events") else None


def distractor_table(cells: dict[str, dict[str, dict]], methods: list[str],
                     chunk_source: str = "policy") -> tuple[str, str] | None:
    """Per method, on each distractor setting run (scene changes that need no reaction): full-task success
    beside that of the distractor-free setting it varies (when run), inferences per trial and false triggers
    per minute (every event there is false); None when no distractor setting ran."""
    run = [s for s in DISTRACTOR_SETTINGS if any(s in cells[m] for m in methods)]
    if not run:
        return None
    header = ["Method" if chunk_source == "policy" else f"Method [{chunk_source} chunks]"]
    for s in run:
        base = DISTRACTOR_SETTINGS[s]
        header += [f"{s} full (%)", f"{base} full (%)", f"{s} inferences / trial", f"{s} false triggers / min"]
    rows = []
    for m in methods:
        row = [method_label(m, chunk_source)]
        for s in run:
            cell = cells[m].get(s) or {}
            row += [_pct(cell, "full"), _pct(cells[m].get(DISTRACTOR_SETTINGS[s]), "full"),
                    _fmt(cell.get("inferences"), ".1f"), _fmt(false_triggers_per_minute(cell), ".1f")]
        rows.append(row)
    return _table(header, rows)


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


def _by_cell(records: list[dict]) -> dict[tuple[str, str], list[dict]]:
    """Trial records grouped by (method, setting), in their order."""
    out: dict[tuple[str, str], list[dict]] = {}
    for rec in records:
        out.setdefault((rec["method"], rec["setting"]), []).append(rec)
    return out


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


def robustness_cells(cfg: BenchmarkConfig, out: Path) -> dict[str, dict[str, dict[str, dict]]]:
    """Runs (resumably) and summarises the robustness trials: ``{latency: {method: {setting: cell}}}``.

    A cell is :func:`success_summary`'s (``stopped`` counts the trials whose runtime stopped safely) plus
    ``worst_jump``, the largest jump between consecutive commands in any of its trials, and
    ``nonfinite_trials``, the trials that executed a NaN or Inf (none should)."""
    rb = cfg.robustness
    out_cells: dict[str, dict[str, dict[str, dict]]] = {}
    for kind in rb.latencies:
        sub = dataclasses.replace(cfg, latency=dataclasses.replace(cfg.latency, kind=kind))
        jobs = [TrialJob(m, s, t) for s in rb.settings for m in rb.methods for t in range(rb.trials)]
        by_cell = _by_cell(run_jobs(sub, out / "robustness" / kind, jobs, workers=cfg.workers))
        out_cells[kind] = {}
        for m in rb.methods:
            out_cells[kind][m] = {}
            for s in rb.settings:
                recs = by_cell[(m, s)]
                jumps = [r["smoothness"]["max_jump"] for r in recs if r["smoothness"]["max_jump"] is not None]
                nonfinite = sum(not np.isfinite(np.asarray(r["actions"], np.float64)).all() for r in recs)
                out_cells[kind][m][s] = {**success_summary(recs), "worst_jump": max(jumps) if jumps else None,
                                         "nonfinite_trials": int(nonfinite)}
    return rounded(out_cells)


def robustness_table(cells: dict[str, dict[str, dict[str, dict]]], chunk_source: str = "policy") -> tuple[str, str]:
    """(CSV, Markdown): one row per (method, latency); per setting the full-task success with its
    interval, then the mean starved ticks and deadline misses per trial and the largest command jump."""
    settings = list(next(iter(next(iter(cells.values())).values())))
    header = ["Method", "Latency"]
    for s in settings:
        header += [f"{s} full (%)", f"{s} starved ticks", f"{s} deadline misses", f"{s} largest jump (m)"]
    rows = []
    methods = list(next(iter(cells.values())))
    for m in methods:
        for kind, by_method in cells.items():
            row = [method_label(m, chunk_source), kind]
            for s in settings:
                c = by_method[m][s]
                row += [_pct(c, "full"), _fmt(c.get("starved_ticks"), ".1f"), _fmt(c.get("deadline_misses"), ".1f"),
                        _fmt(c.get("worst_jump"), ".4f")]
            rows.append(row)
    return _table(header, rows)


def benchmark(cfg: BenchmarkConfig) -> dict[str, Any]:
    """``eventvla benchmark``: runs the missing trials and writes tables, figures and ``results.json``.

    Returns:
        ``results.json``'s content.

    Raises:
        UsageError: Unknown method/setting or bad counts.
        ReplayError: An unreadable bundle or a resumed folder of other parameters.
    """
    from eventvla.config import save_resolved
    from eventvla.io import atomic_write_json, atomic_write_text, mark_done
    from eventvla.sim import figures

    check_names(cfg.methods, cfg.settings, cfg.chunk_source)
    if cfg.robustness.latencies:
        from eventvla.runtime.latency import LATENCY_KINDS

        check_names(cfg.robustness.methods, cfg.robustness.settings, cfg.chunk_source)
        bad = [k for k in cfg.robustness.latencies if k not in LATENCY_KINDS]
        if bad or cfg.robustness.trials < 1 or not cfg.robustness.methods or not cfg.robustness.settings:
            raise UsageError(f"config key 'robustness': latencies {list(cfg.robustness.latencies)} (each one of "
                             f"{list(LATENCY_KINDS)}), trials {cfg.robustness.trials} (>= 1), methods and settings "
                             "(>= 1 each) expected")
    if cfg.trials < 1 or not cfg.methods or not cfg.settings:
        raise UsageError(f"config keys 'trials' ({cfg.trials}), 'methods', 'settings': need >= 1 of each")
    if cfg.horizon_setting not in SETTINGS:
        raise UsageError(f"config key 'horizon_setting': {cfg.horizon_setting!r}, expected one of {list(SETTINGS)}")
    out = Path(cfg.output_dir)
    fp = stage.fingerprint(cfg, resumable=RUNTIME_FIELDS, inputs=("bundle_dir", "policy_dir"),
                           outputs=("output_dir", "run_dir"))
    if not cfg.overwrite and is_done(out) and stage.changes(out, fp) == "":
        log.info("%s: already complete with this config (%s); nothing to do", out, stage.RUN_CONFIG)
        return json.loads((out / "results.json").read_text())
    jobs = list(_jobs(cfg))
    pending(cfg, out, jobs, fingerprint(cfg))  # trials of other parameters: refused before anything is touched
    out.mkdir(parents=True, exist_ok=True)
    (out / "_SUCCESS").unlink(missing_ok=True)  # complete again only once this run's outputs are written
    start = time.perf_counter()
    records = run_jobs(cfg, out, jobs, workers=cfg.workers)
    wall_s = time.perf_counter() - start
    by_cell = _by_cell(records)
    cells = {m: {s: success_summary(by_cell[(m, s)]) for s in cfg.settings} for m in cfg.methods}
    results = rounded({"format": RESULTS_FORMAT, "chunk_source": cfg.chunk_source,
                       "methods": list(cfg.methods), "settings": list(cfg.settings),
                       "trials": cfg.trials, "seed": cfg.seed, "time_limit_s": cfg.time_limit_s,
                       "delay_steps": cfg.delay_steps, "fingerprint": fingerprint(cfg), "cells": cells,
                       "smoothness": {m: _pooled(cells[m]) for m in cfg.methods}})
    written = tables(cells, list(cfg.methods), cfg.chunk_source)
    if cfg.robustness.latencies:
        results["robustness"] = {"trials": cfg.robustness.trials, "latency": rounded(dataclasses.asdict(cfg.latency)),
                                 "cells": robustness_cells(cfg, out)}
        written["robustness"] = robustness_table(results["robustness"]["cells"], cfg.chunk_source)
    for name, (csv_text, md_text) in written.items():
        atomic_write_text(out / f"{name}.csv", csv_text)
        atomic_write_text(out / f"{name}.md", md_text)
    atomic_write_json(out / "results.json", results)
    figures.aggregate_bars(cells, list(cfg.methods), list(cfg.settings), out / "figures" / "aggregate.png",
                           chunk_source=cfg.chunk_source)
    figures.success_bars(cells, list(cfg.methods), list(cfg.settings), out / "figures" / "success.png",
                         chunk_source=cfg.chunk_source)
    trial = cfg.horizon_trial if cfg.horizon_trial >= 0 else _telling_trial(by_cell, cfg)
    horizon = {m: by_cell[(m, cfg.horizon_setting)][min(trial, cfg.trials - 1)]
               for m in cfg.methods if (m, cfg.horizon_setting) in by_cell}
    if horizon:
        figures.execution_horizon(horizon, out / "figures" / "execution_horizon.png", chunk_source=cfg.chunk_source)
    save_resolved(cfg, out)
    stage.record(out, fp)
    sim_s = sum(r["sim_time_s"] for r in records)
    atomic_write_json(out / "run_info.json", {"wall_s": wall_s, "trials_total": len(records),
                                              "sim_time_s": sim_s, "workers": cfg.workers})
    mark_done(out, {"format": RESULTS_FORMAT, "trials": len(records)})
    return results
