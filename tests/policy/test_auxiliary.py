"""The privileged auxiliary loss (eventvla.policy.auxiliary) in train-base: trained through the vision
tokens, resumable, off with a message without the feature, and never part of the saved policy."""

import json

import pytest
import torch
from safetensors import safe_open

from eventvla.config import load_config
from eventvla.keys import ENV_STATE
from eventvla.policy.train import TrainConfig, train

FAST = ["policy.device=cpu", "batch_size=4", "log_every=1", "num_workers=0", "episodes=all",
        "optim.lr=3e-3", "optim.warmup_steps=1"]


@pytest.fixture(scope="module")
def env_dataset(tmp_path_factory):
    from eventvla.policy.synthetic import make_synthetic_dataset

    torch.set_num_threads(2)
    return make_synthetic_dataset(tmp_path_factory.mktemp("env") / "dataset", n_static=3, n_dynamic=1, frames=40,
                                  environment_state=True)


def _metrics(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def _keys(final):
    with safe_open(str(final / "model.safetensors"), "pt") as f:
        return set(f.keys())


def test_the_head_learns_the_scene_state_through_the_vision_tokens_and_is_not_saved(env_dataset, tmp_path):
    args = [*FAST, f"dataset_dir={env_dataset}", "steps=12", "checkpoint_every=6", "aux.weight=1.0"]
    with_aux = tmp_path / "aux"
    stopped = train(load_config("train_base", TrainConfig, [*args, f"output_dir={with_aux}", "max_steps_per_run=6"]))
    assert (stopped / "aux_head.safetensors").is_file()  # the resumable checkpoint keeps the head
    final = train(load_config("train_base", TrainConfig, [*args, f"output_dir={with_aux}"]))
    metrics = _metrics(with_aux)
    assert [m["step"] for m in metrics] == list(range(1, 13))
    aux = [m["aux_loss"] for m in metrics]
    assert sum(aux[-3:]) < sum(aux[:3])  # standardised targets: starts near 1, goes down
    training = json.loads((final / "eventvla.json").read_text())["training"]
    assert training["aux"]["feature"] == ENV_STATE and training["aux"]["names"] == ["target_x", "target_y"]
    assert training["resumed_from_step"] == 6

    plain = tmp_path / "plain"
    final_plain = train(load_config("train_base", TrainConfig, [*FAST, f"dataset_dir={env_dataset}", "steps=1",
                                                                 "checkpoint_every=1", f"output_dir={plain}"]))
    # the same tensors as a policy trained without the head: nothing of it reaches the checkpoint
    assert _keys(final) == _keys(final_plain)
    meta = json.loads((final / "eventvla.json").read_text())
    assert training["total_parameters"] == json.loads((final_plain / "eventvla.json").read_text())["training"]["total_parameters"]
    assert ENV_STATE not in meta["features"]  # not a policy input
    # and the vision encoder moved: the aux gradient reaches the tokens (lr 3e-3 over 12 steps)
    with safe_open(str(final / "model.safetensors"), "pt") as a, safe_open(str(final_plain / "model.safetensors"), "pt") as b:
        name = next(k for k in a.keys() if "vision_tower" in k and k.endswith("weight"))  # noqa: SIM118 (not a dict)
        assert not torch.equal(a.get_tensor(name), b.get_tensor(name))


def test_without_the_feature_the_loss_is_off_with_a_message(tmp_path, capsys):
    from eventvla.policy.synthetic import make_synthetic_dataset

    root = make_synthetic_dataset(tmp_path / "plain", n_static=2, n_dynamic=0, frames=30)
    final = train(load_config("train_base", TrainConfig, [*FAST, f"dataset_dir={root}", "steps=1", "checkpoint_every=1",
                                                          f"output_dir={tmp_path / 'r'}", "aux.weight=0.5"]))
    out = capsys.readouterr()
    assert f"has no feature '{ENV_STATE}'" in out.out + out.err and "auxiliary loss is off" in out.out + out.err
    training = json.loads((final / "eventvla.json").read_text())["training"]
    assert "has no feature" in training["aux"]["off"]
    assert "aux_loss" not in _metrics(tmp_path / "r")[0]


def test_scene_head_pools_any_token_count():
    from eventvla.policy.auxiliary import SceneHead

    head = SceneHead(n_cams=2, width=16, dims=7, queries=3, hidden=8)
    for tokens in (16, 256):
        assert head(torch.randn(5, 2, tokens, 16)).shape == (5, 7)
