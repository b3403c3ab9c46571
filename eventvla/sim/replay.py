"""``eventvla replay``: N seeded closed-loop trials of one method in one setting, and their summary.

The trials run (and resume) through :mod:`eventvla.sim.trials`, each one a
:class:`eventvla.sim.closed_loop.Replayer` episode; ``eventvla benchmark`` is the same over a grid
of methods and settings (:mod:`eventvla.sim.benchmark`).

Usage:
    replay(ReplayConfig(bundle_dir="runs/sim/bundle", policy_dir="runs/sim/finetune/final", trials=5))
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eventvla.errors import UsageError
from eventvla.sim.methods import check_names
from eventvla.sim.trials import TrialJob, TrialSettings, run_jobs, success_summary, write_summary


@dataclass(frozen=True)
class ReplayConfig(TrialSettings):
    """``eventvla replay`` (``conf/replay.yaml``); the shared trial keys: :class:`TrialSettings`.

    Attributes:
        output_dir: Where trial JSONs, ``summary.json`` and videos go.
        method: A key of ``eventvla.sim.methods.METHODS`` (``eventvla replay --help`` lists them).
        setting: A key of ``eventvla.sim.methods.SETTINGS``.
        trials: Number of trials; trial i uses world and flow-noise seed ``seed + i``.
    """

    output_dir: str = "${run_dir}/replay/${method}_${setting}"
    method: str = "event"
    setting: str = "dynamic_obstacle"
    trials: int = 5


def replay(cfg: ReplayConfig) -> dict[str, Any]:
    """``eventvla replay``: runs (or resumes) ``cfg.trials`` trials and writes ``summary.json``.

    Returns:
        The summary (also written to ``<output_dir>/summary.json``).

    Raises:
        UsageError: Unknown method/setting or a bad trial count.
        ReplayError: An unreadable bundle or a resumed folder of other parameters.
    """
    check_names([cfg.method], [cfg.setting], cfg.chunk_source)
    if cfg.trials < 1:
        raise UsageError(f"config key 'trials': {cfg.trials}, expected >= 1")
    out = Path(cfg.output_dir)
    jobs = [TrialJob(cfg.method, cfg.setting, i) for i in range(cfg.trials)]
    records = run_jobs(cfg, out, jobs, workers=1)
    per_trial = [{"trial": r["trial"], "seed": r["seed"], "stages": r["stages"], "steps": r["steps"],
                  "inferences": r["accounting"]["inferences"], "events": r["accounting"]["causes"].get("event", 0),
                  "perturbations": len(r["perturbations"]), "stopped": r["accounting"].get("stopped")}
                 for r in records]
    summary = {"method": cfg.method, "setting": cfg.setting, **success_summary(records), "per_trial": per_trial}
    write_summary(cfg, out, summary)
    return summary
