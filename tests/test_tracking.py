"""Training curves in wandb: the policy loop (train-base and finetune) and train-decoder log loss, learning rate
and gradient norm (the decoder its validation AUROC too) to an offline run read back from its own files;
a resumed training continues the same run and curve; off by default; a clear error without wandb. (The
fine-tune's curves on a lerobot-recorded dataset: tests/test_lerobot_path.py.)"""

import json
import sys
from pathlib import Path

import pytest
import torch

from eventvla.config import load_config
from eventvla.errors import UsageError
from eventvla.tracking import RUN_FILE, WandbSettings, read_offline_history, start_tracking

sys.path.insert(0, str(Path(__file__).resolve().parent / "events"))
import _decoder_fixtures as fx  # noqa: E402

OFFLINE = ["wandb.enable=true", "wandb.mode=offline", "wandb.project=eventvla-tests"]
POLICY = ["policy.device=cpu", "batch_size=4", "log_every=1", "num_workers=0", "policy.chunk_size=10"]


@pytest.fixture(autouse=True)
def _wandb_home(tmp_path, monkeypatch):
    for var in ("WANDB_CONFIG_DIR", "WANDB_CACHE_DIR", "WANDB_DATA_DIR"):  # nothing outside tmp_path
        monkeypatch.setenv(var, str(tmp_path / "wandb_home"))
    monkeypatch.delenv("WANDB_MODE", raising=False)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from eventvla.policy.synthetic import make_synthetic_dataset

    torch.set_num_threads(2)
    return make_synthetic_dataset(tmp_path_factory.mktemp("ds") / "dataset", n_static=3, n_dynamic=1, frames=24,
                                  image_size=32)


def _metrics(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_policy_training_curves_continue_in_one_offline_run_across_a_resume(dataset, tmp_path):
    pytest.importorskip("wandb")
    from eventvla.policy.train import TrainConfig, train

    base = tmp_path / "base"
    args = [*POLICY, f"dataset_dir={dataset}", f"output_dir={base}", "steps=4", "checkpoint_every=2",
            "optim.warmup_steps=1", "aux.weight=0", *OFFLINE]
    train(load_config("train_base", TrainConfig, [*args, "max_steps_per_run=2"]))
    train(load_config("train_base", TrainConfig, args))  # resumed from step 2
    rows = read_offline_history(base)
    run_id = json.loads((base / RUN_FILE).read_text())["run_id"]
    assert len(list((base / "wandb").glob("offline-run-*"))) == 2  # one folder per invocation, one run id
    assert {r["_run_id"] for r in rows} == {run_id}
    assert [r["_step"] for r in rows] == [1, 2, 3, 4]  # the curve continues where the checkpoint left it
    logged = _metrics(base)
    for row, line in zip(rows, logged, strict=True):
        assert row["train/loss"] == pytest.approx(line["loss"]) and row["train/lr"] == pytest.approx(line["lr"])
        assert row["train/grad_norm"] == pytest.approx(line["grad_norm"]) and line["grad_norm"] > 0


def test_decoder_curves_and_validation_auroc_continue_across_a_resume(tmp_path):
    pytest.importorskip("wandb")
    from eventvla.events.decoder import DecoderConfig
    from eventvla.events.train import TrainDecoderConfig, train_decoder

    events = fx.build(tmp_path / "events", fx.episodes_spec(n_static=3, n_dynamic=3, num_frames=24))
    out = tmp_path / "decoder"

    def cfg(**kw):
        return TrainDecoderConfig(events_dir=str(events), output_dir=str(out), steps=20, batch_size=32, eval_every=10,
                                  checkpoint_every=10, log_every=5, reaction_delay_s=fx.REACT / 30, progress=False,
                                  decoder=DecoderConfig(pool_grid=0, d_model=16, n_heads=2, n_layers=1),
                                  wandb=WandbSettings(enable=True, mode="offline", project="eventvla-tests"), **kw)

    assert train_decoder(cfg(max_steps_per_run=10))["complete"] is False
    final = train_decoder(cfg())
    rows = read_offline_history(out)
    assert len({r["_run_id"] for r in rows}) == 1
    train_steps = [r["_step"] for r in rows if "train/loss" in r]
    assert train_steps == [5, 10, 15, 20]
    assert all(r["train/grad_norm"] > 0 and r["train/lr"] > 0 for r in rows if "train/loss" in r)
    evals = {r["_step"]: r for r in rows if "eval/auroc_event_vs_static" in r}
    assert sorted(evals) == [10, 20]
    assert evals[20]["eval/auroc_event_vs_static"] == pytest.approx(final["auroc_event_vs_static"])


def test_off_by_default_and_clear_errors(tmp_path, monkeypatch):
    from eventvla.events.train import TrainDecoderConfig
    from eventvla.policy.train import TrainConfig

    for name, schema in (("train_base", TrainConfig), ("finetune", TrainConfig), ("train_decoder", TrainDecoderConfig)):
        assert load_config(name, schema).wandb.enable is False
        assert load_config(name, schema, OFFLINE).wandb.mode == "offline"  # lerobot's keys
    tracker = start_tracking(WandbSettings(), tmp_path / "off", {}, job="finetune")
    tracker.log({"train/loss": 1.0}, step=1)
    tracker.finish()
    assert not (tmp_path / "off").exists()  # nothing written, wandb not needed
    with pytest.raises(UsageError, match="wandb.mode='cloud'"):
        start_tracking(WandbSettings(enable=True, mode="cloud"), tmp_path / "x", {}, job="finetune")
    monkeypatch.setitem(sys.modules, "wandb", None)  # as if the extra were not installed
    with pytest.raises(UsageError, match=r"pip install 'eventvla\[wandb\]'"):
        start_tracking(WandbSettings(enable=True, mode="offline"), tmp_path / "x", {}, job="finetune")
