"""The condition and task live in the dataset's own columns, so lerobot's dataset tools keep them: after
``lerobot-edit-dataset --operation.type=delete_episodes`` the sidecar is rebuilt and build-events runs."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from eventvla.episodes import CONDITION_COLUMN, SIDECAR, TASK_COLUMN, infos_from_columns, read_episode_infos
from eventvla.ingest import import_logs
from eventvla.ingest.synthetic import sim_messages, write_log

# (task, condition, perturbation times) of the imported episodes; episode 0 is deleted below
EPISODES = [("pick_place", "dynamic", (0.5,)), ("moving_target", "static", ()), ("pick_place", "dynamic", (0.4, 0.8))]


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    from eventvla.config import load_config
    from eventvla.ingest.config import ImportConfig

    tmp = tmp_path_factory.mktemp("tools")
    for k, (task, condition, perturb) in enumerate(EPISODES):
        msgs = sim_messages(seed=k, duration_s=1.2, task=task, condition=condition, perturb_at_s=perturb)
        write_log(tmp / "logs" / f"ep{k:06d}.mcap", msgs)
    cfg = load_config("import_logs", ImportConfig, [f"inputs=[{tmp / 'logs'}]", f"output_dir={tmp / 'dataset'}",
                                                    "use_videos=false", "workers=1"])
    assert import_logs(cfg).episodes == 3
    return tmp / "dataset"


def test_condition_and_task_columns_match_the_sidecar(imported):
    from eventvla.lerobot_datasets import lerobot_dataset

    ds = lerobot_dataset("eventvla/dataset", root=imported)
    assert ds.meta.features[CONDITION_COLUMN]["dtype"] == "int8" and ds.meta.features[TASK_COLUMN]["dtype"] == "string"
    item = ds[0]
    assert int(item[CONDITION_COLUMN]) == 1 and item[TASK_COLUMN] == "pick_place"  # index into CONDITIONS
    sidecar = read_episode_infos(imported)
    rebuilt = infos_from_columns(imported)
    keys = ("episode_index", "task", "instruction", "condition", "num_frames", "perturbation_frames")
    assert [[getattr(e, k) for k in keys] for e in rebuilt] == [[getattr(e, k) for k in keys] for e in sidecar]
    assert [e.condition for e in sidecar] == ["dynamic", "static", "dynamic"]
    assert [len(e.perturbation_frames) for e in sidecar] == [1, 0, 2]


def test_the_trainers_in_memory_items_carry_the_columns_as_lerobot_does(imported):
    import torch

    from eventvla.policy.data import open_dataset
    from eventvla.policy.memory import InMemoryChunks

    lerobot_ds = open_dataset(imported, None, chunk_size=4, in_memory=False)
    memory_ds = open_dataset(imported, None, chunk_size=4)
    assert isinstance(memory_ds, InMemoryChunks)
    for i in (0, len(lerobot_ds) - 1):
        want, got = lerobot_ds[i], memory_ds[i]
        assert got[TASK_COLUMN] == want[TASK_COLUMN] and isinstance(got[TASK_COLUMN], str)
        assert torch.equal(got[CONDITION_COLUMN], want[CONDITION_COLUMN])
        assert torch.equal(got["stamp.front"], want["stamp.front"])


@pytest.mark.slow  # lerobot's own tool in a subprocess, then build-events (25 s)
def test_lerobot_edit_dataset_delete_episodes_keeps_the_condition_and_build_events_runs(imported, tmp_path):
    edited = tmp_path / "edited"
    tool = Path(sys.executable).with_name("lerobot-edit-dataset")
    res = subprocess.run([str(tool), "--repo_id", "eventvla/dataset", "--root", str(imported),
                          "--new_repo_id", "eventvla/edited", "--new_root", str(edited),
                          "--operation.type", "delete_episodes", "--operation.episode_indices", "[0]"],
                         capture_output=True, text=True, timeout=300, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert res.returncode == 0, res.stderr[-3000:]
    assert not (edited / SIDECAR).exists()  # lerobot's tool writes only its own files

    before = read_episode_infos(imported)[1:]
    after = read_episode_infos(edited)
    assert (edited / SIDECAR).is_file()  # rebuilt from the columns and cached
    assert [(e.episode_index, e.task, e.condition, e.num_frames, e.perturbation_frames, e.instruction)
            for e in after] == [(e.episode_index - 1, e.task, e.condition, e.num_frames, e.perturbation_frames,
                                 e.instruction) for e in before]
    assert after[1].perturbation_kinds == ("unknown", "unknown")  # what the columns cannot carry

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "events"))
    from events_factories import make_policy

    from eventvla.events.build import BuildEventsConfig, build_events
    from eventvla.events.shards import EventStore

    checkpoint = make_policy(tmp_path / "policy", edited, chunk_size=12)
    manifest = build_events(BuildEventsConfig(dataset_dir=str(edited), repo_id="eventvla/edited",
                                              policy_dir=str(checkpoint), output_dir=str(tmp_path / "events"),
                                              delay_steps=3, batch_size=8, episodes_per_group=1, seed=1))
    store = EventStore(tmp_path / "events")
    assert manifest["num_episodes"] == 2 and store.num_pairs > 0
    assert [(e["episode_index"], e["condition"]) for e in store.episodes] == [(0, "static"), (1, "dynamic")]
    assert [list(e["perturbation_frames"]) for e in store.episodes] == [[], list(after[1].perturbation_frames)]
    assert set(np.unique(store.pairs([1]).column("condition").to_pylist())) == {"dynamic"}


def test_a_condition_that_changes_within_an_episode_is_refused_naming_the_column(imported, tmp_path):
    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq

    copy = tmp_path / "copy"
    shutil.copytree(imported, copy)
    (copy / SIDECAR).unlink()
    (data,) = (copy / "data").rglob("*.parquet")
    table = pq.read_table(data)
    codes = table[CONDITION_COLUMN].to_numpy().copy()
    codes[1] = 1 - codes[1]
    pq.write_table(table.set_column(table.schema.get_field_index(CONDITION_COLUMN), CONDITION_COLUMN,
                                    pa.array(codes, pa.int8())), data)
    with pytest.raises(ValueError, match=r"episode 0: column 'episode.condition' changes within the episode"):
        read_episode_infos(copy)
