"""Opening and creating LeRobot datasets quietly: one place that pins the video backend.

lerobot picks its video decoder by importing torchcodec; where the system has no FFmpeg shared
libraries that import fails and prints its loading traceback (about 100 lines, per process) before
lerobot falls back to PyAV. :func:`video_backend` decides without importing torchcodec; the HF
``datasets`` per-operation progress bars (one "Map" bar per saved episode) are turned off, and the
video encoder's info lines too (errors stay visible): eventvla's stages show one progress bar of
their own.

Every dataset eventvla opens is checked first to be lerobot's v3 format (:func:`require_v3`): a v2.1
dataset gets an error naming lerobot's own conversion command. :func:`edit_features` is lerobot's
``modify_features`` (what ``lerobot-edit-dataset`` runs) for the columns ``eventvla tag-episodes`` adds.

Usage:
    from eventvla.lerobot_datasets import lerobot_dataset
    ds = lerobot_dataset("local/x", root="runs/x/dataset", episodes=[0, 1])
"""

from __future__ import annotations

import ctypes.util
import functools
import importlib.util
import json
from pathlib import Path
from typing import Any

from eventvla.errors import InputError, MissingInputError

#: lerobot's module that converts a v2.1 dataset to v3.0 (``python -m ...``; lerobot 0.7.1).
CONVERT_V21_MODULE = "lerobot.scripts.convert_dataset_v21_to_v30"


@functools.cache
def video_backend() -> str:
    """``torchcodec`` when it is installed and FFmpeg's shared libraries are on the system, else ``pyav``."""
    if importlib.util.find_spec("torchcodec") is not None and ctypes.util.find_library("avutil"):
        return "torchcodec"
    return "pyav"


def _quiet() -> None:
    """HF datasets' per-operation bars off; the AV1 encoder's banner (SVT-AV1 prints about 20 info
    lines per video) and FFmpeg's info notes (the mp4 muxer's "moving the moov atom") down to errors."""
    import os

    import av
    import datasets

    datasets.disable_progress_bars()
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 reads it when an encoder starts: 1 = errors only
    av.logging.set_libav_level(av.logging.ERROR)  # FFmpeg's own printer, which lerobot restores after encoding


def require_v3(root: Path | str) -> dict:
    """The dataset's ``meta/info.json``, after checking that it is lerobot's v3 format.

    Raises:
        MissingInputError: no ``meta/info.json`` (not a LeRobot dataset).
        InputError: an older format (v2.1 and before): the message gives lerobot's conversion command.
    """
    root = Path(root)
    path = root / "meta" / "info.json"
    if not path.is_file():
        raise MissingInputError(f"{path}: missing; expected a LeRobot v3 dataset directory (meta/, data/)")
    info = json.loads(path.read_text())
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3"):
        raise InputError(
            f"{path}: codebase_version {version or '(none)'}, expected v3.0; convert the dataset with lerobot's "
            f"own command first: python -m {CONVERT_V21_MODULE} --repo-id=local/{root.name} --root={root} "
            "--push-to-hub=false")
    return info


def lerobot_dataset(repo_id: str, root: Path | str, **kwargs: Any) -> Any:
    """``LeRobotDataset(repo_id, root=root, **kwargs)`` with the video backend pinned, quietly.

    Raises:
        InputError, MissingInputError: not a LeRobot v3 dataset (:func:`require_v3`).
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    require_v3(root)
    _quiet()
    kwargs.setdefault("video_backend", video_backend())
    return LeRobotDataset(repo_id, root=root, **kwargs)


def create_lerobot_dataset(repo_id: str, fps: int, features: dict, root: Path | str, **kwargs: Any) -> Any:
    """``LeRobotDataset.create(...)`` with the video backend pinned, quietly."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    _quiet()
    kwargs.setdefault("video_backend", video_backend())
    return LeRobotDataset.create(repo_id, fps, features=features, root=root, **kwargs)


def edit_features(root: Path | str, output: Path | str, add: dict[str, tuple[Any, dict]], remove: list[str]) -> None:
    """lerobot's ``modify_features`` (the copy ``lerobot-edit-dataset`` makes): the dataset at ``root`` with
    the features ``remove`` dropped and ``add`` (name -> (per-frame values in data-file order, spec))
    added, written as a new dataset at ``output`` (which must not exist; videos are copied).

    A feature both removed and added (new values for a column the dataset has) takes two passes:
    lerobot refuses to add a feature that the source holds.
    """
    import shutil
    import tempfile
    from unittest import mock

    import datasets.utils.logging
    import tqdm
    from lerobot.datasets import dataset_tools
    from lerobot.datasets import lerobot_dataset as lerobot_dataset_module

    modify_features = dataset_tools.modify_features
    output = Path(output)
    source = lerobot_dataset(f"local/{Path(root).name}", root=root)
    # lerobot's bars off, HF datasets' kept off (lerobot's metadata loader turns them back on), and the
    # dataset modify_features opens at the end gets our backend (lerobot's default imports torchcodec)
    with mock.patch.object(dataset_tools, "tqdm", functools.partial(tqdm.tqdm, disable=True)), \
            mock.patch.object(datasets.utils.logging, "enable_progress_bar", lambda: None), \
            mock.patch.object(lerobot_dataset_module, "get_safe_default_video_backend", video_backend), \
            tempfile.TemporaryDirectory(dir=output.parent, prefix=f".{output.name}.strip-") as scratch:
        if remove:
            stripped = Path(scratch) / "dataset"
            modify_features(source, remove_features=list(remove), output_dir=stripped, repo_id=source.repo_id)
            source = lerobot_dataset(source.repo_id, root=stripped)
        modify_features(source, add_features=add, output_dir=output, repo_id=source.repo_id)
    images = output / "images"
    if images.is_dir() and not any(f.is_file() for f in images.rglob("*")):
        shutil.rmtree(images)  # lerobot's emptied staging folder


def episode_rows(root: Path | str) -> list[dict]:
    """lerobot's episode table of the dataset at ``root``: ``episode_index``, ``length`` and ``tasks`` (lerobot's
    task strings) of each episode, by index (read by pyarrow, without the stats columns)."""
    table = _episodes_without_stats(Path(root))
    rows = [{"episode_index": int(r["episode_index"]), "length": int(r["length"]), "tasks": list(r.get("tasks") or [])}
            for r in table.select_columns([c for c in ("episode_index", "length", "tasks") if c in table.column_names])]
    return sorted(rows, key=lambda r: r["episode_index"])


def aggregate_lerobot_datasets(roots: list[Path], root: Path | str, repo_id: str) -> None:
    """lerobot's ``aggregate_datasets``: the datasets at ``roots`` merged, in that order, into a new dataset
    at ``root`` (episode, frame and task indices renumbered; data and videos concatenated into the v3
    files), quietly: its two tqdm bars off, and HF datasets' bars (lerobot's metadata loader turns them
    back on when it leaves its ``SuppressProgressBars``) kept off while it runs.

    Where frames are images in Parquet (``use_videos=false``) the data files are merged as Arrow tables
    (:func:`_aggregate_image_data`): lerobot re-embeds every PNG through an HF ``datasets`` map
    (10 of the 12.7 s of merging two 6-episode halves at 128 px), for the same bytes.

    The sources' episode tables are read without their ``stats/`` columns by pyarrow
    (:func:`_episodes_without_stats`, the table lerobot's ``load_episodes`` returns): lerobot reads
    every stats column through HF ``datasets`` first and drops them after (0.8 of the 1.0 s of
    merging two 8-episode halves).

    ``meta/stats.json`` is then folded again from the merged episodes' own stats, in episode order, as
    ``save_episode`` folds them: lerobot 0.6.1 aggregates the sources' ``stats.json`` as they are, so the
    renumbered columns (``index``, ``episode_index``, ``task_index``) kept each source's own ranges.
    """
    import types
    from unittest import mock

    import datasets.utils.logging
    import tqdm
    from lerobot.datasets import aggregate, dataset_metadata

    _quiet()
    quiet_tqdm = types.SimpleNamespace(tqdm=functools.partial(tqdm.tqdm, disable=True))
    with mock.patch.object(aggregate, "tqdm", quiet_tqdm), \
            mock.patch.object(datasets.utils.logging, "enable_progress_bar", lambda: None), \
            mock.patch.object(aggregate, "aggregate_data", functools.partial(_aggregate_image_data, aggregate.aggregate_data)), \
            mock.patch.object(dataset_metadata, "load_episodes", _episodes_without_stats):
        aggregate.aggregate_datasets([repo_id] * len(roots), repo_id, roots=[Path(r) for r in roots],
                                     aggr_root=Path(root))
    _refold_stats(Path(root))


def _episodes_without_stats(local_dir: Path) -> Any:
    """lerobot's ``load_episodes`` (``meta/episodes/*/*.parquet`` in file order, ``stats/`` columns
    dropped) read by pyarrow, not by HF ``datasets`` (which builds features for every stats column
    before they are dropped, and memory-maps a copy into its cache)."""
    import datasets
    import pyarrow as pa
    import pyarrow.parquet as pq
    from lerobot.datasets.utils import EPISODES_DIR

    paths = sorted((Path(local_dir) / EPISODES_DIR).glob("*/*.parquet"))
    if not paths:
        raise FileNotFoundError(f"Provided directory does not contain any parquet file: {Path(local_dir) / EPISODES_DIR}")
    tables = [pq.read_table(p, columns=[c for c in pq.read_schema(p).names if not c.startswith("stats/")])
              for p in paths]
    return datasets.Dataset(pa.concat_tables(tables))


def _aggregate_image_data(lerobot_aggregate_data, src_meta, dst_meta, data_idx, data_files_size_in_mb, chunk_size,
                          concatenate_data: bool = True):
    """lerobot's ``aggregate_data`` (same indices, file rotation and ``src_to_dst`` map) for datasets with
    image columns, on Arrow tables: the image structs (PNG bytes) are copied, not decoded and re-embedded."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq
    from lerobot.datasets.io_utils import get_parquet_file_size_in_mb, write_table_one_row_group_per_episode
    from lerobot.datasets.utils import DEFAULT_DATA_PATH, update_chunk_file_indices

    if not dst_meta.image_keys:
        return lerobot_aggregate_data(src_meta, dst_meta, data_idx, data_files_size_in_mb, chunk_size, concatenate_data)
    sources = sorted(set(zip(src_meta.episodes["data/chunk_index"], src_meta.episodes["data/file_index"], strict=True)))
    task_map = np.array([dst_meta.tasks.loc[name, "task_index"] for name in src_meta.tasks.index], np.int64)
    src_to_dst = {}
    for chunk, file in sources:
        src_path = src_meta.root / DEFAULT_DATA_PATH.format(chunk_index=chunk, file_index=file)
        table = pq.read_table(src_path)
        for column, new in (("episode_index", pa.compute.add(table["episode_index"], dst_meta.info.total_episodes)),
                            ("index", pa.compute.add(table["index"], dst_meta.info.total_frames)),
                            ("task_index", task_map[table["task_index"].to_numpy()])):
            i = table.schema.get_field_index(column)
            table = table.set_column(i, table.schema.field(i), pa.array(new, type=table.schema.field(i).type)
                                     if not isinstance(new, pa.ChunkedArray) else new.cast(table.schema.field(i).type))
        dst_path = dst_meta.root / DEFAULT_DATA_PATH.format(chunk_index=data_idx["chunk"], file_index=data_idx["file"])
        if dst_path.exists():
            if not concatenate_data or (get_parquet_file_size_in_mb(dst_path) + get_parquet_file_size_in_mb(src_path)
                                        >= data_files_size_in_mb):
                data_idx["chunk"], data_idx["file"] = update_chunk_file_indices(data_idx["chunk"], data_idx["file"],
                                                                                chunk_size)
                dst_path = dst_meta.root / DEFAULT_DATA_PATH.format(chunk_index=data_idx["chunk"],
                                                                    file_index=data_idx["file"])
            else:
                existing = pq.read_table(dst_path)
                table = pa.concat_tables([existing, table.cast(existing.schema)])
        dst_path.parent.mkdir(parents=True, exist_ok=True)
        write_table_one_row_group_per_episode(table, dst_path)
        src_to_dst[(chunk, file)] = (data_idx["chunk"], data_idx["file"])
    data_idx["src_to_dst"] = src_to_dst
    return data_idx


def _refold_stats(root: Path) -> None:
    import pyarrow.parquet as pq
    from lerobot.datasets.compute_stats import aggregate_stats
    from lerobot.datasets.io_utils import cast_stats_to_numpy, write_stats
    from lerobot.utils.utils import unflatten_dict

    rows = [row for path in sorted((root / "meta" / "episodes").rglob("*.parquet"))
            for row in pq.read_table(path).to_pylist()]
    stats = None
    for row in sorted(rows, key=lambda r: r["episode_index"]):
        episode = cast_stats_to_numpy(unflatten_dict({k: v for k, v in row.items() if k.startswith("stats/")})["stats"])
        stats = episode if stats is None else aggregate_stats([stats, episode])
    write_stats(stats, root)
