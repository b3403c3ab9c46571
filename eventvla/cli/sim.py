"""``eventvla sim``: the embedded MuJoCo world: record teleop logs, render teleop videos."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from eventvla.cli.common import Overrides, PrintConfig, as_overrides, execute, register_schema

Output = Annotated[Path | None, typer.Option("--output", "-o", help="Output directory (sets output_dir).")]


def register(app: typer.Typer) -> None:
    sim = typer.Typer(help="The embedded MuJoCo world (gantry + gripper, cube, plate, operator's hand): "
                      "record scripted teleop logs, render videos.", no_args_is_help=True)
    app.add_typer(sim, name="sim")
    register_schema("sim_record", "eventvla.sim.record:RecordConfig", argv=("sim", "record"))
    register_schema("sim_video", "eventvla.sim.video:VideoConfig", argv=("sim", "video"))

    @sim.command("record")
    def record(output: Output = None, overrides: Overrides = None, print_config: PrintConfig = False) -> None:
        """Record scripted teleop episodes as ROS 2 MCAP and/or ROS 1 bags (data/README.md section 1).

        Files go to <output_dir>/<task>/<condition>/ep<seed:06d>.mcap|.bag; a rerun skips complete
        files. Keys: task=pick_place|moving_target|all, condition=static|dynamic|all,
        episodes.static=N episodes.dynamic=N (episodes.distractor_static=N episodes.distractor_dynamic=N:
        more with distractors, scene changes that need no reaction), seed=S, format=mcap|bag|both,
        image_size=128, workers=2;
        presets: sim_preset=base_corpus | tiny. Example:
        eventvla sim record task=pick_place condition=dynamic episodes.dynamic=4 format=both
        """
        from eventvla.sim.record import RecordConfig
        from eventvla.sim.record import record as run

        def report(cfg):
            summary = run(cfg)
            typer.echo(f"{summary['recorded']} recorded, {summary['skipped']} skipped in {summary['wall_s']:.1f} s"
                       + (f" ({summary['realtime_factor']:.1f}x real time)" if summary["realtime_factor"] else ""))
            for task, conds in summary["success"].items():
                for cond, cell in conds.items():
                    typer.echo(f"  {task:14s} {cond:12s} success {cell['success']}/{cell['episodes']}")
            typer.echo(f"summary: {Path(cfg.output_dir) / 'record_summary.json'}")

        execute("sim_record", RecordConfig, report, overrides, print_config,
                extra=as_overrides(output_dir=output))

    @sim.command("video")
    def video(output: Output = None, overrides: Overrides = None, print_config: PrintConfig = False) -> None:
        """Render one scripted teleop episode per task and condition as mp4 (scene | wrist camera).

        Keys: task=..|all, condition=..|all, seed=S, image_size=256, wrist=true. Example:
        eventvla sim video -o runs/sim/videos seed=3
        """
        from eventvla.sim.video import VideoConfig, render_videos

        def report(cfg):
            for path in render_videos(cfg):
                typer.echo(str(path))

        execute("sim_video", VideoConfig, report, overrides, print_config,
                extra=as_overrides(output_dir=output))
