"""The build-events stage end to end on a tiny LeRobot dataset and the real tiny pi05."""

import json
import shutil

import numpy as np
import pyarrow.compute as pc
import pytest
from events_factories import LENGTHS, D, H, shared_checkpoint, shared_dataset
from typer.testing import CliRunner

from eventvla.events.build import BuildEventsConfig, BuildEventsError, build_events
from eventvla.events.shards import EventStore
from eventvla.provenance import sha256_tree

LABELLED = [(i, t) for i, t in enumerate(LENGTHS) if t >= H]


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    return shared_dataset(tmp_path_factory)


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    return shared_checkpoint(tmp_path_factory)


def _cfg(dataset, checkpoint, out, **kw):
    base = dict(dataset_dir=str(dataset), repo_id="local/events_test", policy_dir=str(checkpoint),
                output_dir=str(out), delay_steps=D, batch_size=4, episodes_per_group=1, seed=5)
    return BuildEventsConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def reference(tiny_dataset, tiny_checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("build") / "events"
    return out, build_events(_cfg(tiny_dataset, tiny_checkpoint, out))


def _sorted_pairs(store):
    t = store.pairs()
    return t.take(pc.sort_indices(t, [("episode_index", "ascending"), ("anchor_frame", "ascending"),
                                      ("k", "ascending")]))


def test_pairs_and_features_cover_every_anchor_and_frame_once(reference, tiny_checkpoint):
    out, manifest = reference
    store = EventStore(out)
    assert store.num_pairs == sum((t - H + 1) * (H - D) for _, t in LABELLED)
    assert manifest["num_feature_rows"] == sum(t for _, t in LABELLED) * 2
    assert manifest["skipped"] == [{"episode_index": 3, "reason": f"{LENGTHS[3]} frames < chunk size {H}"}]
    assert [e["episode_index"] for e in store.episodes] == [i for i, _ in LABELLED]
    assert {e["condition"] for e in store.episodes} == {"static", "dynamic"}
    assert manifest["checkpoint_sha256"] == sha256_tree(tiny_checkpoint)
    assert (manifest["variant"], manifest["chunk_size"], manifest["delay_steps"], manifest["base_seed"]) == ("tiny", H, D, 5)
    assert manifest["versions"]["pyarrow"] != "missing" and "lerobot" in manifest["versions"]
    assert store.feature_shape == (2, 16, 64)
    pairs = store.pairs([1])
    assert pairs.column("current_frame").to_pylist()[: H - D] == list(range(1, H - D + 1))
    assert set(pairs.column("condition").to_pylist()) == {"dynamic"}
    # Every frame of a labelled episode has features, including the never-anchor tail.
    assert store.episode_features(1).shape == (LENGTHS[1], 2, 16, 64)
    assert (out / "_SUCCESS").is_file() and (out / "config.yaml").is_file()
    from datasets import load_dataset

    from eventvla.events.shards import shard_paths

    hf = load_dataset("parquet", data_files=shard_paths(out, "pairs"), split="train", cache_dir=str(out.parent / "hf"))
    assert len(hf) == store.num_pairs and set(hf.column_names) >= {"anchor_frame", "current_frame", "k", "score"}


def test_fast_build_equals_literal_build(reference, tiny_dataset, tiny_checkpoint, tmp_path):
    out, _ = reference
    literal = build_events(_cfg(tiny_dataset, tiny_checkpoint, tmp_path / "lit", literal=True, episodes=[0, 2]))
    assert literal["literal"] is True
    fast, lit = EventStore(out), EventStore(tmp_path / "lit")
    fast_pairs = _sorted_pairs(fast)
    fast_pairs = fast_pairs.filter(pc.invert(pc.equal(fast_pairs["episode_index"], 1)))
    lit_pairs = _sorted_pairs(lit)
    assert fast_pairs.num_rows == lit_pairs.num_rows > 0
    for col in ("episode_index", "anchor_frame", "current_frame", "k", "task", "condition"):
        assert fast_pairs[col].equals(lit_pairs[col])
    np.testing.assert_allclose(fast_pairs["score"].to_numpy(), lit_pairs["score"].to_numpy(), rtol=0, atol=1e-6)
    for ep in (0, 2):
        np.testing.assert_allclose(fast.episode_features(ep).astype(np.float32),
                                   lit.episode_features(ep).astype(np.float32), atol=1e-3)


def test_noise_scale_zero_labels_the_deterministic_flow(reference, tiny_dataset, tiny_checkpoint, tmp_path):
    out, _ = reference
    a = build_events(_cfg(tiny_dataset, tiny_checkpoint, tmp_path / "a", episodes=[0], noise_scale=0.0))
    build_events(_cfg(tiny_dataset, tiny_checkpoint, tmp_path / "b", episodes=[0], noise_scale=0.0, seed=6))
    assert a["noise_scale"] == 0.0
    zero_a, zero_b = (EventStore(tmp_path / n).pairs([0])["score"].to_numpy() for n in ("a", "b"))
    np.testing.assert_array_equal(zero_a, zero_b)  # no noise: the seed no longer matters
    unit = EventStore(out).pairs([0])["score"].to_numpy()
    assert unit.shape == zero_a.shape and not np.allclose(unit, zero_a)
    with pytest.raises(BuildEventsError, match="noise_scale"):
        build_events(_cfg(tiny_dataset, tiny_checkpoint, tmp_path / "c", noise_scale=-0.5))


def test_label_dims_average_the_named_action_dims_only(reference, tiny_dataset, tiny_checkpoint, tmp_path):
    out, manifest = reference
    assert manifest["label_dims"] == ["x", "y", "z", "gripper"]  # the default: every dim (Algorithm 1)
    scores = {}
    for dims in (["x"], ["y"], ["y", "x"]):
        name = "".join(dims)
        m = build_events(_cfg(tiny_dataset, tiny_checkpoint, tmp_path / name, episodes=[0], label_dims=dims))
        assert m["label_dims"] == dims
        scores[name] = EventStore(tmp_path / name).pairs([0])["score"].to_numpy()
    # Same chunks (same seed), so the two-dim label is the mean of the one-dim labels, and differs from all dims.
    np.testing.assert_allclose(scores["yx"], (scores["x"] + scores["y"]) / 2, rtol=1e-5)
    every = EventStore(out).pairs([0])["score"].to_numpy()
    assert scores["yx"].shape == every.shape and not np.allclose(scores["yx"], every)
    for bad, why in ((["q"], "unknown ['q']"), (["x", "x"], "expected distinct names")):
        with pytest.raises(BuildEventsError) as err:
            build_events(_cfg(tiny_dataset, tiny_checkpoint, tmp_path / "bad", label_dims=bad))
        assert why in str(err.value) and "info.json features.action.names" in str(err.value)
        assert not (tmp_path / "bad").exists()  # refused before anything is written


def test_interrupted_build_resumes_to_the_uninterrupted_result(reference, tiny_dataset, tiny_checkpoint, tmp_path):
    out, ref_manifest = reference
    calls = []

    def crash(kind, index):
        calls.append(kind)
        if calls.count("chunk") == 6:  # inside the second episode's group: a shard may be renamed, no marker yet
            raise KeyboardInterrupt

    target = tmp_path / "events"
    with pytest.raises(KeyboardInterrupt):
        build_events(_cfg(tiny_dataset, tiny_checkpoint, target), hook=crash)
    assert calls.count("group") == 1
    assert not (target / "_SUCCESS").exists() and not (target / "manifest.json").exists()
    with pytest.raises(ValueError, match="_SUCCESS"):
        EventStore(target)
    resumed = build_events(_cfg(tiny_dataset, tiny_checkpoint, target))
    assert resumed["shards"] == ref_manifest["shards"]  # same files, rows and bytes
    a, b = EventStore(out), EventStore(target)
    assert a.pairs().equals(b.pairs())
    for ep, _ in LABELLED:
        np.testing.assert_array_equal(a.episode_features(ep), b.episode_features(ep))
    assert not list(target.rglob(".*tmp*"))


def test_two_ranks_then_aggregate_equal_one_rank(reference, tiny_dataset, tiny_checkpoint, tmp_path):
    out, _ = reference
    target = tmp_path / "events"
    first = build_events(_cfg(tiny_dataset, tiny_checkpoint, target, rank=1, world_size=2))
    assert "shards" not in first and first["rank"] == 1
    with pytest.raises(BuildEventsError, match="ranks \\[0\\]"):
        build_events(_cfg(tiny_dataset, tiny_checkpoint, target, aggregate=True))
    second = build_events(_cfg(tiny_dataset, tiny_checkpoint, target, rank=0, world_size=2))
    assert second["world_size"] == 2  # the last rank aggregated
    # one fingerprint file, which the aggregation reads the world size back from
    fingerprint = json.loads((target / "run_config.json").read_text())
    assert fingerprint["world_size"] == 2 and fingerprint["policy_dir"].startswith("tree:")  # by what it holds
    assert "rank" not in fingerprint and not (target / "run.json").exists()
    again = build_events(_cfg(tiny_dataset, tiny_checkpoint, target, aggregate=True))
    assert again["shards"] == second["shards"]
    assert _sorted_pairs(EventStore(out)).equals(_sorted_pairs(EventStore(target)))
    assert {s["path"].split("-")[1] for s in second["shards"]["pairs"]} == {"00000", "00001"}


def test_bad_inputs_give_clear_errors(reference, tiny_dataset, tiny_checkpoint, tmp_path):
    with pytest.raises(BuildEventsError, match="variant is 'tiny', expected 'pi05'"):
        build_events(_cfg(tiny_dataset, tiny_checkpoint, tmp_path / "a", variant="pi05"))
    no_sidecar = tmp_path / "dataset"
    shutil.copytree(tiny_dataset, no_sidecar)
    (no_sidecar / "meta" / "eventvla_episodes.jsonl").unlink()
    with pytest.raises(BuildEventsError, match="eventvla_episodes.jsonl: missing"):
        build_events(_cfg(no_sidecar, tiny_checkpoint, tmp_path / "b"))
    with pytest.raises(BuildEventsError, match=r"episodes \[3\] are shorter than the chunk size"):
        build_events(_cfg(tiny_dataset, tiny_checkpoint, tmp_path / "c", short_episodes="error"))
    out, _ = reference
    with pytest.raises(BuildEventsError, match="seed"):
        build_events(_cfg(tiny_dataset, tiny_checkpoint, out, seed=6))
    with pytest.raises(BuildEventsError, match="not a directory"):
        build_events(_cfg(tiny_dataset, tmp_path / "nope", tmp_path / "d"))


def test_cli_builds_and_reports(tiny_dataset, tiny_checkpoint, tmp_path):
    from eventvla.cli import app

    runner = CliRunner()
    out = tmp_path / "events"
    args = ["build-events", "--dataset", str(tiny_dataset), "--policy", str(tiny_checkpoint), "--output", str(out),
            "repo_id=local/events_test", f"delay_steps={D}", "episodes=[0]", "batch_size=8"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert f"{(LENGTHS[0] - H + 1) * (H - D)} pairs" in result.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["episodes"] == [0]
    bad = runner.invoke(app, [*args[:5], "--output", str(tmp_path / "other"), *args[7:], "variant=pi05"])
    assert bad.exit_code == 1 and "expected 'pi05'" in bad.output


@pytest.mark.slow
def test_sigkilled_cli_run_resumes_to_the_uninterrupted_result(reference, tiny_dataset, tiny_checkpoint, tmp_path,
                                                               sigkill_cli):
    """A real kill: the CLI in a subprocess is SIGKILLed once its first group is committed."""
    out, ref_manifest = reference
    target = tmp_path / "events"
    sigkill_cli(["build-events", "--dataset", str(tiny_dataset), "--policy", str(tiny_checkpoint), "--output",
                 str(target), "repo_id=local/events_test", f"delay_steps={D}", "batch_size=4", "episodes_per_group=1",
                 "seed=5"], ready=lambda: (target / "ranks" / "00000" / "00000.json").exists())
    assert not (target / "_SUCCESS").exists()
    resumed = build_events(_cfg(tiny_dataset, tiny_checkpoint, target))
    assert resumed["shards"] == ref_manifest["shards"]
    assert EventStore(out).pairs().equals(EventStore(target).pairs())


def test_label_levers_are_recorded_and_checked(reference, tiny_dataset, tiny_checkpoint, tmp_path):
    """labels=annotated labels from the sidecar's perturbation markers (1 once the marker is between anchor and
    current frame), noise_samples is recorded; a rig without markers, a bad lever or literal=true with
    another label source is refused before anything is written."""
    out, manifest = reference
    assert (manifest["labels"], manifest["noise_samples"]) == ("algorithm1", 1)
    m = build_events(_cfg(tiny_dataset, tiny_checkpoint, tmp_path / "ann", labels="annotated", episodes=[0, 1]))
    assert m["labels"] == "annotated"
    store = EventStore(tmp_path / "ann")
    marker = next(e["perturbation_frames"][0] for e in store.episodes if e["episode_index"] == 1)
    pairs = store.pairs([1])
    a, c, score = (pairs[n].to_numpy() for n in ("anchor_frame", "current_frame", "score"))
    np.testing.assert_array_equal(score, ((a < marker) & (c >= marker)).astype(np.float32))
    assert set(store.pairs([0])["score"].to_numpy().tolist()) == {0.0}  # a static episode: no marker
    np.testing.assert_allclose(store.episode_features(1), EventStore(out).episode_features(1), atol=1e-4)
    assert build_events(_cfg(tiny_dataset, tiny_checkpoint, tmp_path / "k2", noise_samples=2,
                             episodes=[0]))["noise_samples"] == 2
    for kw, why in (({"labels": "annotated", "episodes": [0]}, "no selected episode"),
                    ({"labels": "oracle"}, "labels='oracle'"), ({"noise_samples": 0}, "noise_samples=0"),
                    ({"labels": "annotated", "literal": True}, "literal=true")):
        with pytest.raises(BuildEventsError, match=why):
            build_events(_cfg(tiny_dataset, tiny_checkpoint, tmp_path / "bad", **kw))
        assert not (tmp_path / "bad").exists()
