"""``eventvla train-base`` and ``eventvla finetune``: one training loop, two configs.

Usage:
    eventvla train-base dataset_dir=runs/x/base_corpus output_dir=runs/x/base steps=3000
    eventvla finetune dataset_dir=runs/x/dataset init_from=runs/x/base output_dir=runs/x/finetune
    accelerate launch -m eventvla.cli finetune policy=pi05 ...     # several GPUs
"""

from __future__ import annotations

import typer

from eventvla.cli.common import Overrides, PrintConfig, as_overrides, execute, register_schema

SCHEMA = "eventvla.policy.train:TrainConfig"


def _run(cfg):
    from eventvla.policy.train import finetune

    final = finetune(cfg)
    typer.echo(f"policy checkpoint: {final}")


def register(app: typer.Typer) -> None:
    register_schema("train_base", SCHEMA, argv=("train-base",))
    register_schema("finetune", SCHEMA, argv=("finetune",))

    @app.command("train-base")
    def train_base(
        overrides: Overrides = None,
        print_config: PrintConfig = False,
        output: str = typer.Option(None, "--output", "-o", help="Run directory (sets output_dir)."),
    ) -> None:
        """Train the tiny pi05 from scratch (full training) on static episodes: the base checkpoint.

        Writes <output_dir>/final (the policy checkpoint), checkpoints/, metrics.jsonl, config.yaml and
        _SUCCESS; rerunning resumes from the last checkpoint. policy=tiny|pi05 picks the preset.
        """
        from eventvla.policy.train import TrainConfig

        execute("train_base", TrainConfig, _run, overrides, print_config,
                extra=as_overrides(output_dir=output))

    @app.command("finetune")
    def finetune(
        overrides: Overrides = None,
        print_config: PrintConfig = False,
        output: str = typer.Option(None, "--output", "-o", help="Run directory (sets output_dir)."),
    ) -> None:
        """LoRA fine-tuning of a base checkpoint (init_from=) on the dataset's static episodes.

        Trains in the base's normalisation when the spaces match (normalization=auto); writes
        <output_dir>/final (PEFT adapter, base copy or reference, processors, stats, resolved config),
        resumable checkpoints and metrics.jsonl. adapters=per_task trains one LoRA adapter per task on
        that task's episodes (<output_dir>/tasks/<task>/, the same loop) and combines them into one
        checkpoint of named adapters, each selected by the request's task downstream.
        Several GPUs: accelerate launch -m eventvla.cli finetune ... (the same loop).
        """
        from eventvla.policy.train import TrainConfig

        execute("finetune", TrainConfig, _run, overrides, print_config,
                extra=as_overrides(output_dir=output))
