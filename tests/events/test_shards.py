"""Round trip of the event shards: writer -> aggregate -> EventStore, pyarrow and datasets."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from eventvla.events.shards import (
    FEATURES_SCHEMA,
    PAIRS_SCHEMA,
    EventStore,
    EventStoreError,
    RankWriter,
    ShardLayout,
    aggregate,
    feature_table,
    pairs_table,
    ranks_done,
    shard_paths,
)

CAMS = ("observation.images.front", "observation.images.wrist")
H, D = 8, 2
SHAPE = (2, 4, 6)  # n_cams, tokens, width
# Small sizes so that row groups and files rotate within one episode.
LAYOUT = ShardLayout(row_group_bytes=2_000, max_file_bytes=6_000)


def _episode(ep: int, num_frames: int):
    rng = np.random.default_rng(ep)
    feats = rng.standard_normal((num_frames, *SHAPE)).astype(np.float16)
    anchors = np.arange(num_frames - H + 1)
    scores = rng.random((len(anchors), H - D)).astype(np.float32)
    info = {"episode_index": ep, "task": "pick_place", "condition": "static" if ep % 2 else "dynamic",
            "num_frames": num_frames, "perturbation_frames": [3] if ep % 2 == 0 else []}
    return info, feats, anchors, scores


def _write_rank(out, rank, world_size, episodes, fail_after=None):
    writer = RankWriter(out, rank, world_size, LAYOUT)
    for group, ep in enumerate(episodes):
        if writer.is_complete(group):
            continue
        if fail_after is not None and group >= fail_after:
            raise RuntimeError("injected failure")
        info, feats, anchors, scores = _episode(ep, 12 + ep)
        with writer.group(group, [info]) as g:
            # Two writes per table (anchors' chunk, then the tail), as the build stage does.
            g.write_features(feature_table(ep, range(6), CAMS, feats[:6]))
            g.write_features(feature_table(ep, range(6, len(feats)), CAMS, feats[6:]))
            g.write_pairs(pairs_table(ep, info["task"], info["condition"], anchors, scores, H, D))
    writer.finish({"note": "test"})


RUN_INFO = {"cameras": list(CAMS), "feature_shape": list(SHAPE), "chunk_size": H, "delay_steps": D}


def _build(out, world_size=2, episodes=(0, 1, 2, 3, 4)):
    for rank in range(world_size):
        _write_rank(out, rank, world_size, [e for i, e in enumerate(episodes) if i % world_size == rank])
    assert ranks_done(out, world_size)
    return aggregate(out, world_size, RUN_INFO)


def test_round_trip_features_pairs_and_episodes(tmp_path):
    manifest = _build(tmp_path / "events")
    store = EventStore(tmp_path / "events")
    assert store.feature_shape == SHAPE and store.cameras == CAMS
    assert [e["episode_index"] for e in store.episodes] == [0, 1, 2, 3, 4]
    assert store.episodes[0]["perturbation_frames"] == [3]
    # Rotation happened: several files per table and rank.
    assert len(manifest["shards"]["features"]) > 4
    for ep in range(5):
        info, feats, anchors, scores = _episode(ep, 12 + ep)
        assert store.feature(ep, 7).dtype == np.float16
        np.testing.assert_array_equal(store.episode_features(ep), feats)
        pairs = store.pairs([ep])
        assert pairs.num_rows == len(anchors) * (H - D)
        np.testing.assert_array_equal(pairs.column("score").to_numpy(), scores.reshape(-1))
        k = pairs.column("k").to_numpy()
        assert k.min() == 1 and k.max() == H - D
        np.testing.assert_array_equal(pairs.column("current_frame").to_numpy(),
                                      pairs.column("anchor_frame").to_numpy() + k)
    assert store.num_pairs == sum((12 + ep - H + 1) * (H - D) for ep in range(5))
    assert sum(b.num_rows for b in store.iter_pairs(batch_rows=7)) == store.num_pairs
    with pytest.raises(KeyError):
        store.feature(0, 12)


def test_shards_read_as_they_are_by_pyarrow_and_datasets(tmp_path):
    from datasets import load_dataset

    _build(tmp_path / "events")
    for path in shard_paths(tmp_path / "events", "features"):
        pf = pq.ParquetFile(path)
        assert pf.schema_arrow.equals(FEATURES_SCHEMA)
        assert pf.metadata.row_group(0).column(0).compression == "ZSTD"
    pairs_files = shard_paths(tmp_path / "events", "pairs")
    assert pq.read_table(pairs_files[0]).schema.equals(PAIRS_SCHEMA)
    feats = load_dataset("parquet", data_files=shard_paths(tmp_path / "events", "features"), split="train",
                         cache_dir=str(tmp_path / "hf"))
    row = feats[0]
    assert row["shape"] == [SHAPE[1], SHAPE[2]] and len(row["features"]) == SHAPE[1] * SHAPE[2]
    pairs = load_dataset("parquet", data_files=pairs_files, split="train", cache_dir=str(tmp_path / "hf"))
    assert len(pairs) == EventStore(tmp_path / "events").num_pairs


def test_interrupted_rank_resumes_to_identical_result(tmp_path):
    ref = _build(tmp_path / "ref")
    out = tmp_path / "events"
    with pytest.raises(RuntimeError):
        _write_rank(out, 0, 2, [0, 2, 4], fail_after=2)
    # A half-written group whose process died: a renamed shard no marker lists, and a temp file.
    (out / "features" / "features-00000-00099.parquet").write_bytes(b"garbage")
    (out / "pairs" / ".pairs-00000-00100.parquet.tmp-1-abc").write_bytes(b"half")
    with pytest.raises(EventStoreError, match="_SUCCESS"):
        EventStore(out)
    with pytest.raises(EventStoreError, match="not finished"):
        aggregate(out, 2, RUN_INFO)
    resumed = _build(out)
    assert not (out / "features" / "features-00000-00099.parquet").exists()
    assert not list(out.glob("*/.*tmp*"))
    assert resumed["shards"] == ref["shards"]
    a, b = EventStore(tmp_path / "ref"), EventStore(out)
    assert a.pairs().equals(b.pairs())
    for ep in range(5):
        np.testing.assert_array_equal(a.episode_features(ep), b.episode_features(ep))


def test_store_rejects_tampered_or_mismatched_runs(tmp_path):
    out = tmp_path / "events"
    _build(out)
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["shards"]["pairs"][0]["rows"] += 1
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(EventStoreError, match="rows"):
        EventStore(out)
    with pytest.raises(EventStoreError, match="world_size"):
        RankWriter(out, 0, 3)
