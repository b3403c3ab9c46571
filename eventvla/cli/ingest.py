"""``eventvla import-logs PATH... --output DIR``: teleop logs -> LeRobot v3 dataset; ``eventvla tag-episodes
DATASET``: a dataset recorded with lerobot -> the same per-episode tags.

Usage:
    eventvla import-logs runs/x/logs --output runs/x/dataset topic_map=sim workers=2
    RANK=0 WORLD_SIZE=2 eventvla import-logs runs/x/logs --output runs/x/dataset   # one rank's share
    eventvla import-logs aggregate --output runs/x/dataset                          # merge the finished ranks
    eventvla inspect-log rig.mcap --draft-topic-map rig.yaml
    eventvla tag-episodes runs/lab/dataset static=[0-19] dynamic=[20-39] task=pick_place
"""

from __future__ import annotations

from typing import Annotated

import typer

from eventvla.cli.common import PrintConfig, as_overrides, execute, register_schema, reported_errors


def register(app: typer.Typer) -> None:
    register_schema("import_logs", "eventvla.ingest.config:ImportConfig", argv=("import-logs",))
    register_schema("tag_episodes", "eventvla.ingest.tag:TagConfig", argv=("tag-episodes",))
    _register_import_logs(app)
    _register_tag_episodes(app)
    _register_inspect_log(app)


def _register_import_logs(app: typer.Typer) -> None:
    @app.command("import-logs")
    def import_logs(
        paths: Annotated[list[str] | None, typer.Argument(
            help="Log files (.mcap, .bag), rosbag2 folders, or folders searched for logs (or the word "
                 "'aggregate': merge the finished ranks of --output); then Hydra overrides key=value "
                 "(e.g. topic_map=sim condition=static use_videos=false).",
            show_default=False)] = None,
        output: Annotated[str | None, typer.Option("--output", "-o", help="Dataset root to create.")] = None,
        dry_run: Annotated[bool, typer.Option("--dry-run", help="Validate and report; write nothing.")] = False,
        skip_bad: Annotated[bool, typer.Option("--skip-bad", help="Skip bad logs/episodes (exit code 4).")] = False,
        workers: Annotated[int | None, typer.Option("--workers", help="Processes decoding and writing.")] = None,
        print_config: PrintConfig = False,
    ) -> None:
        """Import ROS 2 MCAP files, ROS 1 bags and rosbag2 folders into a LeRobot v3 dataset.

        Every stream is resampled onto one fixed-fps grid (sample-and-hold with a max age per
        stream); writes meta/eventvla_episodes.jsonl and import_summary.json. Exit codes: 0 clean,
        1 bad input, 2 usage/config error, 3 recovered with loss (a damaged MCAP, bag or rosbag2 storage file), 4 bad episodes
        skipped (--skip-bad). With RANK/WORLD_SIZE (torchrun, Slurm arrays) each rank imports its share
        into OUTPUT/.ranks/; `eventvla import-logs aggregate --output OUTPUT` then merges them.
        """
        from eventvla.ingest.config import ImportConfig

        logs = [p for p in paths or [] if "=" not in p]
        overrides = [p for p in paths or [] if "=" in p]
        aggregate = logs[:1] == ["aggregate"]  # a folder of that name: ./aggregate
        extra = as_overrides(inputs=(logs[1:] if aggregate else logs) or None, output_dir=output, aggregate=True if aggregate else None,
                             dry_run=True if dry_run else None, skip_bad=True if skip_bad else None, workers=workers)
        execute("import_logs", ImportConfig, _run, overrides, print_config, extra=extra)


def _register_tag_episodes(app: typer.Typer) -> None:
    @app.command("tag-episodes")
    def tag_episodes(
        args: Annotated[list[str] | None, typer.Argument(
            help="The LeRobot v3 dataset folder, then Hydra overrides key=value: static=[0-19,25] dynamic=[20-39] "
                 "(episode indices and ranges, or the word all), match={push:dynamic} (lerobot's task string contains the "
                 "text), task=NAME, task_names={cube:pick_place}, 'perturbations={21:[140,300]}' (quoted: bash expands braces with a comma).",
            show_default=False)] = None,
        output: Annotated[str | None, typer.Option("--output", "-o", help="Write the tagged dataset here "
                                                   "(default: in place, replaced atomically).")] = None,
        tags: Annotated[str | None, typer.Option("--tags", help="CSV or JSON of per-episode tags (columns "
                                                 "episode_index, condition, task, perturbation_frames).")] = None,
        print_config: PrintConfig = False,
    ) -> None:
        """Tag the episodes of a dataset recorded with lerobot (lerobot-record): condition static|dynamic,
        task name, perturbation frames.

        Writes what import-logs writes for its episodes, so that finetune, build-events, train-decoder,
        calibrate and export take the dataset: the episode.condition, episode.task and event.perturbation
        data columns (through lerobot's modify_features, the copy lerobot-edit-dataset makes; lerobot's
        tools keep them) and meta/eventvla_episodes.jsonl. Per episode the ranges win over match rules, the
        rules over the --tags file, the file over the dataset's own tags; an episode without a condition,
        an unknown episode, condition or column is an error (exit code 1). Running it twice gives the same
        dataset.
        """
        from eventvla.ingest.tag import TagConfig

        words = [a for a in args or [] if "=" not in a]
        overrides = [a for a in args or [] if "=" in a]
        if len(words) > 1:
            typer.secho(f"error: one dataset expected, got {words}", fg="red", err=True)
            raise typer.Exit(2)
        extra = as_overrides(dataset_dir=words[0] if words else None, output_dir=output, tags_file=tags)
        execute("tag_episodes", TagConfig, _tagged, overrides, print_config, extra=extra)


def _register_inspect_log(app: typer.Typer) -> None:
    @app.command("inspect-log")
    def inspect_log(
        path: Annotated[str, typer.Argument(help="A .mcap or .bag file, or a rosbag2 folder.", show_default=False)],
        draft_topic_map: Annotated[str | None, typer.Option(
            "--draft-topic-map", help="Write a draft topic map (YAML) for logs like this one.")] = None,
    ) -> None:
        """List a log's topics, message types, counts, rates, stamp jitter, gaps, joint names and image
        encodings and sizes; optionally draft a topic map from them (guesses marked CHECK)."""
        from pathlib import Path

        from eventvla.ingest.inspect import draft_topic_map as draft
        from eventvla.ingest.inspect import format_inspection
        from eventvla.ingest.inspect import inspect_log as inspect
        from eventvla.io import atomic_write_text

        with reported_errors():
            info = inspect(Path(path))
        typer.echo(format_inspection(info))
        if draft_topic_map:
            out = atomic_write_text(Path(draft_topic_map), draft(info, name=Path(draft_topic_map).stem))
            typer.echo(f"wrote a draft topic map to {out}: check the lines marked CHECK, then import with "
                       f"topic_map={out}")


def _run(cfg) -> None:
    import json

    from eventvla.ingest.errors import EXIT_REASONS
    from eventvla.ingest.importer import import_logs, rank_and_world

    report = import_logs(cfg)
    rank, world = (0, 1) if cfg.aggregate else rank_and_world(cfg)
    if report.zero_stamps:
        typer.secho(f"warning: {sum(report.zero_stamps.values())} message(s) had a zero header stamp and took their "
                    f"log time instead (per stream: {report.zero_stamps}); see zero_stamps_fallback in "
                    "import_summary.json", fg="yellow", err=True)
    verb = "would import" if report.dry_run else "imported"
    typer.echo(f"{verb} {report.episodes} episode(s), {report.frames} frames "
               f"({report.frames_dropped} dropped) from {report.logs} log(s)"
               + ("" if report.dry_run else f" into {report.output_dir}")
               + (f" (rank {rank} of {world}; when every rank is done: eventvla import-logs aggregate "
                  f"--output {cfg.output_dir})" if world > 1 else ""))
    # the result lines come last: what was lost, what was skipped, and what the exit code means
    for loss in report.losses:
        typer.secho(f"recovered with loss: {loss['source']}: {json.dumps({k: v for k, v in loss.items() if k != 'source'})}",
                    fg="yellow", err=True)
    for s in report.skipped:
        where = s["source"] + (f" (episode {s['episode']} of the log)" if s.get("episode") is not None else "")
        typer.secho(f"skipped: {where}: {s['reason']}", fg="yellow", err=True)
    if report.exit_code:
        typer.secho(f"exit code {report.exit_code}: " + EXIT_REASONS[report.exit_code], fg="yellow", err=True)
        raise typer.Exit(report.exit_code)


def _tagged(cfg) -> None:
    from collections import Counter
    from pathlib import Path

    from eventvla.ingest.tag import tag_episodes

    infos = tag_episodes(cfg)
    counts = Counter((e.task, e.condition) for e in infos)
    perturbations = sum(len(e.perturbation_frames) for e in infos)
    typer.echo(f"tagged {len(infos)} episode(s) of {cfg.output_dir or cfg.dataset_dir}: "
               + ", ".join(f"{task} {cond} {n}" for (task, cond), n in sorted(counts.items()))
               + f"; {perturbations} perturbation frame(s)")
    if not perturbations and any(e.condition == "dynamic" for e in infos):
        typer.secho("note: no perturbation frames: calibrate reports detection delays as absent "
                    "(perturbations={EPISODE:[FRAMES]} or the --tags file gives them)", fg="yellow", err=True)
    typer.echo(f"sidecar: {Path(cfg.output_dir or cfg.dataset_dir) / 'meta' / 'eventvla_episodes.jsonl'}")
