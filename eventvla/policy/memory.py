"""A LeRobotDataset's training items, decoded once into memory.

LeRobotDataset's ``__getitem__`` with an H-step ``delta_timestamps`` window costs about 85 ms per
item on this kind of CPU (arrow row queries plus PNG decoding per sample), which made the tiny pi05's
training step 10-20x slower than its forward/backward. The embedded datasets are small (53k frames
of 2 x 64 x 64 images are 1.3 GB as uint8), so :class:`InMemoryChunks` decodes every frame once and
serves the same items from numpy: the same keys, dtypes, values and end-of-episode padding
(``action_is_pad``) as lerobot's own ``__getitem__`` (a test compares them item by item).

Usage:
    ds = InMemoryChunks(LeRobotDataset(repo_id, root=root, episodes=eps, delta_timestamps=delta), chunk_size=50)
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import torch
from tqdm import tqdm

from eventvla.keys import ACTION


def arrow_table(hf_dataset: Any) -> Any:
    """The pyarrow table behind a LeRobotDataset's ``hf_dataset`` (its episode selection, unformatted)."""
    return hf_dataset.data.table if hasattr(hf_dataset.data, "table") else hf_dataset.data


def column_array(table: Any, name: str) -> np.ndarray:
    """One non-image column as numpy, read from arrow (no per-row formatting or image decoding)."""
    column = table.column(name).to_numpy(zero_copy_only=False)
    return np.stack(column) if column.dtype == object else column  # fixed-size lists: state, action


class InMemoryChunks(torch.utils.data.Dataset):
    """Items of ``dataset`` (a LeRobotDataset) with H-step action chunks, served from memory.

    Attributes:
        meta, hf_dataset: those of the wrapped dataset (stats and selection code reads them).
    """

    def __init__(self, dataset: Any, chunk_size: int, progress: bool = True):
        self.meta = dataset.meta
        self.hf_dataset = dataset.hf_dataset
        self.chunk_size = chunk_size
        table = arrow_table(self.hf_dataset)
        self.cameras = [k for k, ft in self.meta.features.items() if ft["dtype"] == "image"]
        if any(ft["dtype"] == "video" for ft in self.meta.features.values()):
            raise ValueError(f"{self.meta.root}: video features; the in-memory path reads PNG frames "
                             "(import with use_videos=false, or train from the LeRobotDataset itself)")
        self.columns: dict[str, np.ndarray] = {}
        for name in table.column_names:
            if name not in self.cameras:
                self.columns[name] = column_array(table, name)
        self.images = {cam: self._decode(table.column(cam), cam, progress) for cam in self.cameras}
        episodes = self.columns["episode_index"]
        # Row range of every row's episode (rows of one episode are contiguous and in frame order).
        change = np.flatnonzero(np.diff(episodes)) + 1
        starts, stops = np.r_[0, change], np.r_[change, len(episodes)]
        self._stop = np.repeat(stops, stops - starts)
        self._tasks = {int(i): str(t) for t, i in zip(self.meta.tasks.index, self.meta.tasks["task_index"],
                                                     strict=True)}

    @staticmethod
    def _decode(column: Any, cam: str, progress: bool) -> np.ndarray:
        cells = column.to_pylist()
        first = cv2.imdecode(np.frombuffer(cells[0]["bytes"], np.uint8), cv2.IMREAD_COLOR)
        out = np.empty((len(cells), *first.shape), np.uint8)
        for i, cell in enumerate(tqdm(cells, desc=f"decode {cam}", disable=not progress, leave=False)):
            bgr = cv2.imdecode(np.frombuffer(cell["bytes"], np.uint8), cv2.IMREAD_COLOR)
            out[i] = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        return out

    def __len__(self) -> int:
        return len(self.columns["episode_index"])

    def __getitem__(self, idx: int) -> dict[str, Any]:
        idx = int(idx)
        item: dict[str, Any] = {}
        for name, column in self.columns.items():
            # Through Python scalars/lists, as lerobot's hf_transform_to_torch does (float64 -> float32);
            # strings (the importer's episode.task) stay strings there too.
            item[name] = str(column[idx]) if column.dtype.kind == "U" else torch.tensor(column[idx].tolist())
        for cam, frames in self.images.items():
            item[cam] = torch.from_numpy(frames[idx]).permute(2, 0, 1).float().div_(255.0)
        window = idx + np.arange(self.chunk_size)
        last = self._stop[idx] - 1
        item[ACTION] = torch.tensor(self.columns[ACTION][np.minimum(window, last)].tolist())
        item[f"{ACTION}_is_pad"] = torch.from_numpy(window > last)
        item["task"] = self._tasks[int(self.columns["task_index"][idx])]
        return item
