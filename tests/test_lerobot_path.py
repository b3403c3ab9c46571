"""The LeRobot-dataset path, end to end through the CLI: a dataset lerobot's own API wrote as lerobot-record
writes one (6 joints, cameras ``laptop`` and ``phone``, no sidecar), tagged with ``eventvla tag-episodes``,
then train-base, finetune, build-events, train-decoder, calibrate and export at tiny size; and the README's
tag-episodes command as written, through bash (both slow: 30 to 90 s on 2 shared cores; the fast
tag-episodes tests are tests/ingest/test_tag.py)."""

import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from eventvla.cli import app

sys.path.insert(0, str(Path(__file__).resolve().parent / "ingest"))
from lerobot_recorded import CAMERAS, JOINTS, record_dataset  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

# the curves go to offline wandb runs where the extra is installed (tools/bootstrap.sh installs it)
OFFLINE = (["wandb.enable=true", "wandb.mode=offline", "wandb.project=eventvla-tests"]
           if importlib.util.find_spec("wandb") else [])
POLICY = ["policy.device=cpu", "policy.chunk_size=10", "policy.num_inference_steps=2", "batch_size=8", "log_every=1", "num_workers=0"]


def _ok(args: list[str]) -> str:
    import time

    t0 = time.perf_counter()
    res = CliRunner().invoke(app, [str(a) for a in args])
    print(f"{args[0]}: {time.perf_counter() - t0:.1f} s")
    assert res.exit_code == 0, f"{args[0]}: {res.output}\n{res.exception!r}"
    return res.output


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """The whole path on one recorded dataset (the module's tests read its outputs); the fine-tune and the
    decoder log their curves to offline wandb runs."""
    root = tmp_path_factory.mktemp("lerobot_path")
    mp = pytest.MonkeyPatch()
    for var in ("WANDB_CONFIG_DIR", "WANDB_CACHE_DIR", "WANDB_DATA_DIR"):
        mp.setenv(var, str(root / "wandb_home"))
    # lerobot-record's default: the cameras as videos (AV1 mp4)
    dataset = record_dataset(root / "dataset", episodes=6, frames=36, moved=(4, 5), use_videos=True)
    out = {"root": root, "dataset": dataset}
    out["tag"] = _ok(["tag-episodes", dataset, "static=[0-3]", "match={moves: dynamic}", "task=bin_pick",
                      "perturbations={4: [18]}"])
    _ok(["train-base", "-o", root / "base", f"dataset_dir={dataset}", *POLICY, "steps=4", "aux.weight=0"])
    _ok(["finetune", "-o", root / "finetune", f"dataset_dir={dataset}", f"init_from={root / 'base'}", *POLICY,
         "steps=3", "lora.r=4", "lora.alpha=8", *OFFLINE])
    _ok(["build-events", "--dataset", dataset, "--policy", root / "finetune/final", "--output", root / "events",
         "delay_steps=3", "batch_size=16"])
    _ok(["train-decoder", "--events", root / "events", "--output", root / "decoder", "steps=6", "eval_every=3",
         "checkpoint_every=3", "decoder.d_model=16", "decoder.n_layers=1", "batch_size=32", "val_fraction=0.4",
         "log_every=2", *OFFLINE])
    out["calibrate"] = _ok(["calibrate", "--decoder", root / "decoder", "--output", root / "calibration",
                            "--thresholds", root / "thresholds.json"])
    _ok(["export", "--policy", root / "finetune/final", "--decoder", root / "decoder", "--thresholds",
         root / "thresholds.json", "--output", root / "bundle", "scheduler.horizon=10", "scheduler.delay_steps=3"])
    mp.undo()
    return out


@pytest.mark.slow
def test_a_lerobot_recorded_dataset_runs_every_stage(run):
    root = run["root"]
    meta = json.loads((root / "finetune/final/eventvla.json").read_text())
    assert meta["cameras"] == [f"observation.images.{c}" for c in sorted(CAMERAS)]
    assert meta["state_dim"] == meta["action_dim"] == len(JOINTS) == 6
    assert meta["training"]["train_episodes"] == [0, 1, 2, 3]  # the static episodes the tags name
    manifest = json.loads((root / "events/manifest.json").read_text())
    assert manifest["num_episodes"] == 6 and manifest["cameras"] == meta["cameras"]
    thresholds = json.loads((root / "thresholds.json").read_text())
    assert list(thresholds["tasks"]) == ["bin_pick"]
    bundle = json.loads((root / "bundle/bundle.json").read_text())
    assert list(bundle["thresholds"]["tasks"]) == ["bin_pick"] and (root / "bundle/estimator.pt").is_file()


@pytest.mark.slow
def test_the_fine_tune_and_the_decoder_curves_are_in_their_offline_wandb_runs(run):
    pytest.importorskip("wandb")
    from eventvla.tracking import read_offline_history

    finetune = read_offline_history(run["root"] / "finetune")
    assert [r["_step"] for r in finetune] == [1, 2, 3]
    assert all({"train/loss", "train/lr", "train/grad_norm"} <= set(r) for r in finetune)
    decoder = read_offline_history(run["root"] / "decoder")
    assert [r["_step"] for r in decoder if "train/loss" in r] == [2, 4, 6]
    assert [r["_step"] for r in decoder if "eval/auroc_event_vs_static" in r] == [3, 6]


@pytest.mark.slow
def test_the_readmes_tag_episodes_command_runs_as_written(tmp_path):
    """A new user's first command on a dataset lerobot-record wrote: the README's line, through bash."""
    from eventvla.episodes import read_episode_infos

    line = re.search(r"^eventvla tag-episodes (?:.*\\\n)*.*$", (REPO / "README.md").read_text(), flags=re.M).group(0)
    source = record_dataset(tmp_path / "so100", episodes=8, frames=80, moved=(6, 7), size=8)
    command = (line.replace("~/.cache/huggingface/lerobot/<user>/<dataset>", str(source))
               .replace("runs/lab/dataset", str(tmp_path / "dataset")))
    assert str(source) in command, line
    env = {**os.environ, "PATH": f"{REPO / '.venv/bin'}{os.pathsep}{os.environ['PATH']}"}
    res = subprocess.run(["bash", "-c", command], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and "Traceback" not in res.stderr, res.stdout + res.stderr[-3000:]
    infos = read_episode_infos(tmp_path / "dataset")
    assert [e.condition for e in infos] == ["static"] * 6 + ["dynamic"] * 2 and {e.task for e in infos} == {"pick_place"}
    assert infos[6].perturbation_frames == (45,) and infos[7].perturbation_frames == (30, 70)
