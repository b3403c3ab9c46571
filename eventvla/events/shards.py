"""Event-pair shards (data/README.md section 3): the sharded Parquet writer and the reader.

Each frame's vision features are stored once (``features/``); pairs are index rows into them
(``pairs/``). Shards have explicit pyarrow schemas, zstd compression, row groups sized in bytes and
files rotated by size; a shard is written under a temporary name and renamed when closed. Work is
committed per *group* (one rank's chunk of episodes): a group marker lists the group's shards, so a
rerun keeps completed groups and deletes what an interrupted group left. ``aggregate`` writes
``episodes.parquet``, ``manifest.json`` and ``_SUCCESS``, last.

Usage:
    writer = RankWriter(out_dir, rank=0, world_size=1, layout=ShardLayout())
    with writer.group(0, episodes=[info]) as g:
        g.write_features(feature_table(0, frames, cameras, feats))
        g.write_pairs(pairs_table(0, "pick_place", "static", anchors, scores, chunk_size=50, delay_steps=5))
    writer.finish(run_info)
    aggregate(out_dir, run_info)
    store = EventStore(out_dir); store.feature(0, 12)  # (n_cams, tokens, width) float16
"""

from __future__ import annotations

import contextlib
import json
import os
import re
from collections import OrderedDict
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from eventvla.errors import InputError
from eventvla.io import DONE_MARKER, atomic_path, atomic_write_json, is_done, mark_done, temp_sibling

FORMAT = "eventvla.events/1"
MANIFEST = "manifest.json"
EPISODES_FILE = "episodes.parquet"
TABLES = ("features", "pairs")

FEATURES_SCHEMA = pa.schema([
    pa.field("episode_index", pa.int32(), nullable=False),
    pa.field("frame_index", pa.int32(), nullable=False),
    pa.field("camera", pa.string(), nullable=False),
    pa.field("shape", pa.list_(pa.int32()), nullable=False),       # [tokens, width]
    pa.field("features", pa.list_(pa.float16()), nullable=False),  # tokens x width, row-major
])
PAIRS_SCHEMA = pa.schema([
    pa.field("episode_index", pa.int32(), nullable=False),
    pa.field("task", pa.string(), nullable=False),
    pa.field("condition", pa.string(), nullable=False),
    pa.field("anchor_frame", pa.int32(), nullable=False),
    pa.field("current_frame", pa.int32(), nullable=False),
    pa.field("k", pa.int16(), nullable=False),
    pa.field("score", pa.float32(), nullable=False),
])
EPISODES_SCHEMA = pa.schema([
    pa.field("episode_index", pa.int32(), nullable=False),
    pa.field("task", pa.string(), nullable=False),
    pa.field("condition", pa.string(), nullable=False),
    pa.field("num_frames", pa.int32(), nullable=False),
    pa.field("perturbation_frames", pa.list_(pa.int32()), nullable=False),
    # the frames where a distractor started (a scene change that needs no reaction; empty without)
    pa.field("distractor_frames", pa.list_(pa.int32()), nullable=False),
])
SCHEMAS = {"features": FEATURES_SCHEMA, "pairs": PAIRS_SCHEMA}


class EventStoreError(InputError):
    """An events directory that is incomplete, inconsistent, or from another run."""


@dataclass(frozen=True)
class ShardLayout:
    """How shards are cut.

    Attributes:
        row_group_bytes: Target uncompressed bytes per Parquet row group (the reader's decode unit).
        max_file_bytes: A shard is closed and a new one opened once its file reaches this size.
        compression: Parquet codec.
        compression_level: Codec level (zstd 3 is fast and near the best ratio for fp16 features).
    """

    row_group_bytes: int = 32 << 20
    max_file_bytes: int = 1 << 30
    compression: str = "zstd"
    compression_level: int = 3


# ----------------------------------------------------------------------------------------- tables
def feature_table(episode: int, frames: Iterable[int], cameras: tuple[str, ...], features: np.ndarray) -> pa.Table:
    """Rows of the features table for some frames of one episode.

    Args:
        episode: Episode index.
        frames: Frame indices, one per leading entry of ``features``.
        cameras: Camera names, in the order of ``features``' second axis.
        features: (n_frames, n_cams, tokens, width) array; stored as float16.
    """
    frames = np.asarray(list(frames), dtype=np.int32)
    feats = np.ascontiguousarray(features, dtype=np.float16)
    n, n_cams, tokens, width = feats.shape
    if len(frames) != n or len(cameras) != n_cams:
        raise ValueError(f"features {feats.shape} vs {len(frames)} frames and cameras {cameras}")
    rows, per_row = n * n_cams, tokens * width
    values = pa.array(feats.reshape(-1), type=pa.float16())
    offsets = pa.array(np.arange(rows + 1, dtype=np.int32) * per_row)
    shape_values = pa.array(np.tile(np.array([tokens, width], dtype=np.int32), rows))
    shape_offsets = pa.array(np.arange(rows + 1, dtype=np.int32) * 2)
    return pa.Table.from_arrays([
        pa.array(np.full(rows, episode, dtype=np.int32)),
        pa.array(np.repeat(frames, n_cams)),
        pa.array(list(cameras) * n, type=pa.string()),
        pa.ListArray.from_arrays(shape_offsets, shape_values),
        pa.ListArray.from_arrays(offsets, values),
    ], schema=FEATURES_SCHEMA)


def pairs_table(episode: int, task: str, condition: str, anchors: Iterable[int], scores: np.ndarray,
                chunk_size: int, delay_steps: int) -> pa.Table:
    """Rows of the pairs table for some anchors of one episode.

    Args:
        anchors: Anchor frames j (0-based), one per row of ``scores``.
        scores: (n_anchors, chunk_size - delay_steps) prefix MSEs; column k-1 holds e_{j, j+k}.
        chunk_size: H.
        delay_steps: d; k runs 1 .. H - d.
    """
    anchors = np.asarray(list(anchors), dtype=np.int32)
    n_k = chunk_size - delay_steps
    scores = np.asarray(scores, dtype=np.float32)
    if scores.shape != (len(anchors), n_k):
        raise ValueError(f"scores {scores.shape}, expected ({len(anchors)}, {n_k})")
    k = np.tile(np.arange(1, n_k + 1, dtype=np.int16), len(anchors))
    anchor_col = np.repeat(anchors, n_k)
    rows = len(anchor_col)
    return pa.Table.from_arrays([
        pa.array(np.full(rows, episode, dtype=np.int32)),
        pa.array([task] * rows, type=pa.string()),
        pa.array([condition] * rows, type=pa.string()),
        pa.array(anchor_col),
        pa.array(anchor_col + k.astype(np.int32)),
        pa.array(k),
        pa.array(scores.reshape(-1)),
    ], schema=PAIRS_SCHEMA)


def episodes_table(episodes: list[dict]) -> pa.Table:
    """The episodes table from dicts with the keys of :data:`EPISODES_SCHEMA`."""
    # (a marker of a build from before distractors has no distractor_frames: none)
    cols = {f.name: [e.get(f.name, []) if f.name == "distractor_frames" else e[f.name] for e in episodes]
            for f in EPISODES_SCHEMA}
    return pa.Table.from_pydict(cols, schema=EPISODES_SCHEMA)


# ----------------------------------------------------------------------------------------- writer
class ShardWriter:
    """Writes one table into ``<dir>/<table>-<rank:05d>-<seq:05d>.parquet`` files, rotated by size.

    Rows are buffered until ``row_group_bytes`` (uncompressed), then written as one row group. Each
    file is written under a hidden temporary name and renamed when closed, so a reader never sees
    a file without its footer.
    """

    def __init__(self, directory: Path, table: str, rank: int, first_seq: int, layout: ShardLayout):
        self.directory, self.table, self.rank, self.layout = Path(directory), table, rank, layout
        self.schema = SCHEMAS[table]
        self.seq = first_seq
        self.shards: list[dict] = []
        self._buffer: list[pa.Table] = []
        self._buffered_bytes = 0
        self._writer: pq.ParquetWriter | None = None
        self._tmp: Path | None = None
        self._rows = 0
        self._episodes: set[int] = set()
        self.directory.mkdir(parents=True, exist_ok=True)

    def name(self, seq: int) -> str:
        return f"{self.table}-{self.rank:05d}-{seq:05d}.parquet"

    def write(self, table: pa.Table) -> None:
        if not table.schema.equals(self.schema):
            raise ValueError(f"{self.table}: schema {table.schema} != {self.schema}")
        self._buffer.append(table)
        self._buffered_bytes += table.nbytes
        if self._buffered_bytes >= self.layout.row_group_bytes:
            self._flush()

    def _flush(self) -> None:
        if not self._buffer:
            return
        table = pa.concat_tables(self._buffer).combine_chunks()
        self._buffer, self._buffered_bytes = [], 0
        if self._writer is None:
            self._tmp = temp_sibling(self.directory / self.name(self.seq))
            self._writer = pq.ParquetWriter(self._tmp, self.schema, compression=self.layout.compression,
                                            compression_level=self.layout.compression_level)
        self._writer.write_table(table, row_group_size=max(1, table.num_rows))
        self._rows += table.num_rows
        self._episodes.update(int(e) for e in pc.unique(table.column("episode_index")).to_pylist())
        if self._tmp.stat().st_size >= self.layout.max_file_bytes:
            self._close_file()

    def _close_file(self) -> None:
        self._writer.close()
        final = self.directory / self.name(self.seq)
        os.replace(self._tmp, final)
        self.shards.append({"path": f"{self.directory.name}/{final.name}", "rows": self._rows,
                            "bytes": final.stat().st_size, "episodes": sorted(self._episodes)})
        self._writer, self._tmp, self._rows, self._episodes = None, None, 0, set()
        self.seq += 1

    def close(self) -> list[dict]:
        """Flushes, closes and renames the open shard; returns every shard written (path, rows, bytes)."""
        self._flush()
        if self._writer is not None:
            self._close_file()
        return self.shards

    def abort(self) -> None:
        """Drops the open shard and deletes every shard this writer renamed."""
        if self._writer is not None:
            with contextlib.suppress(Exception):
                self._writer.close()
            self._tmp.unlink(missing_ok=True)
        for shard in self.shards:
            (self.directory.parent / shard["path"]).unlink(missing_ok=True)
        self._writer, self._buffer, self.shards = None, [], []


class GroupWriter:
    """The shards of one group of episodes; see :meth:`RankWriter.group`."""

    def __init__(self, out_dir: Path, rank: int, first_seq: dict[str, int], layout: ShardLayout):
        self.writers = {t: ShardWriter(out_dir / t, t, rank, first_seq[t], layout) for t in TABLES}

    def write_features(self, table: pa.Table) -> None:
        self.writers["features"].write(table)

    def write_pairs(self, table: pa.Table) -> None:
        self.writers["pairs"].write(table)


class RankWriter:
    """One rank's view of an events directory: completed groups, resume, per-rank completion.

    Group markers live in ``ranks/<rank:05d>/<group:05d>.json`` and list the group's episodes and
    shards; ``ranks/<rank:05d>.done`` marks the rank complete. On construction every shard file of
    this rank that no completed group lists (what an interrupted run renamed) and every temporary
    file of this rank is deleted.
    """

    def __init__(self, out_dir: Path | str, rank: int, world_size: int, layout: ShardLayout | None = None):
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world_size {world_size}")
        self.out_dir, self.rank, self.world_size = Path(out_dir), rank, world_size
        self.layout = layout or ShardLayout()
        self.marker_dir = self.out_dir / "ranks" / f"{rank:05d}"
        self.marker_dir.mkdir(parents=True, exist_ok=True)
        self.completed: dict[int, dict] = {}
        for path in sorted(self.marker_dir.glob("*.json")):
            marker = json.loads(path.read_text())
            if marker.get("world_size") != world_size:
                raise EventStoreError(
                    f"{path}: written with world_size {marker.get('world_size')}, this run has {world_size}; "
                    "resume with the same world size or use a new output_dir")
            self.completed[marker["group"]] = marker
        self._clean()

    def _clean(self) -> None:
        kept = {s["path"] for m in self.completed.values() for t in TABLES for s in m["shards"][t]}
        pattern = re.compile(rf"^\.?({'|'.join(TABLES)})-{self.rank:05d}-\d{{5}}\.parquet(\.tmp-.*)?$")
        for table in TABLES:
            for path in (self.out_dir / table).glob("*"):
                if pattern.match(path.name) and f"{table}/{path.name}" not in kept:
                    path.unlink()

    def _next_seq(self) -> dict[str, int]:
        nxt = {t: 0 for t in TABLES}
        for marker in self.completed.values():
            for t in TABLES:
                for shard in marker["shards"][t]:
                    nxt[t] = max(nxt[t], int(shard["path"][-13:-8]) + 1)
        return nxt

    def is_complete(self, group: int) -> bool:
        return group in self.completed

    @contextlib.contextmanager
    def group(self, group: int, episodes: list[dict]) -> Iterator[GroupWriter]:
        """Writes one group; its marker is written only if the block succeeds.

        Args:
            group: Group index (stable across reruns: derived from the episode assignment).
            episodes: Rows for ``episodes.parquet`` (keys of :data:`EPISODES_SCHEMA`), plus
                optionally ``skipped`` (a reason) for episodes that produced no rows.
        """
        if self.is_complete(group):
            raise ValueError(f"group {group} of rank {self.rank} is already complete")
        writer = GroupWriter(self.out_dir, self.rank, self._next_seq(), self.layout)
        try:
            yield writer
            shards = {t: w.close() for t, w in writer.writers.items()}
        except BaseException:
            for w in writer.writers.values():
                w.abort()
            raise
        marker = {"group": group, "rank": self.rank, "world_size": self.world_size, "episodes": episodes,
                  "shards": shards}
        atomic_write_json(self.marker_dir / f"{group:05d}.json", marker)
        self.completed[group] = marker

    def finish(self, info: dict[str, Any] | None = None) -> Path:
        """Marks this rank complete (``ranks/<rank:05d>.done``)."""
        return atomic_write_json(self.out_dir / "ranks" / f"{self.rank:05d}.done",
                                 {"rank": self.rank, "world_size": self.world_size,
                                  "groups": sorted(self.completed), **(info or {})})


def ranks_done(out_dir: Path | str, world_size: int) -> bool:
    """Whether every rank of ``world_size`` has written its completion marker."""
    return all((Path(out_dir) / "ranks" / f"{r:05d}.done").is_file() for r in range(world_size))


def aggregate(out_dir: Path | str, world_size: int, run_info: dict[str, Any]) -> dict[str, Any]:
    """Writes ``episodes.parquet``, ``manifest.json`` and ``_SUCCESS`` once every rank is done.

    Idempotent: two ranks finishing together write the same files (each atomically).

    Args:
        run_info: Provenance for the manifest (config, checkpoint sha256, seeds, variant, versions,
            chunk_size, delay_steps, feature_shape, cameras).

    Returns:
        The manifest.

    Raises:
        EventStoreError: a rank has not finished.
    """
    out_dir = Path(out_dir)
    missing = [r for r in range(world_size) if not (out_dir / "ranks" / f"{r:05d}.done").is_file()]
    if missing:
        raise EventStoreError(f"{out_dir}: ranks {missing} of {world_size} have not finished; "
                              "run them (same output_dir) before aggregating")
    shards = {t: [] for t in TABLES}
    episodes, skipped = [], []
    for rank in range(world_size):
        for path in sorted((out_dir / "ranks" / f"{rank:05d}").glob("*.json")):
            marker = json.loads(path.read_text())
            for t in TABLES:
                shards[t].extend(marker["shards"][t])
            for ep in marker["episodes"]:
                (skipped if ep.get("skipped") else episodes).append(ep)
    episodes.sort(key=lambda e: e["episode_index"])
    with atomic_path(out_dir / EPISODES_FILE) as tmp:
        pq.write_table(episodes_table(episodes), tmp, compression="zstd")
    for t in TABLES:
        shards[t].sort(key=lambda s: s["path"])
    manifest = {
        "format": FORMAT, **run_info, "world_size": world_size, "shards": shards,
        "episodes_file": EPISODES_FILE, "num_episodes": len(episodes),
        "skipped": [{"episode_index": e["episode_index"], "reason": e["skipped"]} for e in skipped],
        "num_pairs": sum(s["rows"] for s in shards["pairs"]),
        "num_feature_rows": sum(s["rows"] for s in shards["features"]),
        "bytes": {t: sum(s["bytes"] for s in shards[t]) for t in TABLES},
    }
    atomic_write_json(out_dir / MANIFEST, manifest)
    mark_done(out_dir, {"manifest": MANIFEST, "num_pairs": manifest["num_pairs"]})
    return manifest




def shard_paths(events_dir: Path | str, table: str) -> list[str]:
    """Absolute paths of one table's shards, from the manifest (for ``datasets.load_dataset``)."""
    manifest = json.loads((Path(events_dir) / MANIFEST).read_text())
    return [str(Path(events_dir) / s["path"]) for s in manifest["shards"][table]]


# ----------------------------------------------------------------------------------------- reader
class EventStore:
    """Read access to a finished events directory.

    Args:
        events_dir: Output of ``eventvla build-events``.
        cache_bytes: Budget of decoded feature row groups kept in memory (LRU).

    Raises:
        EventStoreError: no ``_SUCCESS`` / manifest, a listed shard is missing or its row count differs.
    """

    def __init__(self, events_dir: Path | str, cache_bytes: int = 1 << 30):
        self.root = Path(events_dir)
        if not is_done(self.root):
            raise EventStoreError(f"{self.root}: no {DONE_MARKER} marker: the build did not finish "
                                  "(rerun `eventvla build-events` with the same output_dir to resume)")
        path = self.root / MANIFEST
        if not path.is_file():
            raise EventStoreError(f"{path}: missing (expected the manifest written by `eventvla build-events`)")
        self.manifest: dict[str, Any] = json.loads(path.read_text())
        if self.manifest.get("format") != FORMAT:
            raise EventStoreError(f"{path}: format {self.manifest.get('format')!r}, expected {FORMAT!r}")
        self._files: dict[str, pq.ParquetFile] = {}
        for table in TABLES:
            for shard in self.manifest["shards"][table]:
                shard_path = self.root / shard["path"]
                if not shard_path.is_file():
                    raise EventStoreError(f"{shard_path}: listed in {path} but missing")
                rows = pq.ParquetFile(shard_path).metadata.num_rows
                if rows != shard["rows"]:
                    raise EventStoreError(f"{shard_path}: {rows} rows, the manifest says {shard['rows']}")
        self.cameras: tuple[str, ...] = tuple(self.manifest["cameras"])
        self.feature_shape: tuple[int, int, int] = tuple(self.manifest["feature_shape"])
        self.episodes: list[dict] = pq.read_table(self.root / EPISODES_FILE).to_pylist()
        self._cache: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        self._cache_bytes, self._cache_budget = 0, cache_bytes
        self._index: dict[tuple[int, int], list[tuple[int, int, int]]] | None = None

    @property
    def num_pairs(self) -> int:
        return int(self.manifest["num_pairs"])

    def _file(self, path: str) -> pq.ParquetFile:
        if path not in self._files:
            self._files[path] = pq.ParquetFile(self.root / path)
        return self._files[path]

    def _build_index(self) -> None:
        """(episode, frame) -> [(shard, row group, row)] in camera order, from the index columns only."""
        cam_pos = {c: i for i, c in enumerate(self.cameras)}
        index: dict[tuple[int, int], list] = {}
        for s, shard in enumerate(self.manifest["shards"]["features"]):
            pf = self._file(shard["path"])
            for rg in range(pf.num_row_groups):
                t = pf.read_row_group(rg, columns=["episode_index", "frame_index", "camera"])
                eps, frames = t.column(0).to_numpy(), t.column(1).to_numpy()
                for row, (e, f, c) in enumerate(zip(eps, frames, t.column(2).to_pylist(), strict=True)):
                    slots = index.setdefault((int(e), int(f)), [None] * len(self.cameras))
                    slots[cam_pos[c]] = (s, rg, row)
        self._index = index

    def _row_group(self, shard: int, rg: int) -> np.ndarray:
        key = (shard, rg)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        pf = self._file(self.manifest["shards"]["features"][shard]["path"])
        col = pf.read_row_group(rg, columns=["features"]).column(0).combine_chunks()
        _, tokens, width = self.feature_shape
        values = col.values.to_numpy(zero_copy_only=False).reshape(len(col), tokens, width)
        self._cache[key] = values
        self._cache_bytes += values.nbytes
        while self._cache_bytes > self._cache_budget and len(self._cache) > 1:
            _, old = self._cache.popitem(last=False)
            self._cache_bytes -= old.nbytes
        return values

    def feature(self, episode: int, frame: int) -> np.ndarray:
        """The (n_cams, tokens, width) float16 features of one frame.

        Raises:
            KeyError: no features for that frame.
        """
        if self._index is None:
            self._build_index()
        slots = self._index.get((int(episode), int(frame)))
        if slots is None or any(s is None for s in slots):
            raise KeyError(f"{self.root}: no features for episode {episode} frame {frame}")
        return np.stack([self._row_group(s, rg)[row] for s, rg, row in slots])

    def episode_features(self, episode: int) -> np.ndarray:
        """All frames of one episode: (num_frames, n_cams, tokens, width) float16."""
        info = next((e for e in self.episodes if e["episode_index"] == episode), None)
        if info is None:
            raise KeyError(f"{self.root}: no episode {episode}")
        return np.stack([self.feature(episode, f) for f in range(info["num_frames"])])

    def iter_pairs(self, episodes: Iterable[int] | None = None, batch_rows: int = 65536) -> Iterator[pa.RecordBatch]:
        """Pairs rows as record batches (schema :data:`PAIRS_SCHEMA`), optionally only some episodes."""
        wanted = None if episodes is None else {int(e) for e in episodes}
        mask_values = None if wanted is None else pa.array(sorted(wanted), type=pa.int32())
        for shard in self.manifest["shards"]["pairs"]:
            if wanted is not None and not wanted.intersection(shard["episodes"]):
                continue
            for batch in self._file(shard["path"]).iter_batches(batch_size=batch_rows):
                if mask_values is not None:
                    batch = batch.filter(pc.is_in(batch.column("episode_index"), value_set=mask_values))
                if batch.num_rows:
                    yield batch

    def pairs(self, episodes: Iterable[int] | None = None) -> pa.Table:
        """All (selected) pairs as one table."""
        batches = list(self.iter_pairs(episodes))
        return pa.Table.from_batches(batches, schema=PAIRS_SCHEMA)
