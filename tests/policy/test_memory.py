"""InMemoryChunks serves exactly the items LeRobotDataset serves (values, dtypes, padding)."""

import pytest
import torch

from eventvla.policy.data import open_dataset
from eventvla.policy.memory import InMemoryChunks


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    from eventvla.policy.synthetic import make_synthetic_dataset

    root = tmp_path_factory.mktemp("memds") / "ds"
    make_synthetic_dataset(root, n_static=2, n_dynamic=1, frames=30)
    return root


def test_items_equal_lerobot_items(dataset_root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    lerobot_ds = open_dataset(dataset_root, None, chunk_size=12, in_memory=False)
    assert isinstance(lerobot_ds, LeRobotDataset)
    memory_ds = InMemoryChunks(lerobot_ds, chunk_size=12, progress=False)
    assert len(memory_ds) == len(lerobot_ds)
    ends = [i for i in range(len(lerobot_ds) - 1)
            if lerobot_ds.hf_dataset[i]["episode_index"] != lerobot_ds.hf_dataset[i + 1]["episode_index"]]
    for i in sorted({0, 3, len(lerobot_ds) - 1, *ends, *(e - 5 for e in ends)}):
        want, got = lerobot_ds[i], memory_ds[i]
        assert set(want) == set(got)
        for key, value in want.items():
            if isinstance(value, str):
                assert got[key] == value
            else:
                assert got[key].dtype == value.dtype and got[key].shape == value.shape, key
                assert torch.equal(got[key], value), (key, i)
    assert memory_ds[ends[0]]["action_is_pad"][1:].all()  # the chunk runs past the episode's end


def test_open_dataset_uses_memory_for_png_frames(dataset_root):
    assert isinstance(open_dataset(dataset_root, None, chunk_size=12), InMemoryChunks)
