"""``eventvla replay``, ``eventvla benchmark``, ``eventvla replay-log``: the policy and the bundle in the
MuJoCo world (closed loop, simulated inference delay) and on recorded episodes (open loop).

Usage:
    eventvla replay --bundle runs/sim/bundle --policy runs/sim/finetune/final method=event \
        setting=dynamic_obstacle trials=5 video.enabled=true
    eventvla benchmark run_dir=runs/sim trials=20 workers=2
    eventvla replay-log --bundle runs/sim/bundle --dataset runs/sim/dataset episode=41
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from eventvla.cli.common import Overrides, PrintConfig, as_overrides, execute, register_schema

Bundle = Annotated[str | None, typer.Option("--bundle", "-b", help="Bundle folder (sets bundle_dir; "
                                            "default <run_dir>/bundle).")]
Policy = Annotated[str | None, typer.Option("--policy", "-p", help="Fine-tuned policy checkpoint (sets policy_dir; "
                                            "default <run_dir>/finetune/final).")]
Output = Annotated[Path | None, typer.Option("--output", "-o", help="Output directory (sets output_dir).")]


def _pct(cell: dict, stage: str) -> str:
    return f"{cell[stage]['success']}/{cell['trials']}"


def register(app: typer.Typer) -> None:
    register_schema("replay", "eventvla.sim.replay:ReplayConfig", argv=("replay",))
    register_schema("benchmark", "eventvla.sim.benchmark:BenchmarkConfig", argv=("benchmark",))
    register_schema("replay_log", "eventvla.events.openloop:ReplayLogConfig", argv=("replay-log",))

    from eventvla.sim.methods import (  # the one list of methods and settings (help text included)
        METHODS,
        SETTINGS,
    )

    names = {"methods": " | ".join(METHODS), "settings": " | ".join(SETTINGS)}

    def with_names(fn):
        fn.__doc__ = fn.__doc__.format(**names)
        return fn

    _register_replay(app, with_names)
    _register_benchmark(app, with_names)
    _register_replay_log(app)


def _register_replay(app: typer.Typer, with_names) -> None:
    @app.command("replay")
    @with_names
    def replay(bundle: Bundle = None, policy: Policy = None, output: Output = None,
               print_config: PrintConfig = False, overrides: Overrides = None) -> None:
        """Closed-loop replay: N seeded trials of one method in one setting, in simulated time.

        The policy runs at the simulated inference delay d (the world keeps moving while it "thinks"),
        the bundle's estimator at its rate, the world's perturbation protocol reacts to the robot.
        Writes trials/<method>/<setting>/trial_<i>.json (stages, accounting, actions, smoothness),
        summary.json and, with video.enabled=true, videos/...mp4 (scene camera + event-score strip).
        Keys: method={methods},
        setting={settings} (the distractor_* settings: the static ones with scene changes that need no
        reaction), chunk_source=policy|expert (expert: the scripted teleoperator plans every chunk from the scene
        at the request, isolating the scheduler from the policy), trials=N seed=S time_limit_s=12
        delay_steps=D latency.kind=fixed|jitter|spikes|trace. A rerun skips finished trials. Exit code 5
        when a trial's runtime stopped safely (repeated inference failures); its record is written.
        """
        from eventvla.sim.replay import ReplayConfig
        from eventvla.sim.replay import replay as run

        def report(cfg: ReplayConfig) -> None:
            s = run(cfg)
            typer.echo(f"{cfg.method} / {cfg.setting} ({cfg.chunk_source} chunks): " + ", ".join(
                f"{st} {_pct(s, st)}" for st in ("pick", "avoid", "place", "full"))
                + f"; {s['inferences']:.1f} inferences, {s['events']:.1f} events per trial")
            typer.echo(f"summary: {Path(cfg.output_dir) / 'summary.json'}")
            stopped = [t for t in s["per_trial"] if t["stopped"]]
            if stopped:
                from eventvla.errors import RuntimeStoppedError

                raise RuntimeStoppedError(f"the runtime stopped safely in {len(stopped)} of {len(s['per_trial'])} "
                                          f"trials (the robot held its last command); trial {stopped[0]['trial']}: "
                                          f"{stopped[0]['stopped']}")

        execute("replay", ReplayConfig, report, overrides, print_config,
                extra=as_overrides(bundle_dir=bundle, policy_dir=policy, output_dir=output))


def _register_benchmark(app: typer.Typer, with_names) -> None:
    @app.command("benchmark")
    @with_names
    def benchmark(bundle: Bundle = None, policy: Policy = None, output: Output = None,
                  print_config: PrintConfig = False, overrides: Overrides = None) -> None:
        """The paper's comparison in simulation: every method x setting x trial (resumable, parallel).

        Writes table2.csv|md (Task 1 stage-wise and full-task success, static and dynamic obstacle),
        task2.csv|md (moving target), smoothness.csv|md (jerk, transition jumps, executed actions per
        chunk), results.json, figures/aggregate.png and figures/execution_horizon.png. Keys:
        methods=[a,b,...] (of {methods}), settings=[a,b,...] (of {settings}),
        chunk_source=policy|expert trials=20 workers=2 seed=S time_limit_s=12;
        robustness.latencies=[fixed,jitter,spikes] adds the robustness table (robustness.md: success,
        starved ticks, deadline misses, largest command jump per latency model). Same seeds give the same
        tables on any machine (simulated time). A finished output of the same config is left as it is;
        other methods or settings on it run only their missing trials.

        \b
        Examples:
          eventvla benchmark run_dir=runs/sim methods=[event,gap5] settings=[dynamic_obstacle] trials=4
          eventvla benchmark run_dir=runs/sim chunk_source=expert trials=10 output_dir=runs/sim/benchmark_expert
        """
        from eventvla.sim.benchmark import BenchmarkConfig
        from eventvla.sim.benchmark import benchmark as run

        def report(cfg: BenchmarkConfig) -> None:
            results = run(cfg)
            out = Path(cfg.output_dir)
            for name in ("table2", "task2"):
                if (out / f"{name}.md").is_file():
                    typer.echo((out / f"{name}.md").read_text())
            typer.echo(f"results: {out / 'results.json'} ({len(results['methods'])} methods x "
                       f"{len(results['settings'])} settings x {results['trials']} trials)")

        execute("benchmark", BenchmarkConfig, report, overrides, print_config,
                extra=as_overrides(bundle_dir=bundle, policy_dir=policy, output_dir=output))


def _register_replay_log(app: typer.Typer) -> None:
    @app.command("replay-log")
    def replay_log(bundle: Bundle = None,
                   dataset: Annotated[str | None, typer.Option("--dataset", "-d", help="LeRobot dataset folder "
                                                               "(sets dataset_dir).")] = None,
                   output: Output = None, print_config: PrintConfig = False, overrides: Overrides = None) -> None:
        """Open-loop replay of a recorded episode through the bundle: where the estimator fires.

        Plays a dataset episode back unchanged and runs the event scheduler on it (estimator at its
        rate, two consecutive scores over the task's threshold -> trigger). Writes
        episode_<i>.json (scores, triggers, perturbations and each one's detection delay) and
        episode_<i>.png (score, threshold, trigger and perturbation marks). Keys: episode=I
        (default: the first dynamic one), threshold_task=pick_place.

        \b
        Example:
          eventvla replay-log run_dir=runs/sim episode=41
        """
        from eventvla.events.openloop import ReplayLogConfig
        from eventvla.events.openloop import replay_log as run

        def report(cfg: ReplayLogConfig) -> None:
            doc = run(cfg)
            typer.echo(f"episode {doc['episode']}: {len(doc['triggers'])} triggers, {doc['detected']}/"
                       f"{len(doc['perturbations'])} perturbations detected within {cfg.match_window_s} s, "
                       f"{doc['unmatched_triggers']} unmatched triggers")
            typer.echo(f"wrote {Path(cfg.output_dir)}/episode_{doc['episode']:06d}.json|png")

        execute("replay_log", ReplayLogConfig, report, overrides, print_config,
                extra=as_overrides(bundle_dir=bundle, dataset_dir=dataset, output_dir=output))
