"""``eventvla build-events``: Algorithm 1 event pairs (labels + vision features) as Parquet shards.

Usage:
    eventvla build-events --dataset runs/x/dataset --checkpoint runs/x/finetune/final --output runs/x/events
    torchrun --nproc-per-node 4 -m eventvla.cli build-events ... # ranks from RANK/WORLD_SIZE
    eventvla build-events aggregate --output runs/x/events        # manifest from finished ranks
"""

from __future__ import annotations

from typing import Annotated

import typer

from eventvla.cli.common import PrintConfig, as_overrides, deprecated_flag, execute, register_schema


def register(app: typer.Typer) -> None:
    register_schema("build_events", "eventvla.events.build:BuildEventsConfig", argv=("build-events",))

    @app.command("build-events")
    def build_events(
        args: Annotated[list[str] | None, typer.Argument(
            help="Optional word 'aggregate' (only write the manifest of finished ranks), then Hydra overrides "
                 "key=value (e.g. delay_steps=5 batch_size=32 pool=2 episodes=[0,3] literal=true).",
            show_default=False)] = None,
        dataset: Annotated[str | None, typer.Option("--dataset", "-d", help="LeRobot v3 dataset root.")] = None,
        policy: Annotated[str | None, typer.Option("--policy", "-p", help="Fine-tuned policy checkpoint directory "
                                                   "(sets policy_dir).")] = None,
        checkpoint: Annotated[str | None, typer.Option("--checkpoint", "-c", hidden=True)] = None,
        output: Annotated[str | None, typer.Option("--output", "-o", help="Events directory to write.")] = None,
        print_config: PrintConfig = False,
    ) -> None:
        """Label every anchor of every episode (static and dynamic) with the fine-tuned policy.

        One batched policy call per anchor with seeded flow noise gives the chunk and the anchor's vision
        features; all H - d prefix MSEs come from one cumulative sum; each frame's features are stored once
        and pairs are index rows (data/README.md section 3). Resumable: rerun with the same output to
        finish an interrupted build. Ranks come from RANK/WORLD_SIZE (torchrun, Accelerate). Label levers
        (docs/events.md): noise_samples=K (Â_j the mean of K flow-noise draws), labels=annotated (from the
        logs' perturbation markers; not the paper's), labels=expert (sim only: the scripted operator
        answers each anchor's chunk request, the clean-label diagnostic).
        """
        from eventvla.events.build import BuildEventsConfig

        words = [a for a in args or [] if "=" not in a]
        overrides = [a for a in args or [] if "=" in a]
        if any(w != "aggregate" for w in words):
            typer.secho(f"error: unexpected argument(s) {words}: only 'aggregate' or key=value", fg="red", err=True)
            raise typer.Exit(2)
        extra = as_overrides(aggregate=True if words else None, dataset_dir=dataset,
                             policy_dir=policy or deprecated_flag("--checkpoint/-c", "--policy/-p", checkpoint),
                             output_dir=output)
        execute("build_events", BuildEventsConfig, _run, overrides, print_config, extra=extra)


def _run(cfg) -> None:
    from eventvla.events.build import build_events

    result = build_events(cfg)
    if "shards" in result:
        typer.echo(f"{cfg.output_dir}: {result['num_pairs']} pairs, {result['num_feature_rows']} feature rows, "
                   f"{result['num_episodes']} episodes ({len(result['skipped'])} skipped)")
        for skip in result["skipped"]:
            typer.echo(f"  skipped episode {skip['episode_index']}: {skip['reason']}")
    else:
        typer.echo(f"rank {result['rank']}/{result['world_size']} done: {result['anchors']} anchors "
                   f"({result['anchors_per_s']} anchors/s); waiting for the other ranks to aggregate")
