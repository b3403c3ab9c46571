"""One LoRA adapter per task (finetune adapters=per_task): peft named adapters in one checkpoint, each
trained on its task alone, selected by the request's task in every consumer."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from eventvla.config import load_config
from eventvla.episodes import read_episode_infos, write_episode_infos
from eventvla.policy.adapter import PolicyCheckpointError, export_lerobot_checkpoint, load_policy
from eventvla.policy.train import TrainConfig, TrainError, finetune, train

FAST = ["policy.device=cpu", "batch_size=4", "log_every=1", "num_workers=0"]


@pytest.fixture(scope="module")
def two_tasks(tmp_path_factory):
    """A synthetic dataset whose sidecar names two tasks (a: episodes 0 1 4, b: 2 3 5), a base trained on
    it, and a per-task fine-tune of that base."""
    from eventvla.policy.synthetic import make_synthetic_dataset

    torch.set_num_threads(2)
    tmp = tmp_path_factory.mktemp("tasks")
    root = make_synthetic_dataset(tmp / "dataset", n_static=4, n_dynamic=2, frames=52)
    infos = [dataclasses.replace(e, task="b" if e.episode_index in (2, 3, 5) else "a") for e in read_episode_infos(root)]
    write_episode_infos(root, infos)
    base = tmp / "base"
    train(load_config("train_base", TrainConfig, [*FAST, f"dataset_dir={root}", f"output_dir={base}", "steps=4",
                                                  "checkpoint_every=4", "episodes=all"]))
    run = tmp / "ft"
    args = [*FAST, f"dataset_dir={root}", f"output_dir={run}", f"init_from={base}", "steps=3", "checkpoint_every=3",
            "lora.r=4", "lora.alpha=8", "optim.lr=0.05", "optim.warmup_steps=1", "adapters=per_task"]
    stopped = finetune(load_config("finetune", TrainConfig, [*args, "max_steps_per_run=2"]))
    final = finetune(load_config("finetune", TrainConfig, args))
    return {"root": root, "base": base, "run": run, "final": final, "stopped": stopped}


def _frames(root):
    from eventvla.policy.data import open_dataset

    ds = open_dataset(root, [0], chunk_size=50, with_chunks=False)
    return [ds[0], ds[10]]


def _chunk(policy, frames, task=None):
    if task is not None:
        policy.use_task(task)
    return policy.predict_chunk(policy.make_batch(frames), policy.flow_noise([3, 4]))


def test_each_task_trains_its_own_adapter_on_its_own_episodes(two_tasks):
    run, final = two_tasks["run"], two_tasks["final"]
    # max_steps_per_run stopped the first task's run; the rerun resumed it and trained the second
    assert Path(two_tasks["stopped"]) == run / "tasks" / "a" / "checkpoints" / "step_00000002"
    meta = json.loads((final / "eventvla.json").read_text())
    assert meta["kind"] == "lora" and meta["adapters"] == {"a": "a", "b": "b"}
    per_task = meta["training"]["per_task"]
    assert set(per_task["a"]["train_episodes"]) == {0, 1} and set(per_task["b"]["train_episodes"]) == {2, 3}  # static only
    assert (final / "a" / "adapter_model.safetensors").is_file() and (final / "b" / "adapter_model.safetensors").is_file()
    assert (run / "_SUCCESS").is_file() and (run / "tasks" / "a" / "_SUCCESS").is_file()


def test_the_request_task_selects_the_adapter_and_equals_its_own_finetune(two_tasks):
    frames = _frames(two_tasks["root"])
    policy = load_policy(two_tasks["final"], device="cpu")
    assert sorted(policy.adapters) == ["a", "b"]
    a, b = _chunk(policy, frames, "a"), _chunk(policy, frames, "b")
    assert policy.active_task == "b"
    assert not torch.allclose(a.actions, b.actions)  # two adapters, two policies
    torch.testing.assert_close(a.features, b.features)  # the vision encoder is shared (LoRA is not on it)
    for task, got in (("a", a), ("b", b)):  # each is what its task's single-adapter fine-tune predicts
        single = load_policy(two_tasks["run"] / "tasks" / task, device="cpu")
        torch.testing.assert_close(got.actions, _chunk(single, frames).actions, atol=1e-5, rtol=1e-4)
        one = load_policy(two_tasks["final"], device="cpu", task=task)  # merged, one set of weights
        assert one.adapters == {} and one.metadata["adapter_task"] == task
        torch.testing.assert_close(got.actions, _chunk(one, frames, "anything").actions, atol=1e-5, rtol=1e-4)
    with pytest.raises(ValueError, match="no adapter for task 'c'"):
        policy.use_task("c")
    with pytest.raises(PolicyCheckpointError, match="no LoRA adapter for task 'c'"):
        load_policy(two_tasks["final"], device="cpu", task="c")


def test_the_runtime_answers_each_request_with_its_tasks_adapter(two_tasks):
    from eventvla.runtime.api import answer_requests
    from eventvla.runtime.loop import InferenceRequest

    frames = _frames(two_tasks["root"])
    policy = load_policy(two_tasks["final"], device="cpu")
    obs = {"observation.images.front": frames[0]["observation.images.front"],
           "observation.images.wrist": frames[0]["observation.images.wrist"],
           "observation.state": frames[0]["observation.state"].numpy(), "task": frames[0]["task"]}
    req = InferenceRequest(observation=obs, tick=0, chunk_id=0)
    got = {t: answer_requests(policy, [req], [7], task=t)[0].actions for t in ("b", "a")}
    for task in ("a", "b"):
        single = load_policy(two_tasks["run"] / "tasks" / task, device="cpu")
        np.testing.assert_allclose(got[task], answer_requests(single, [req], [7], task=task)[0].actions, atol=1e-5)
    assert not np.allclose(got["a"], got["b"])


def test_lerobot_export_takes_one_task_and_a_shared_run_stays_the_same_path(two_tasks, tmp_path):
    with pytest.raises(PolicyCheckpointError, match="export it for one task"):
        export_lerobot_checkpoint(two_tasks["final"], tmp_path / "x")
    out = export_lerobot_checkpoint(two_tasks["final"], tmp_path / "lerobot_a", task="a")
    assert json.loads((out / "eventvla.json").read_text())["adapter_task"] == "a"
    # adapters=shared (the default) is train() itself: one adapter, no per-task folders
    shared = tmp_path / "shared"
    finetune(load_config("finetune", TrainConfig, [*FAST, f"dataset_dir={two_tasks['root']}", f"output_dir={shared}",
                                                   f"init_from={two_tasks['base']}", "steps=1", "checkpoint_every=1"]))
    assert "adapters" not in json.loads((shared / "final" / "eventvla.json").read_text()) and not (shared / "tasks").exists()
    with pytest.raises(TrainError, match="normalization"):
        finetune(load_config("finetune", TrainConfig, [*FAST, f"dataset_dir={two_tasks['root']}",
                                                       f"output_dir={tmp_path / 'n'}", f"init_from={two_tasks['base']}",
                                                       "adapters=per_task", "normalization=dataset"]))


def test_build_events_labels_each_episode_with_its_tasks_adapter(two_tasks, tmp_path):
    """The per-task policy's labels of an episode are those of its own task's single fine-tune."""
    import pyarrow.compute as pc

    from eventvla.events.build import BuildEventsConfig, build_events
    from eventvla.events.shards import EventStore

    def scores(checkpoint, name, episodes):
        out = tmp_path / name
        build_events(BuildEventsConfig(dataset_dir=str(two_tasks["root"]), policy_dir=str(checkpoint), output_dir=str(out),
                                       delay_steps=5, batch_size=8, episodes=episodes, seed=5, label_dims=["x", "y"]))
        t = EventStore(out).pairs()
        t = t.take(pc.sort_indices(t, [("episode_index", "ascending"), ("anchor_frame", "ascending"), ("k", "ascending")]))
        return {ep: np.asarray(t.filter(pc.equal(t["episode_index"], ep))["score"]) for ep in episodes}

    both = scores(two_tasks["final"], "per_task", [4, 5])  # 4: task a, 5: task b (dynamic episodes)
    only_a = scores(two_tasks["run"] / "tasks" / "a", "a", [4, 5])
    only_b = scores(two_tasks["run"] / "tasks" / "b", "b", [4, 5])
    np.testing.assert_allclose(both[4], only_a[4], atol=1e-5)
    np.testing.assert_allclose(both[5], only_b[5], atol=1e-5)
    assert not np.allclose(only_a[5], only_b[5], atol=1e-5)  # the adapters differ where it is checked
