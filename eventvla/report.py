"""The run report: one Markdown page with the numbers and figures of every stage of a pipeline run.

It reads only the artifacts a run directory holds (data/README.md describes them) and never re-runs
anything; sections whose artifact is missing say so, so a partial run still gets a report.

Usage:
    eventvla report run_dir=runs/default        # writes runs/default/report.md (+ report/ figures)
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from eventvla.io import atomic_write_text


@dataclass(frozen=True)
class ReportConfig:
    """Attributes:
    run_dir: The pipeline run directory (layout in data/README.md).
    output: Report path; empty means ``<run_dir>/report.md``.
    """

    run_dir: str = "runs/default"
    output: str = ""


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


def build_report(cfg: ReportConfig) -> Path:
    """Writes the report of ``cfg.run_dir`` and returns its path."""
    run = Path(cfg.run_dir)
    out = Path(cfg.output) if cfg.output else run / "report.md"
    figs = out.parent / "report"
    parts = [f"# eventvla run report: `{run}`\n"]

    timings = [dict(zip(("stage", "seconds"), line.split("\t"), strict=False))
               for line in (run / "timings.tsv").read_text().splitlines()] if (run / "timings.tsv").is_file() else []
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

    parts.append("## Closed-loop benchmark (simulated time, the policy's chunks)\n\n")
    parts.append(_markdown_tables(run / "benchmark") + _figures(run / "benchmark", out.parent))
    if (run / "benchmark_expert").is_dir():
        parts.append("## Closed-loop benchmark with the expert's chunks (the scheduler alone)\n\n")
        parts.append(_markdown_tables(run / "benchmark_expert") + _figures(run / "benchmark_expert", out.parent))
    videos = [v for d in ("replay", "benchmark") if (run / d).is_dir() for v in sorted((run / d).rglob("*.mp4"))]
    parts.append("".join(f"- rollout video: [{v.name}]({_rel(v, out.parent)})\n" for v in videos[:6]) or "")
    return atomic_write_text(out, "\n".join(parts))
