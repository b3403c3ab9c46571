"""train-decoder on synthetic shards (written with the events writer): split, positives, metrics,
learning, checkpoints and exact resume, the CLI."""

import json

import _decoder_fixtures as fx
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from eventvla.cli import app
from eventvla.events.decoder import DecoderConfig, DecoderError, load_decoder
from eventvla.events.metrics import auroc, rankdata, spearman
from eventvla.events.shards import EventStore
from eventvla.events.train import (
    TrainDecoderConfig,
    distractor_pair_mask,
    event_pair_mask,
    load_pairs,
    predict_pairs,
    split_episodes,
    train_decoder,
)

SMALL = DecoderConfig(pool_grid=0, d_model=32, n_heads=2, n_layers=1)


@pytest.fixture(scope="module")
def events(tmp_path_factory):
    return fx.build(tmp_path_factory.mktemp("ev") / "events", fx.episodes_spec(n_static=5, n_dynamic=5))


def _cfg(events, out, **kw):
    base = dict(events_dir=str(events), output_dir=str(out), steps=40, batch_size=32, eval_every=20,
                checkpoint_every=20, warmup_steps=10, reaction_delay_s=fx.REACT / 30, decoder=SMALL,
                progress=False, val_anchor_stride=1)
    return TrainDecoderConfig(**{**base, **kw})


def test_rank_metrics_match_hand_computed_values():
    np.testing.assert_allclose(rankdata([10, 20, 20, 5]), [2, 3.5, 3.5, 1])
    # Pairs (3,1) (3,2) (2,1) win, (2,2) is a tie: 3.5 / 4.
    assert auroc([3, 2], [1, 2]) == pytest.approx(0.875)
    assert np.isnan(auroc([], [1]))
    # Rank differences 0,1,1,0: 1 - 6 * 2 / (4 * 15).
    assert spearman([1, 2, 3, 4], [1, 3, 2, 4]) == pytest.approx(0.8)
    assert spearman([1, 2, 3], [3, 2, 1]) == pytest.approx(-1.0)


def test_split_is_episode_level_stratified_and_seeded():
    eps = fx.episodes_spec(tasks=("a", "b"), n_static=5, n_dynamic=5) + [
        {"episode_index": 99, "task": "c", "condition": "static", "num_frames": 40, "perturbation_frames": []}]
    split = split_episodes(eps, 0.2, seed=0)
    assert split == split_episodes(eps, 0.2, seed=0)
    assert not set(split["train"]) & set(split["val"])
    assert sorted(split["train"] + split["val"]) == sorted(e["episode_index"] for e in eps)
    for task in ("a", "b"):
        for cond in ("static", "dynamic"):
            group = {e["episode_index"] for e in eps if (e["task"], e["condition"]) == (task, cond)}
            assert len(group & set(split["val"])) == 1  # round(0.2 * 5)
    assert 99 in split["train"]  # a single episode cannot be held out
    assert split_episodes(eps, 0.2, seed=1) != split
    with pytest.raises(DecoderError, match="val_fraction"):
        split_episodes(eps, 1.0, seed=0)


def test_event_positives_follow_the_perturbation_plus_delay():
    pairs = {"episode_index": np.array([0, 0, 0, 0, 1, 1]), "anchor_frame": np.array([5, 10, 11, 2, 5, 5]),
             "current_frame": np.array([13, 13, 15, 12, 13, 20])}
    eps = [{"episode_index": 0, "condition": "dynamic", "perturbation_frames": [10]},
           {"episode_index": 1, "condition": "static", "perturbation_frames": []}]
    # anchor <= 10 and current >= 13: rows 0, 1 (row 2: anchor after p; row 3: current too early).
    assert event_pair_mask(pairs, eps, delay_frames=3).tolist() == [True, True, False, False, False, False]


def test_distractor_pairs_follow_a_distractor_and_no_perturbation():
    pairs = {"episode_index": np.array([0, 0, 0, 1, 1]), "anchor_frame": np.array([5, 5, 12, 2, 2]),
             "current_frame": np.array([9, 14, 14, 9, 4])}
    eps = [{"episode_index": 0, "condition": "dynamic", "perturbation_frames": [10], "distractor_frames": [6]},
           {"episode_index": 1, "condition": "static", "perturbation_frames": []}]
    positives = event_pair_mask(pairs, eps, delay_frames=3)
    assert positives.tolist() == [False, True, False, False, False]
    # after the distractor at 6 (anchor <= 6, current >= 9) and no perturbation: row 0 only; an episode
    # without distractor_frames (a build from before them) has none
    assert distractor_pair_mask(pairs, eps, 3, positives).tolist() == [True, False, False, False, False]


def test_distractor_aurocs_of_decoder_label_and_feature_distance(tmp_path):
    """With distractor demos the final metrics say how decoder, label and feature distance tell events from
    distractors; the fixture's labels ignore the distractors (AUROC 1 against events, 0.5 against still pairs)
    while its features move with them."""
    events = fx.build(tmp_path / "events", fx.episodes_spec(n_static=3, n_dynamic=5, n_distractor=3))
    metrics = train_decoder(_cfg(events, tmp_path / "dec", steps=20, eval_every=20, checkpoint_every=20))
    block = metrics["per_task"]["pick_place"]
    assert block["n_distractor_pairs"] > 0 and block["label_auroc_event_vs_distractor"] > 0.95
    assert 0.3 < block["label_auroc_distractor_vs_static"] < 0.7
    assert np.isfinite(block["auroc_event_vs_distractor"]) and np.isfinite(block["auroc_distractor_vs_static"])
    fd = metrics["featdist"]["event_vs_distractor"]["pick_place"]
    assert set(fd) == set(metrics["featdist"]["per_task"]["pick_place"]) and all(np.isfinite(list(fd.values())))


def test_trains_on_shards_learns_and_writes_artifacts(events, tmp_path):
    cfg = _cfg(events, tmp_path / "dec")
    metrics = train_decoder(cfg)
    out = tmp_path / "dec"
    for name in ("decoder.safetensors", "decoder.json", "metrics.json", "metrics.jsonl", "split.json",
                 "config.yaml", "checkpoints/last/model.safetensors", "checkpoints/last/training_state.json", "_SUCCESS"):
        assert (out / name).is_file(), name
    lines = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in lines] == [20, 40]
    for key in ("val_loss", "mae_log", "rmse_log", "spearman", "auroc_event_vs_static", "n_event_pairs"):
        assert np.isfinite(metrics[key]), key
    assert metrics["n_event_pairs"] > 0 and metrics["n_static_pairs"] > 0
    assert "event_vs_distractor" not in metrics["featdist"]  # no distractor demos: no distractor metrics
    assert not any("distractor" in key for block in metrics["per_task"].values() for key in block)
    assert metrics["auroc_event_vs_static"] >= 0.9
    # The saved decoder reproduces the validation scores; its metadata carries the split and scale.
    model, dcfg, meta = load_decoder(out)
    assert dcfg.score_scale == pytest.approx(meta["score_scale"]) and dcfg.tokens == fx.SHAPE[1]
    split = json.loads((out / "split.json").read_text())
    assert meta["split"]["val"] == split["val"]
    store = EventStore(events)
    val = load_pairs(store, split["val"])
    pred = predict_pairs(model, store, val["episode_index"], val["anchor_frame"], val["current_frame"])
    positives = event_pair_mask(val, store.episodes, fx.REACT)
    assert auroc(pred[positives], pred[val["condition"] == "static"]) == pytest.approx(
        metrics["auroc_event_vs_static"])
    for task, block in metrics["per_task"].items():  # per task, the label itself as the score too
        sel = val["task"] == task
        label = val["score"].astype(np.float64)
        assert block["label_auroc_event_vs_static"] == pytest.approx(
            auroc(label[positives & sel], label[(val["condition"] == "static") & sel]))
    # Finished with the same config: skipped, same metrics; asking for more steps needs overwrite.
    assert train_decoder(cfg) == metrics
    with pytest.raises(DecoderError, match="finished at step 40"):
        train_decoder(_cfg(events, out, steps=80))


def test_interrupted_run_resumes_to_the_same_weights(events, tmp_path):
    train_decoder(_cfg(events, tmp_path / "once"))
    first = train_decoder(_cfg(events, tmp_path / "twice", max_steps_per_run=20))
    assert first["complete"] is False and not (tmp_path / "twice" / "_SUCCESS").exists()
    train_decoder(_cfg(events, tmp_path / "twice", max_steps_per_run=20))
    a, _, _ = load_decoder(tmp_path / "once")
    b, _, _ = load_decoder(tmp_path / "twice")
    for (name, pa), (_, pb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        torch.testing.assert_close(pa, pb, rtol=0, atol=1e-6, msg=name)
    steps = [json.loads(x)["step"] for x in (tmp_path / "twice" / "metrics.jsonl").read_text().splitlines()]
    assert steps == [20, 40]


def test_resume_with_another_config_is_refused(events, tmp_path):
    train_decoder(_cfg(events, tmp_path / "dec", steps=10, eval_every=10, checkpoint_every=10))
    with pytest.raises(DecoderError, match="overwrite=true"):
        train_decoder(_cfg(events, tmp_path / "dec", steps=10, lr=5e-3))
    metrics = train_decoder(_cfg(events, tmp_path / "dec", steps=10, lr=5e-3, overwrite=True))
    assert metrics["step"] == 10


def test_cli_trains_and_reports_bad_events_dir(events, tmp_path):
    runner = CliRunner()
    args = ["train-decoder", "--events", str(events), "--output", str(tmp_path / "dec"), "steps=4", "eval_every=4",
            "batch_size=16", "decoder.pool_grid=0", "decoder.d_model=16", "decoder.n_heads=2", "decoder.n_layers=1",
            "progress=false"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "AUROC" in result.output and (tmp_path / "dec" / "_SUCCESS").is_file()
    result = runner.invoke(app, ["train-decoder", "--events", str(tmp_path / "nope"), "--output",
                                 str(tmp_path / "dec2")])
    assert result.exit_code == 1
    assert "nope" in result.output and "_SUCCESS" in result.output
