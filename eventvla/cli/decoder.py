"""``eventvla train-decoder`` and ``eventvla calibrate``: the event estimator's decoder and its
per-task P90 thresholds.

Usage:
    eventvla train-decoder --events runs/x/events --output runs/x/decoder steps=2000
    eventvla calibrate --decoder runs/x/decoder --output runs/x/calibration --thresholds runs/x/thresholds.json
"""

from __future__ import annotations

from typing import Annotated

import typer

from eventvla.cli.common import (
    Overrides,
    PrintConfig,
    as_overrides,
    deprecated_flag,
    execute,
    register_schema,
)


def register(app: typer.Typer) -> None:
    register_schema("train_decoder", "eventvla.events.train:TrainDecoderConfig", argv=("train-decoder",))
    register_schema("calibrate", "eventvla.events.calibrate:CalibrateConfig", argv=("calibrate",))

    @app.command("train-decoder")
    def train_decoder(
        events: Annotated[str | None, typer.Option("--events", "-e", help="Events directory (build-events).")] = None,
        output: Annotated[str | None, typer.Option("--output", "-o", help="Decoder output directory.")] = None,
        print_config: PrintConfig = False,
        overrides: Overrides = None,
    ) -> None:
        """Train the event decoder D(z_anchor, z_now) -> event score on the event shards.

        Streams the pairs and looks features up by index, splits episodes into train/validation
        (seeded, per task and condition), fits Huber on log1p(score / scale), and reports validation
        regression error, Spearman correlation and event-vs-static AUROC (metrics.jsonl). Resumable:
        rerun with the same output to continue from checkpoints/last/.
        """
        from eventvla.events.train import TrainDecoderConfig
        from eventvla.events.train import train_decoder as run

        def report(cfg):
            m = run(cfg)
            typer.echo(f"{cfg.output_dir}: step {m.get('step')}, val spearman {m.get('spearman', float('nan')):.3f}, "
                       f"event-vs-static AUROC {m.get('auroc_event_vs_static', float('nan')):.3f}")

        execute("train_decoder", TrainDecoderConfig, report, overrides, print_config,
                extra=as_overrides(events_dir=events, output_dir=output))

    @app.command("calibrate")
    def calibrate(
        decoder: Annotated[str | None, typer.Option("--decoder", help="Decoder directory (train-decoder).")] = None,
        decoder_short: Annotated[str | None, typer.Option("-d", hidden=True)] = None,
        output: Annotated[str | None, typer.Option("--output", "-o", help="Report directory (figures, tables).")] = None,
        thresholds: Annotated[str | None, typer.Option("--thresholds", "-t", help="thresholds.json to write.")] = None,
        print_config: PrintConfig = False,
        overrides: Overrides = None,
    ) -> None:
        """Per-task P90 thresholds of the decoder on static held-out episodes (thresholds.json).

        Also simulates the runtime's two-consecutive rule on held-out episodes (false triggers per
        minute on static ones, detection delay after each perturbation on dynamic ones) and draws the
        static-vs-dynamic score distributions with the threshold (PNG + CSV/Markdown tables).
        """
        from eventvla.events.calibrate import CalibrateConfig
        from eventvla.events.calibrate import calibrate as run

        def report(cfg):
            doc = run(cfg)
            def num(v) -> str:
                return "n/a" if v is None else f"{v:.3g}"

            for task, entry in doc["tasks"].items():
                sim = doc["trigger_simulation"][task]
                typer.echo(f"{task}: threshold {entry['threshold']:.4g} ({entry['n_static_pairs']} static pairs, "
                           f"{entry['source']}); false triggers/min {num(sim['false_triggers_per_minute'])}, "
                           f"detected {sim['detected']}/{sim['perturbations']} perturbations, median trigger "
                           f"delay {num(sim['trigger_delay_s_median'])} s")
            for warning in doc["warnings"]:
                typer.secho(f"warning: {warning}", fg="yellow", err=True)
            typer.echo(f"wrote {cfg.thresholds} and {cfg.output_dir}/")

        execute("calibrate", CalibrateConfig, report, overrides, print_config,
                extra=as_overrides(decoder_dir=decoder or deprecated_flag("-d", "--decoder", decoder_short),
                                   output_dir=output, thresholds=thresholds))
