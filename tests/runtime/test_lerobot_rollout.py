"""``lerobot-rollout`` drives the MuJoCo world with an eventvla policy and bundle, end to end, on the CPU.

The command line is the documented one (README and docs/deployment.md, "lerobot-rollout"): eventvla's strategy, sim robot and
exported policy, once with the event engine on the bundle's estimator and once with lerobot's own RTC
engine. Both write ``rollout.json`` with the episode outcome and the accounting. (Here, beside the
runtime's fixtures: the run folder with a tiny policy and its bundle is built once per session.)
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from eventvla.policy.adapter import (
    LEROBOT_POLICY_TYPE,
    PolicyCheckpointError,
    export_lerobot_checkpoint,
    handle_for_lerobot_policy,
    load_policy,
)
from eventvla.sim.scene import INSTRUCTIONS

INSTRUCTION = INSTRUCTIONS["pick_place"]  # what the policies of the sim presets are trained on


@pytest.fixture(scope="session")
def lerobot_policy(run_dir):
    return export_lerobot_checkpoint(run_dir / "finetune" / "final", run_dir / "lerobot_policy")


def _rollout_command() -> list[str]:
    """``lerobot-rollout`` where the plugin distribution is installed, else the equivalent module."""
    exe = Path(sys.executable).parent / "lerobot-rollout"
    from importlib import metadata

    try:
        metadata.distribution("lerobot_strategy_eventvla")
    except metadata.PackageNotFoundError:
        return [sys.executable, "-m", "eventvla.lerobot_plugin"]
    return [str(exe)] if exe.is_file() else [shutil.which("lerobot-rollout") or "lerobot-rollout"]


def rollout(out: Path, policy: Path, engine_args: list[str], seed: int = 0, time_limit_s: float = 2.0,
            condition: str = "dynamic", timeout: float = 300, image_args: tuple[str, ...] = ("--robot.world.image_size=64",),
            task: str = "pick_place") -> dict:
    args = [*_rollout_command(), "--strategy.type=eventvla", f"--strategy.output_dir={out}",
            f"--policy.path={policy}", "--device=cpu", "--robot.type=eventvla_sim", f"--robot.world.task={task}",
            f"--robot.world.condition={condition}", f"--robot.world.seed={seed}", *image_args,
            f"--robot.world.time_limit_s={time_limit_s}",
            f"--task={INSTRUCTIONS[task]}", "--fps=30", "--play_sounds=false", "--status_interval_s=0", *engine_args]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", "OMP_NUM_THREADS": "2",
           "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    res = subprocess.run(args, capture_output=True, text=True, env=env, timeout=timeout)
    assert res.returncode == 0, res.stderr[-4000:]
    return json.loads((out / "rollout.json").read_text())


def event_args(run_dir: Path, clock: str = "sim", task: str = "pick_place") -> list[str]:
    return ["--inference.type=event", f"--inference.bundle={run_dir / 'bundle'}",
            f"--inference.bundle_task={task}", f"--inference.clock={clock}",
            f"--inference.accounting_path={run_dir / 'rollout_event_accounting.json'}"]


RTC_ARGS = ["--inference.type=rtc", "--inference.rtc.execution_horizon=10"]


def test_event_config_refuses_another_strategy_and_a_missing_bundle(monkeypatch):
    from eventvla.errors import InputError
    from eventvla.lerobot_plugin.engine import EventInferenceConfig

    monkeypatch.setattr(sys, "argv", ["lerobot-rollout", "--inference.type=event", "--strategy.type=base"])
    with pytest.raises(InputError, match="needs --strategy.type=eventvla"):
        EventInferenceConfig(bundle="runs/x/bundle")
    monkeypatch.setattr(sys, "argv", ["lerobot-rollout", "--inference.type=event", "--strategy.type=eventvla"])
    assert EventInferenceConfig(bundle="runs/x/bundle").type == "event"
    with pytest.raises(InputError, match="needs --inference.bundle"):
        EventInferenceConfig()
    assert EventInferenceConfig(bundle="runs/x/bundle", trigger="featdist").trigger == "featdist"
    with pytest.raises(InputError, match="--inference.trigger='psychic'"):
        EventInferenceConfig(bundle="runs/x/bundle", trigger="psychic")
    with pytest.raises(InputError, match="--inference.threads=-1"):
        EventInferenceConfig(bundle="runs/x/bundle", threads=-1)


def test_exported_policy_names_its_type_and_sizes(lerobot_policy):
    config = json.loads((lerobot_policy / "config.json").read_text())
    assert config["type"] == LEROBOT_POLICY_TYPE
    assert json.loads(config["eventvla_variant"])["vlm"]["width"] == 64  # the tiny sizes, not the stock ones
    assert (lerobot_policy / "tokenizer" / "tokenizer.json").is_file()


def test_lerobot_loads_the_exported_policy_with_its_sizes_and_weights(run_dir, lerobot_policy):
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    import eventvla.lerobot_plugin  # noqa: F401  (what lerobot-rollout imports first)

    config = PreTrainedConfig.from_pretrained(str(lerobot_policy))
    config.pretrained_path = lerobot_policy
    loaded = get_policy_class(config.type).from_pretrained(str(lerobot_policy), config=config)
    handle = handle_for_lerobot_policy(loaded, lerobot_policy)
    reference = load_policy(run_dir / "finetune" / "final", device="cpu")
    assert handle.num_parameters() == reference.num_parameters() < 1_000_000
    g = torch.Generator().manual_seed(0)
    frame = {**{c: torch.rand(3, 64, 64, generator=g) for c in reference.cameras},
             "observation.state": torch.zeros(4), "task": INSTRUCTION}
    a = handle.predict_chunk(handle.make_batch([frame]), handle.flow_noise([5]))
    b = reference.predict_chunk(reference.make_batch([frame]), reference.flow_noise([5]))
    assert torch.equal(a.actions, b.actions) and torch.equal(a.features, b.features)


def test_lerobot_refuses_an_exported_policy_with_a_weight_missing(lerobot_policy, tmp_path):
    # lerobot's loader skips the random init for this type (every weight is loaded right after), so a
    # missing weight must fail, naming the file, instead of leaving uninitialised memory in the policy.
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class
    from safetensors.torch import load_file, save_file

    import eventvla.lerobot_plugin  # noqa: F401

    broken = tmp_path / "broken"
    shutil.copytree(lerobot_policy, broken)
    state = load_file(str(broken / "model.safetensors"))
    dropped = sorted(state)[0]
    save_file({k: v for k, v in state.items() if k != dropped}, str(broken / "model.safetensors"))
    config = PreTrainedConfig.from_pretrained(str(broken))
    with pytest.raises(PolicyCheckpointError, match=r"model\.safetensors: 1 weights missing"):
        get_policy_class(config.type).from_pretrained(str(broken), config=config)


def test_event_engine_runs_an_episode_and_writes_outcome_and_accounting(run_dir, lerobot_policy, tmp_path):
    record = rollout(tmp_path / "event", lerobot_policy, event_args(run_dir))
    assert record["engine"] == "event"
    outcome, acc = record["outcome"], record["accounting"]
    assert outcome["done"] and outcome["ticks"] == 60 and set(outcome["stages"]) == {"pick", "avoid", "place", "full"}
    summary = acc["summary"]
    assert acc["source"] == "eventvla.runtime" and summary["ticks"] == 60
    assert summary["causes"]["initial"] == 1 and sum(summary["causes"].values()) == summary["inferences"] >= 2
    # sim clock: the first chunk joins d ticks after the first tick, and every chunk on time
    assert outcome["initial_wait_ticks"] == summary["initial_wait_ticks"] == acc["chunks"][0]["delay_steps"]
    assert summary["deadline_misses"] == 0 and summary["estimator_evaluations"] > 0
    assert json.loads((run_dir / "rollout_event_accounting.json").read_text())["summary"] == summary


@pytest.mark.slow  # a second 2 s episode (15 s); the fast suite covers the option (config test) and the trigger
def test_event_engine_runs_the_featdist_trigger(run_dir, lerobot_policy, tmp_path):  # (test_api featdist test)
    accounting = tmp_path / "featdist_accounting.json"
    args = [*event_args(run_dir)[:-1], f"--inference.accounting_path={accounting}", "--inference.trigger=featdist"]
    record = rollout(tmp_path / "featdist", lerobot_policy, args)
    assert record["accounting"]["summary"]["estimator_evaluations"] > 0
    assert json.loads(accounting.read_text())["threshold"] == pytest.approx(0.3)  # featdist's, not the decoder's 0.075


@pytest.mark.slow  # the second engine's 2 s episode (15 s); the fast suite runs the event engine's
def test_lerobots_rtc_engine_runs_beside_it(lerobot_policy, tmp_path):
    record = rollout(tmp_path / "rtc", lerobot_policy, RTC_ARGS)
    assert record["engine"] == "rtc"
    assert record["outcome"]["done"] and record["outcome"]["ticks"] == 60
    assert record["accounting"]["summary"]["inferences"] >= 1


@pytest.mark.slow
@pytest.mark.parametrize("engine", ["event", "rtc"])
def test_a_full_episode_per_engine(run_dir, lerobot_policy, tmp_path, engine):
    args = event_args(run_dir, clock="wall") if engine == "event" else RTC_ARGS
    record = rollout(tmp_path / engine, lerobot_policy, args, seed=3, time_limit_s=12.0, timeout=900)
    outcome, summary = record["outcome"], record["accounting"]["summary"]
    assert outcome["done"] and outcome["ticks"] == 360 and outcome["starved_ticks"] == 0
    # wall clock: lerobot's loop paces 30 Hz, so the 12 s episode takes about 12 s
    assert 10.0 < record["wall_s"] < 60.0
    assert summary["inferences"] >= 360 // 50
    if engine == "event":
        assert summary["causes"]["initial"] == 1 and summary["ticks"] == 360


def test_the_event_engine_holds_after_the_runtime_stops_safely(run_dir, lerobot_policy, tmp_path, monkeypatch):
    """Chunks that keep coming back NaN: the runtime stops after three, and the engine holds (lerobot's
    hold, no action) on every later tick instead of raising into lerobot's loop."""
    import numpy as np
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    import eventvla.lerobot_plugin  # noqa: F401
    from eventvla.lerobot_plugin.engine import EventInferenceConfig, EventInferenceEngine
    from eventvla.runtime.loop import ChunkResult

    monkeypatch.setattr(sys, "argv", ["lerobot-rollout", "--inference.type=event", "--strategy.type=eventvla"])
    config = PreTrainedConfig.from_pretrained(str(lerobot_policy))
    config.pretrained_path = lerobot_policy
    policy = get_policy_class(config.type).from_pretrained(str(lerobot_policy), config=config)
    accounting = tmp_path / "accounting.json"
    holds = []
    engine = EventInferenceEngine(EventInferenceConfig(bundle=str(run_dir / "bundle"), bundle_task="pick_place",
                                                       clock="sim", accounting_path=str(accounting)),
                                  policy, INSTRUCTION, ["x", "y", "z", "gripper"], hold=lambda: holds.append(1))
    engine.controller.runtime.policy_fn = lambda request: ChunkResult(np.full((50, 4), np.nan, np.float32))
    frame = {**{c: torch.rand(3, 64, 64) for c in engine.handle.cameras}, "observation.state": np.zeros(4, np.float32)}
    actions = [engine.get_action(frame) for _ in range(40)]
    assert all(a is None for a in actions) and len(holds) == 40  # nothing executed, lerobot held every tick
    assert engine.stopped and "3 inferences in a row rejected" in engine.stopped
    written = json.loads(accounting.read_text())
    assert written["stopped"] == engine.stopped and written["summary"]["rejected_chunks"] == 3
    assert written["summary"]["ticks"] < 40  # the runtime ticked until it stopped, then the engine held alone


#: Five seeds a setting (dynamic 1007 and static 1013 parted ways on the default run before the threads flag).
SAME_RUN_SEEDS = {"static_obstacle": range(1009, 1014), "dynamic_obstacle": range(1003, 1008),
                  "moving_target": range(1000, 1005), "moving_target_static": range(1000, 1005)}


@pytest.fixture(scope="module")
def upsampling_policy(upsampling_run_dir):
    return export_lerobot_checkpoint(upsampling_run_dir / "finetune" / "final", upsampling_run_dir / "lerobot_policy")


@pytest.mark.slow  # five full-length lerobot-rollout episodes a setting (3.5-4 min on 2 cores): make test-slow
@pytest.mark.parametrize("setting", list(SAME_RUN_SEEDS))
def test_the_rollout_and_the_replay_give_the_same_run(upsampling_run_dir, upsampling_policy, tmp_path, setting):
    """Five seeds of a setting, one bundle and policy through ``lerobot-rollout`` with the README's flags
    (the robot rendering at 128 px and delivering the images as recorded at 64 px, the engine seeded
    like the trial, simulated time, one torch thread) and through ``eventvla replay``'s runner, over the
    full 12 s episode: the same chunk starts and causes, scores and commands to the last recorded digit.
    The policy resizes to 84 px, where torch's thread count changes the last bits (the rollout process
    runs 2 OpenMP threads: ``--inference.threads=1`` must make it the replay's one)."""
    from eventvla.io import rounded
    from eventvla.sim.closed_loop import Replayer
    from eventvla.sim.methods import SETTINGS

    task, condition = SETTINGS[setting]
    replayer = Replayer(upsampling_run_dir / "bundle", upsampling_run_dir / "finetune" / "final", render_size=128)
    for seed in SAME_RUN_SEEDS[setting]:
        record = rollout(tmp_path / f"same_{seed}", upsampling_policy,
                         [*event_args(upsampling_run_dir, task=task), f"--inference.seed={seed}", "--inference.threads=1"],
                         seed=seed, time_limit_s=12.0, condition=condition, task=task, timeout=600,
                         image_args=("--robot.world.image_size=128", "--robot.image_size=64"))
        trial = replayer.run_trial("event", setting, 0, seed=seed, time_limit_s=12.0)
        chunks = record["accounting"]["chunks"]
        assert len(chunks) >= 2 and [(c["start_tick"], c["cause"]) for c in chunks] == \
            [(c["start_tick"], c["cause"]) for c in trial["chunks"]], seed
        assert len(record["outcome"]["actions"]) == len(trial["actions"]) == trial["steps"] > 90
        # the record's rounding on both sides: equal floats give equal digits (a last-bit difference
        # flips the 6th digit of some of the 4 x 360 commands)
        assert rounded(record["outcome"]["actions"]) == trial["actions"], seed
        assert rounded([t["score"] for t in record["accounting"]["ticks"]]) == trial["ticks"]["score"], seed
        assert record["outcome"]["stages"] == trial["stages"]
        assert [(p["kind"], round(p["t"], 4)) for p in record["outcome"]["perturbations"]] == \
            [(p["kind"], round(p["t"], 4)) for p in trial["perturbations"]]
