"""Figures of the closed-loop benchmark (matplotlib, Agg, PNG).

* :func:`aggregate_bars`: the aggregate stacked bar: per method, the full-task success of each
  setting stacked (0..100 % per setting), as in the paper's aggregate figure.
* :func:`success_bars`: full-task success per method, one panel per setting, with the Wilson 95 %
  interval of each rate as its error bar.
* :func:`execution_horizon`: executed actions per chunk over time, one trial per method (the
  paper's execution-horizon figure); event-triggered chunks are marked.

Usage:
    aggregate_bars(cells, methods, settings, "figures/aggregate.png")
"""

from __future__ import annotations

from pathlib import Path

from eventvla.plots import pyplot, save_png

SETTING_COLOURS = {"static_obstacle": "#4C72B0", "dynamic_obstacle": "#DD8452", "moving_target": "#55A868",
                   "moving_target_static": "#8172B3", "distractor_static_obstacle": "#937860",
                   "distractor_static_target": "#DA8BC3"}
CAUSE_COLOURS = {"initial": "#1F77B4", "gap": "#7F7F7F", "event": "#D62728"}
SETTING_LABELS = {"static_obstacle": "Task 1 static obstacle", "dynamic_obstacle": "Task 1 dynamic obstacle",
                  "moving_target": "Task 2 moving target", "moving_target_static": "Task 2 static target",
                  "distractor_static_obstacle": "Task 1 static obstacle, distractors",
                  "distractor_static_target": "Task 2 static target, distractors"}


def aggregate_bars(cells: dict[str, dict[str, dict]], methods: list[str], settings: list[str],
                   path: Path | str, chunk_source: str = "policy") -> Path:
    """Stacked full-task success (%) per method, one segment per setting, each segment labelled with
    its value; the y-axis ends just above the tallest stack."""
    from eventvla.sim.methods import method_label

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(max(4.0, 0.9 * len(methods) + 1.5), 3.8))
    bottom = [0.0] * len(methods)
    for s in settings:
        heights = [100.0 * (cells[m].get(s, {}).get("full", {}).get("rate") or 0.0) for m in methods]
        bars = ax.bar(range(len(methods)), heights, bottom=bottom, color=SETTING_COLOURS.get(s),
                      label=SETTING_LABELS.get(s, s), edgecolor="white", linewidth=0.5)
        ax.bar_label(bars, labels=[f"{h:.0f}" if h >= 5 else "" for h in heights], label_type="center",
                     fontsize=6, color="white")
        bottom = [b + h for b, h in zip(bottom, heights, strict=True)]
    for i, total in enumerate(bottom):
        ax.text(i, total + 1, f"{total:.0f}", ha="center", va="bottom", fontsize=7)
    ax.set_xticks(range(len(methods)), [method_label(m, chunk_source) for m in methods], rotation=30, ha="right")
    ax.set_ylabel(f"full-task success (%), stacked over {len(settings)} settings", fontsize=8)
    ax.set_ylim(0, max(10.0, max(bottom, default=0.0)) * 1.25)
    ax.legend(fontsize=7, loc="upper left", ncol=2)
    ax.set_title(f"Aggregate full-task success ({chunk_source} chunks)", fontsize=9)
    return save_png(fig, path)


def success_bars(cells: dict[str, dict[str, dict]], methods: list[str], settings: list[str],
                 path: Path | str, chunk_source: str = "policy") -> Path:
    """Full-task success (%) per method, one panel per setting, each bar with its Wilson 95 % interval
    as the error bar and its value on top (trials per cell in the panel title)."""
    from eventvla.sim.methods import method_label

    plt = pyplot()
    fig, axes = plt.subplots(1, len(settings), figsize=(max(4.0, 0.45 * len(methods) + 1.2) * len(settings), 3.6),
                             sharey=True, squeeze=False)
    for ax, s in zip(axes[0], settings, strict=True):
        rates, lo, hi, trials = [], [], [], set()
        for m in methods:
            cell = cells[m].get(s, {})
            full = cell.get("full", {})
            rate, ci = full.get("rate"), full.get("ci95")
            trials.add(cell.get("trials", 0))
            rates.append(100.0 * (rate or 0.0))
            lo.append(100.0 * ((rate or 0.0) - ci[0]) if ci else 0.0)
            hi.append(100.0 * (ci[1] - (rate or 0.0)) if ci else 0.0)
        bars = ax.bar(range(len(methods)), rates, yerr=[lo, hi], capsize=2, color=SETTING_COLOURS.get(s),
                      error_kw={"elinewidth": 0.8, "ecolor": "#333333"})
        ax.bar_label(bars, labels=[f"{r:.0f}" for r in rates], fontsize=6, padding=1)
        ax.set_xticks(range(len(methods)), [method_label(m, chunk_source) for m in methods], rotation=40,
                      ha="right", fontsize=7)
        n = "/".join(str(t) for t in sorted(trials))
        ax.set_title(f"{SETTING_LABELS.get(s, s)} ({n} trials)", fontsize=8)
        ax.set_ylim(0, 105)
    axes[0, 0].set_ylabel("full-task success (%), Wilson 95 % interval", fontsize=8)
    fig.suptitle(f"Full-task success per setting ({chunk_source} chunks)", fontsize=9)
    return save_png(fig, path)


def execution_horizon(records: dict[str, dict], path: Path | str, chunk_source: str = "policy") -> Path:
    """Executed actions per chunk over time, one panel per method's trial: each chunk is a bar from its
    arrival to the next arrival whose height is the number of its actions that were executed."""
    from eventvla.sim.methods import method_label

    plt = pyplot()
    n = len(records)
    fig, axes = plt.subplots(n, 1, figsize=(6.5, 1.1 * n + 0.8), sharex=True, squeeze=False)
    for ax, (method, rec) in zip(axes[:, 0], records.items(), strict=True):
        hz = rec["scheduler"]["control_hz"]
        chunks = [c for c in rec["chunks"] if c["arrival_tick"] is not None]
        xs = [c["arrival_tick"] / hz for c in chunks]
        ends = xs[1:] + [rec["steps"] / hz]  # a chunk lives until the next one arrives
        ys = [c["executed"] for c in chunks]
        colours = [CAUSE_COLOURS.get(c["cause"], "#777777") for c in chunks]
        widths = [max(e - x, 1.0 / hz) for x, e in zip(xs, ends, strict=True)]
        bars = ax.bar(xs, ys, width=widths, align="edge", color=colours, edgecolor="white", linewidth=0.4)
        if bars:
            bars[-1].set_alpha(0.4)  # the last chunk is cut by the end of the trial
        for p in rec["perturbations"]:
            ax.axvline(p["t"], color="#FF9F1C", linewidth=0.8, alpha=0.8)
        ax.set_ylabel(method_label(method, chunk_source), rotation=0, ha="right", va="center", fontsize=7)
        ax.set_ylim(0, max([rec["scheduler"]["horizon"], *ys]) + 2)
        ax.tick_params(labelsize=7)
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    causes = {c["cause"] for rec in records.values() for c in rec["chunks"]}
    handles = [Patch(color=CAUSE_COLOURS[c], label=f"{c}-started chunk") for c in ("initial", "gap", "event")
               if c in causes]
    if any(rec["perturbations"] for rec in records.values()):
        handles.append(Line2D([], [], color="#FF9F1C", label="perturbation"))
    axes[0, 0].legend(handles=handles, fontsize=6, loc="upper right", ncol=len(handles))
    axes[-1, 0].set_xlabel("time (s); bar = one chunk from its arrival to the next (height: actions executed)",
                           fontsize=7)
    first = next(iter(records.values()))
    fig.suptitle(f"Executed actions per chunk ({first['setting']}, trial {first['trial']}, {chunk_source} chunks)",
                 fontsize=9)
    return save_png(fig, path)
