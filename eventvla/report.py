"""The run report: one Markdown page with the numbers and figures of every stage of a pipeline run.

It reads only the artifacts a run directory holds (data/README.md describes them) and never re-runs
anything; sections whose artifact is missing say so, so a partial run still gets a report.

Usage:
    eventvla report run_dir=runs/default        # writes runs/default/report.md (+ report/ figures)
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from eventvla.io import atomic_write_json, atomic_write_text


@dataclass(frozen=True)
class Targets:
    """The goals a run is read against (the paper's table in simulation; full-task success rates in 0..1).

    Attributes:
        stage_minutes_max: Sum of the run's stage wall times (``timings.tsv``), minutes.
        competence_method: The schedule that shows what the policy can do (re-planning every step).
        competence_settings: Settings where ``competence_method`` should reach ``competence_min``.
        competence_min: Full success of ``competence_method`` there.
        method: The method under test.
        baselines: ``method`` should reach the best of these in each setting of ``method_min``.
        method_min: Per setting, the full success ``method`` should reach.
        reactive_method: The schedule that re-plans exactly when the scene changes (the oracle)...
        reactive_reference: ...should beat this long gap...
        reactive_settings: ...in these settings...
        reactive_margin: ...by at least this (full success, 0..1): the policy's re-planned chunk
            answers the perturbation (issue 26: without it no trigger can help).
        auroc_min: Held-out AUROC (post-perturbation vs static pairs) per task (``decoder/metrics.json``).
        inference_setting: Setting on which ``method``'s inferences per trial are compared...
        inference_reference: ...with this schedule's...
        inference_ratio_max: ...as a ratio, at most this.
        distractor_reference: On each distractor setting run (scene changes that need no reaction),
            ``method``'s false triggers per minute are at most ``distractor_false_ratio_max`` times this
            method's, and its full success is within noise (Wilson intervals overlap) of its own on the
            distractor-free setting; a run without distractor settings has neither row.
        distractor_false_ratio_max: See ``distractor_reference``.
    """

    stage_minutes_max: float = 60.0
    competence_method: str = "gap0"
    competence_settings: list[str] = field(default_factory=lambda: ["static_obstacle", "moving_target_static"])
    competence_min: float = 0.8
    method: str = "event"
    baselines: list[str] = field(default_factory=lambda: ["sync", "dynamicvla", "rtc", "gap0", "gap5", "gap25",
                                                          "gap45"])
    method_min: dict[str, float] = field(default_factory=lambda: {"static_obstacle": 0.7, "dynamic_obstacle": 0.6,
                                                                  "moving_target": 0.6})
    reactive_method: str = "event_oracle"
    reactive_reference: str = "gap45"
    reactive_settings: list[str] = field(default_factory=lambda: ["dynamic_obstacle", "moving_target"])
    reactive_margin: float = 0.3
    auroc_min: float = 0.9
    inference_setting: str = "static_obstacle"
    inference_reference: str = "gap45"
    inference_ratio_max: float = 1.5
    distractor_reference: str = "event_featdist"
    distractor_false_ratio_max: float = 0.5


@dataclass(frozen=True)
class ReportConfig:
    """Attributes:
    run_dir: The pipeline run directory (layout in data/README.md).
    output: Report path; empty means ``<run_dir>/report.md``.
    targets: The goals the report's first section reads the run against.
    """

    run_dir: str = "runs/default"
    output: str = ""
    targets: Targets = field(default_factory=Targets)


def _json(path: Path) -> dict | list | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except ValueError:
            continue
    return rows


def _rel(path: Path, start: Path) -> str:
    return str(Path(path).resolve().relative_to(start.resolve())) if Path(path).resolve().is_relative_to(
        start.resolve()) else str(path)


def _table(rows: list[dict], columns: list[str] | None = None) -> str:
    if not rows:
        return "_(none)_\n"
    columns = columns or list(rows[0])

    def fmt(v):
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _figures(directory: Path, start: Path) -> str:
    pngs = sorted(directory.rglob("*.png")) if directory.is_dir() else []
    return "".join(f"![{p.stem}]({_rel(p, start)})\n\n" for p in pngs)


def _markdown_tables(directory: Path) -> str:
    mds = sorted(directory.rglob("*.md")) if directory.is_dir() else []
    return "".join(f"**{p.stem}**\n\n{p.read_text().strip()}\n\n" for p in mds)


def _loss_plot(metrics: list[dict], out: Path, title: str) -> Path | None:
    points = [(m["step"], m["loss"]) for m in metrics if "step" in m and "loss" in m]
    if not points:
        return None
    from eventvla.plots import pyplot, save_png

    fig, ax = pyplot().subplots(figsize=(5, 3))
    ax.plot(*zip(*points, strict=True), lw=1)
    val = [(m["step"], m["val_loss"]) for m in metrics if "val_loss" in m]
    if val:
        ax.plot(*zip(*val, strict=True), "o-", lw=1, label="held-out")
        ax.legend()
    ax.set(xlabel="step", ylabel="flow loss", title=title, yscale="log")
    fig.tight_layout()
    return save_png(fig, out, dpi=110, tight=False)


def read_timings(run: Path) -> list[list[str]]:
    """The fields of each line of ``timings.tsv`` (stage, seconds, peak RSS MiB: older runs have no third
    field); empty without the file."""
    path = run / "timings.tsv"
    return [line.split("\t") for line in path.read_text().splitlines()] if path.is_file() else []


def _pct(rate: float) -> str:
    return f"{100 * rate:.0f} %"


def check_targets(run: Path | str, targets: Targets) -> list[dict]:
    """Reads a run against ``targets``: one row per goal with ``target``, ``measured`` and ``met``
    (``yes``, ``no``, or ``no data`` when the artifact that measures it is missing)."""
    run = Path(run)
    rows: list[dict] = []

    def add(target: str, measured: str | None, met: bool) -> None:
        rows.append({"target": target, "measured": "-" if measured is None else measured,
                     "met": "no data" if measured is None else "yes" if met else "no"})

    timings = read_timings(run)
    minutes = sum(float(fields[1]) for fields in timings if len(fields) >= 2) / 60
    add(f"stage time <= {targets.stage_minutes_max:g} min", f"{minutes:.1f} min" if timings else None,
        minutes <= targets.stage_minutes_max)

    results = _json(run / "benchmark" / "results.json")
    cells = results.get("cells", {}) if isinstance(results, dict) else {}

    def full(method: str, setting: str) -> float | None:
        rate = cells.get(method, {}).get(setting, {}).get("full", {}).get("rate")
        return None if rate is None else float(rate)  # None: no cell, or a cell of 0 trials

    def with_ci(method: str, setting: str) -> str:
        """``50 % [30-70]``: the point estimate a target is read on, its Wilson 95 % interval beside it."""
        ci = cells.get(method, {}).get(setting, {}).get("full", {}).get("ci95")
        text = _pct(full(method, setting))
        return text if not ci else f"{text} [{100 * ci[0]:.0f}-{100 * ci[1]:.0f}]"

    for setting in targets.reactive_settings:
        ours, ref = full(targets.reactive_method, setting), full(targets.reactive_reference, setting)
        add(f"{targets.reactive_method} full success on {setting} >= {targets.reactive_reference}'s + "
            f"{100 * targets.reactive_margin:.0f} points",
            None if ours is None or ref is None else
            f"{with_ci(targets.reactive_method, setting)} vs {with_ci(targets.reactive_reference, setting)}",
            ours is not None and ref is not None and ours >= ref + targets.reactive_margin - 1e-9)
    for setting in targets.competence_settings:
        rate = full(targets.competence_method, setting)
        add(f"{targets.competence_method} full success on {setting} >= {_pct(targets.competence_min)}",
            None if rate is None else with_ci(targets.competence_method, setting),
            rate is not None and rate >= targets.competence_min)
    for setting, minimum in targets.method_min.items():
        rate = full(targets.method, setting)
        add(f"{targets.method} full success on {setting} >= {_pct(minimum)}",
            None if rate is None else with_ci(targets.method, setting), rate is not None and rate >= minimum)
        others = {b: r for b in targets.baselines if (r := full(b, setting)) is not None}
        best = max(others, key=others.get) if others and rate is not None else None
        add(f"{targets.method} full success on {setting} >= every baseline",
            None if best is None else f"{with_ci(targets.method, setting)} vs {best} {with_ci(best, setting)}",
            best is not None and rate >= others[best])

    metrics = _json(run / "decoder" / "metrics.json")
    per_task = metrics.get("per_task", {}) if isinstance(metrics, dict) else {}
    for task in sorted(per_task) or ["(any task)"]:
        auroc = per_task.get(task, {}).get("auroc_event_vs_static")
        add(f"estimator AUROC on {task} >= {targets.auroc_min:g}", None if auroc is None else f"{auroc:.3f}",
            auroc is not None and auroc >= targets.auroc_min)

    ours = cells.get(targets.method, {}).get(targets.inference_setting)
    ref = cells.get(targets.inference_reference, {}).get(targets.inference_setting)
    ratio = ours["inferences"] / ref["inferences"] if ours and ref and ref["inferences"] else None
    add(f"{targets.method} inferences on {targets.inference_setting} <= {targets.inference_ratio_max:g}x "
        f"{targets.inference_reference}'s",
        None if ratio is None else f"{ratio:.2f}x ({ours['inferences']:.1f} vs {ref['inferences']:.1f})",
        ratio is not None and ratio <= targets.inference_ratio_max)
    _distractor_targets(cells, targets, add, with_ci)
    return rows


def _distractor_targets(cells: dict, targets: Targets, add, with_ci) -> None:
    """The distractor settings' rows of :func:`check_targets` (none without a distractor setting run)."""
    from eventvla.sim.methods import DISTRACTOR_SETTINGS

    for setting, base in DISTRACTOR_SETTINGS.items():
        if setting not in cells.get(targets.method, {}):
            continue
        rates = [((cells.get(m, {}).get(setting) or {}).get("detection") or {}).get("false_triggers_per_static_minute")
                 for m in (targets.method, targets.distractor_reference)]
        add(f"{targets.method} false triggers / min on {setting} <= {targets.distractor_false_ratio_max:g}x "
            f"{targets.distractor_reference}'s",
            None if None in rates else f"{rates[0]:.1f} vs {rates[1]:.1f}",
            None not in rates and rates[0] <= targets.distractor_false_ratio_max * rates[1] + 1e-9)
        ours, ref = (cells.get(targets.method, {}).get(s, {}).get("full", {}).get("ci95") for s in (setting, base))
        add(f"{targets.method} full success on {setting} within noise of {base}",
            None if not ours or not ref else f"{with_ci(targets.method, setting)} vs {with_ci(targets.method, base)}",
            bool(ours and ref) and ours[0] <= ref[1] and ref[0] <= ours[1])


def estimator_section(thresholds: dict | None, decoder_metrics: dict | None = None,
                      results: dict | None = None) -> str:
    """The learned decoder beside the training-free feature distance, per task: held-out AUROC and what
    the calibration's simulated runtime did (detections, median delay, false triggers per static minute);
    the closed-loop diagnostics are the benchmarks' ``detection`` tables. With distractor demos and
    settings, a row per task and estimator on the distractors too: the held-out AUROC of event against
    distractor pairs (``decoder/metrics.json``) and the closed-loop false triggers per minute on the task's
    distractor setting (``benchmark/results.json``)."""
    if not thresholds or not thresholds.get("featdist"):
        return ""
    rows = []
    for task, entry in thresholds.get("tasks", {}).items():
        fd = thresholds["featdist"]["tasks"].get(task, {})
        for name, auroc, cams, sim in (
                ("decoder", entry.get("auroc_event_vs_static"), "all",
                 thresholds.get("trigger_simulation", {}).get(task, {})),
                ("featdist", fd.get("auroc_event_vs_static"), fd.get("subset", "-"),
                 thresholds["featdist"].get("trigger_simulation", {}).get(task, {}))):
            rows.append({"task": task, "estimator": name, "cameras": cams, "against": "static pairs",
                         "held-out AUROC": "-" if auroc is None else round(float(auroc), 3),
                         "detected": f"{sim.get('detected', '-')}/{sim.get('perturbations', '-')}",
                         "median delay (s)": sim.get("trigger_delay_s_median", "-"),
                         "false triggers / static min": sim.get("false_triggers_per_minute", "-")})
        rows += _distractor_rows(task, fd.get("subset", "all"), decoder_metrics or {}, results or {})
    return ("## Estimators side by side (calibration's simulated runtime, held-out episodes; distractor rows: "
            "held-out distractor pairs and the closed-loop benchmark)\n\n" + _table(rows) + "\n")


def _distractor_rows(task: str, subset: str, metrics: dict, results: dict) -> list[dict]:
    """The decoder's and the feature distance's rows on the distractors of ``task`` (none without any)."""
    from eventvla.sim.methods import DISTRACTOR_SETTINGS, SETTINGS

    per_task = metrics.get("per_task", {}).get(task, {})
    fd_auroc = metrics.get("featdist", {}).get("event_vs_distractor", {}).get(task, {}).get(subset)
    settings = [s for s in DISTRACTOR_SETTINGS if SETTINGS[s][0] == task and s in results.get("settings", [])]
    if "auroc_event_vs_distractor" not in per_task and not settings:
        return []
    rows = []
    for name, method, auroc, cams in (("decoder", "event", per_task.get("auroc_event_vs_distractor"), "all"),
                                      ("featdist", "event_featdist", fd_auroc, subset)):
        for setting in settings or ["-"]:
            det = (results.get("cells", {}).get(method, {}).get(setting) or {}).get("detection") or {}
            rate = det.get("false_triggers_per_static_minute")
            rows.append({"task": task, "estimator": name, "cameras": cams, "against": f"distractors ({setting})",
                         "held-out AUROC": "-" if auroc is None else round(float(auroc), 3), "detected": "-",
                         "median delay (s)": "-", "false triggers / static min": "-" if rate is None else round(rate, 1)})
    return rows


def build_report(cfg: ReportConfig) -> Path:
    """Writes the report of ``cfg.run_dir`` and returns its path."""
    run = Path(cfg.run_dir)
    out = Path(cfg.output) if cfg.output else run / "report.md"
    figs = out.parent / "report"
    parts = [f"# eventvla run report: `{run}`\n"]
    targets = check_targets(run, cfg.targets)
    met = sum(r["met"] == "yes" for r in targets)
    parts.append(f"## Targets ({met} of {len(targets)} met)\n\n" + _table(targets))
    atomic_write_json(figs / "targets.json", targets)

    timings = [dict(zip(("stage", "seconds", "peak RSS MiB"), fields, strict=False)) for fields in read_timings(run)]
    parts.append("## Stage wall times (this machine)\n\n" + _table(timings))

    summary = _json(run / "dataset" / "import_summary.json")
    parts.append("## Import\n\n")
    if isinstance(summary, dict):
        keep = {k: v for k, v in summary.items() if not isinstance(v, dict | list)}
        parts.append(_table([keep]))
    else:
        parts.append("_no import summary_\n")

    parts.append("\n## Policy: base and LoRA fine-tuning\n\n")
    for name, directory in (("base", run / "base"), ("finetune", run / "finetune")):
        directory = directory.resolve()
        metrics = _jsonl(directory / "metrics.jsonl") or _jsonl(directory.parent / "metrics.jsonl")
        plot = _loss_plot(metrics, figs / f"{name}_loss.png", f"{name} training loss")
        if plot:
            parts.append(f"![{name} loss]({_rel(plot, out.parent)})\n\n")
    for evaluation in sorted((run / "finetune").glob("eval*.json")):
        parts.append(f"**{evaluation.stem}**\n\n```json\n{evaluation.read_text().strip()}\n```\n\n")

    manifest = _json(run / "events" / "manifest.json")
    parts.append("## Event pairs (Algorithm 1)\n\n")
    if isinstance(manifest, dict):
        parts.append(_table([{k: manifest.get(k) for k in ("num_pairs", "num_features", "num_episodes",
                                                              "chunk_size", "delay_steps") if k in manifest}]))
    parts.append("\n## Event decoder\n\n")
    metrics = _json(run / "decoder" / "metrics.json")
    if isinstance(metrics, dict):
        flat = {k: v for k, v in metrics.items() if isinstance(v, int | float | str)}
        parts.append(_table([flat]))

    parts.append("\n## Thresholds and event-score distributions\n\n")
    thresholds = _json(run / "thresholds.json")
    if isinstance(thresholds, dict):
        rows = [{"task": t, **{k: v for k, v in d.items() if isinstance(v, int | float | str)}}
                for t, d in thresholds.get("tasks", {}).items()]
        parts.append(_table(rows))
    parts.append(_markdown_tables(run / "calibration") + _figures(run / "calibration", out.parent))
    results = _json(run / "benchmark" / "results.json")
    parts.append(estimator_section(thresholds if isinstance(thresholds, dict) else None,
                                   metrics if isinstance(metrics, dict) else None,
                                   results if isinstance(results, dict) else None))

    parts.append("## Closed-loop benchmark (simulated time, the policy's chunks)\n\n")
    parts.append(_markdown_tables(run / "benchmark") + _figures(run / "benchmark", out.parent))
    if (run / "benchmark_expert").is_dir():
        parts.append("## Closed-loop benchmark with the expert's chunks (the scheduler alone)\n\n")
        parts.append(_markdown_tables(run / "benchmark_expert") + _figures(run / "benchmark_expert", out.parent))
    videos = [v for d in ("replay", "benchmark") if (run / d).is_dir() for v in sorted((run / d).rglob("*.mp4"))]
    parts.append("".join(f"- rollout video: [{v.name}]({_rel(v, out.parent)})\n" for v in videos[:6]) or "")
    return atomic_write_text(out, "\n".join(parts))
