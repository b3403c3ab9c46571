"""``eventvla report``: the Markdown report of a pipeline run."""

from __future__ import annotations

import typer

from eventvla.cli.common import Overrides, PrintConfig, execute, register_schema


def _run(cfg) -> None:
    from eventvla.report import build_report

    typer.echo(f"report: {build_report(cfg)}")


def register(app: typer.Typer) -> None:
    register_schema("report", "eventvla.report:ReportConfig")

    @app.command("report")
    def report(overrides: Overrides = None, print_config: PrintConfig = False) -> None:
        """Write <run_dir>/report.md: the run against its targets (met or not; targets.* overrides, e.g.
        targets.competence_min=0.9), stage timings, import summary, training curves, event-score
        distributions with P90, decoder metrics, thresholds, the benchmark table and figures."""
        from eventvla.report import ReportConfig

        execute("report", ReportConfig, _run, overrides, print_config)
