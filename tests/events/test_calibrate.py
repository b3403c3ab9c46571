"""Calibration: percentile and two-consecutive rule golden values, the runtime simulation, the stage's
thresholds.json / figures / tables, the held-out fallback and the no-static-episodes error."""

import json

import _decoder_fixtures as fx
import numpy as np
import pytest
from typer.testing import CliRunner

from eventvla.cli import app
from eventvla.events.calibrate import (
    CalibrateConfig,
    CalibrationError,
    FeatDistOptions,
    SimulatedEpisode,
    calibrate,
    evaluation_offsets,
    percentile_threshold,
    perturbation_delays,
    simulate_episode,
    static_episodes_for,
)
from eventvla.events.decoder import DecoderConfig, load_decoder
from eventvla.events.featdist import FeatureDistance
from eventvla.events.shards import EventStore
from eventvla.events.train import (
    TrainDecoderConfig,
    gather_features,
    load_pairs,
    predict_pairs,
    train_decoder,
)
from eventvla.events.trigger import EventTrigger, consecutive_exceedances, load_thresholds, task_threshold


def test_percentile_matches_hand_computed_values():
    assert percentile_threshold(np.arange(1, 11), 90) == pytest.approx(9.1)  # rank 8.1: 9 + 0.1 * (10 - 9)
    assert percentile_threshold([0.5, 0.1, 0.3, 0.2, 0.4], 90) == pytest.approx(0.46)  # rank 3.6: 0.4 + 0.6 * 0.1
    assert percentile_threshold([2.0], 90) == 2.0
    with pytest.raises(CalibrationError, match="no static scores"):
        percentile_threshold([], 90)
    with pytest.raises(CalibrationError, match="percentile"):
        percentile_threshold([1.0], 120)


def test_two_consecutive_rule_golden_values():
    assert consecutive_exceedances([0.1, 0.5, 0.6, 0.7, 0.8], 0.4) == [2, 4]  # the run restarts after firing
    assert consecutive_exceedances([0.5, 0.3, 0.5, 0.5, 0.5, 0.5, 0.5], 0.4) == [3, 5]
    assert consecutive_exceedances([0.4, 0.4, 0.4], 0.4) == []  # strictly above
    assert consecutive_exceedances([0.5, 0.1, 0.5, 0.1], 0.4) == []
    assert consecutive_exceedances([1, 1, 1, 1, 1, 1], 0.0, count=3) == [2, 5]
    assert consecutive_exceedances([1, 0, 1], 0.5, count=1) == [0, 2]
    trigger = EventTrigger(0.4)
    assert [trigger.update(s) for s in (0.5, 0.6)] == [False, True]
    assert trigger.update(0.5) is False
    trigger.reset()  # re-anchor: the pending exceedance is forgotten
    assert trigger.update(0.5) is False and trigger.update(0.5) is True
    with pytest.raises(ValueError, match="count"):
        EventTrigger(0.4, count=0)


def test_estimator_offsets_follow_the_schedule():
    # H = 50, d = 5, 15 Hz: from the chunk's arrival (k = d) every 2 steps until the next inference at H.
    # ... up to and including H when it falls on the grid: the runtime scores before it schedules.
    assert evaluation_offsets(50, 5, 2) == list(range(5, 50, 2))
    assert evaluation_offsets(10, 2, 2) == [2, 4, 6, 8, 10]


def test_simulated_runtime_golden_episode():
    # The scene changes at frame 11: scores are high for anchors before it and current frames after it.
    def score_fn(anchor, frames):
        return np.where((frames >= 11) & (anchor < 11), 1.0, 0.0)

    sim = simulate_episode(score_fn, num_frames=30, threshold=0.5, chunk_size=10, delay_steps=2)
    # Anchor 0: frames 2..10 low -> scheduled inference at 0 + H = 10; anchor 10: frames 12, 14 high
    # -> trigger at 14, inference from there; 14 + 10 = 24; 24: frames 26, 28; 34 is past the end.
    assert sim.anchors == [0, 10, 14, 24]
    assert sim.triggers == [14]
    # the runtime's own timing: it also scores at the tick the scheduled inference starts (a + H), the
    # estimator step coming before the scheduler's in a tick: 5 + 2 + 5 + 2 evaluations
    assert sim.evaluations == 5 + 2 + 5 + 2
    delays = perturbation_delays(sim, [11], 30)
    assert delays == [{"perturbation_frame": 11, "trigger_delay_frames": 3, "reanchor_delay_frames": 3}]
    # A perturbation nobody reacts to before the next one is a miss.
    missed = perturbation_delays(SimulatedEpisode(anchors=[0], triggers=[]), [3, 9], 20)
    assert [m["trigger_delay_frames"] for m in missed] == [None, None]


def test_static_episode_selection_and_missing_static_error():
    eps = fx.episodes_spec(tasks=("a",), n_static=3, n_dynamic=2)
    assert static_episodes_for(eps, "a", {1, 3}) == ([1], "validation", None)
    chosen, source, warning = static_episodes_for(eps, "a", {3})
    assert chosen == [0, 1, 2] and source == "all_static" and "no static episode was held out" in warning
    with pytest.raises(CalibrationError, match="task 'b' has no static episodes"):
        static_episodes_for(eps + [{**eps[3], "task": "b", "episode_index": 9}], "b", None)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("cal")
    # moving_target has a single static episode: it goes to training, so its threshold falls back.
    eps = fx.episodes_spec(tasks=("pick_place",), n_static=5, n_dynamic=5)
    eps += [{**e, "episode_index": e["episode_index"] + 100, "task": "moving_target"}
            for e in fx.episodes_spec(n_static=1, n_dynamic=2)]
    events = fx.build(root / "events", eps)
    train_decoder(TrainDecoderConfig(events_dir=str(events), output_dir=str(root / "decoder"), steps=40,
                                     batch_size=64, eval_every=40, checkpoint_every=40, warmup_steps=10,
                                     reaction_delay_s=fx.REACT / 30, progress=False,
                                     decoder=DecoderConfig(pool_grid=0, d_model=32, n_heads=2, n_layers=1)))
    return root


def test_calibrate_writes_thresholds_report_and_simulation(trained, tmp_path):
    cfg = CalibrateConfig(decoder_dir=str(trained / "decoder"), output_dir=str(tmp_path / "cal"),
                          thresholds=str(tmp_path / "thresholds.json"))
    doc = calibrate(cfg)
    assert load_thresholds(tmp_path / "thresholds.json") == json.loads(json.dumps(doc))
    assert (doc["percentile"], doc["consecutive"], doc["chunk_size"], doc["delay_steps"]) == (90.0, 2, fx.H, fx.D)
    # The threshold is the P90 of the decoder's scores on the held-out static episodes, recomputed here.
    model, _, meta = load_decoder(trained / "decoder")
    store = EventStore(trained / "events")
    entry = doc["tasks"]["pick_place"]
    assert entry["source"] == "validation" and set(entry["static_episodes"]) <= set(meta["split"]["val"])
    pairs = load_pairs(store, entry["static_episodes"])
    pred = predict_pairs(model, store, pairs["episode_index"], pairs["anchor_frame"], pairs["current_frame"])
    assert task_threshold(doc, "pick_place") == pytest.approx(np.percentile(pred, 90), rel=1e-9)
    assert entry["n_static_pairs"] == len(pred)
    # Fallback for the task whose only static episode was used for training, with the warning recorded.
    assert doc["tasks"]["moving_target"]["source"] == "all_static"
    assert any("moving_target" in w for w in doc["warnings"])
    sim = doc["trigger_simulation"]["pick_place"]
    assert sim["perturbations"] > 0 and sim["static_minutes"] > 0 and sim["false_triggers_per_minute"] >= 0
    out = tmp_path / "cal"
    for name in ("scores_pick_place.png", "scores_moving_target.png", "score_summary.csv", "score_summary.md",
                 "score_histogram.csv", "trigger_simulation.json", "thresholds.json", "config.yaml", "_SUCCESS"):
        assert (out / name).is_file(), name
    assert (out / "scores_pick_place.png").read_bytes()[:4] == b"\x89PNG"
    md = (out / "score_summary.md").read_text()
    assert "| pick_place | static | decoder |" in md and "false_triggers_per_minute" in md
    with pytest.raises(KeyError, match="calibrated tasks"):
        task_threshold(doc, "unknown_task")
    # The training-free feature distance beside it: cameras chosen on the training episodes, the
    # threshold the P90 of its scores on the same static held-out pairs, recomputed with the module.
    fd = doc["featdist"]["tasks"]["pick_place"]
    assert fd["subset"] in ("front", "wrist", "all") and fd["cameras"]
    assert set(fd["heldout_auroc"]) == set(fd["selection_auroc"]) == {"front", "wrist", "all"}
    za = gather_features(store, pairs["episode_index"], pairs["anchor_frame"])
    zn = gather_features(store, pairs["episode_index"], pairs["current_frame"])
    scores = FeatureDistance(2, fd["camera_indices"])(za, zn).double().numpy()
    assert fd["threshold"] == pytest.approx(np.percentile(scores, 90), rel=1e-4)
    assert doc["featdist"]["trigger_simulation"]["pick_place"]["perturbations"] == sim["perturbations"]
    assert "| pick_place | featdist |" in md and (out / "trigger_simulation_featdist.json").is_file()
    # and train-decoder reported its held-out AUROC per camera subset next to the decoder's
    assert set(meta["metrics"]["featdist"]["per_task"]["pick_place"]) == {"front", "wrist", "all"}
    # fixed cameras are taken as given; an unknown one is named
    fixed = calibrate(CalibrateConfig(decoder_dir=str(trained / "decoder"), output_dir=str(tmp_path / "cal2"),
                                      thresholds=str(tmp_path / "t2.json"),
                                      featdist=FeatDistOptions(cameras=["observation.images.wrist"])))
    assert fixed["featdist"]["tasks"]["pick_place"]["camera_indices"] == [1]
    with pytest.raises(CalibrationError, match="featdist.cameras"):
        calibrate(CalibrateConfig(decoder_dir=str(trained / "decoder"), output_dir=str(tmp_path / "cal3"),
                                  thresholds=str(tmp_path / "t3.json"), featdist=FeatDistOptions(cameras=["top"])))


def test_cli_fails_clearly_on_a_task_without_static_episodes(tmp_path):
    eps = fx.episodes_spec(tasks=("pick_place",), n_static=2, n_dynamic=2)
    eps += [{**e, "episode_index": 50 + i, "task": "moving_target"}
            for i, e in enumerate(fx.episodes_spec(n_static=0, n_dynamic=2))]
    events = fx.build(tmp_path / "events", eps)
    runner = CliRunner()
    result = runner.invoke(app, ["train-decoder", "--events", str(events), "--output", str(tmp_path / "dec"),
                                 "steps=2", "batch_size=16", "decoder.pool_grid=0", "decoder.d_model=16",
                                 "decoder.n_heads=2", "decoder.n_layers=1", "progress=false"])
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["calibrate", "--decoder", str(tmp_path / "dec"), "--output", str(tmp_path / "cal"),
                                 "--thresholds", str(tmp_path / "thresholds.json")])
    assert result.exit_code == 1
    assert "task 'moving_target' has no static episodes" in result.output
    assert not (tmp_path / "thresholds.json").exists() and not (tmp_path / "cal").exists()


def test_events_without_perturbation_frames_still_calibrate_with_those_metrics_absent(tmp_path):
    # a dataset tagged dynamic without frames (eventvla tag-episodes with no perturbations=): nothing fails
    eps = [{**e, "perturbation_frames": []} for e in fx.episodes_spec(n_static=3, n_dynamic=3, num_frames=24)]
    events = fx.build(tmp_path / "events", eps)
    metrics = train_decoder(TrainDecoderConfig(events_dir=str(events), output_dir=str(tmp_path / "dec"), steps=4,
                                               batch_size=32, eval_every=4, checkpoint_every=4, progress=False,
                                               decoder=DecoderConfig(pool_grid=0, d_model=16, n_heads=2, n_layers=1)))
    assert metrics["n_event_pairs"] == 0 and np.isnan(metrics["auroc_event_vs_static"])
    result = CliRunner().invoke(app, ["calibrate", "--decoder", str(tmp_path / "dec"), "--output", str(tmp_path / "cal"),
                                      "--thresholds", str(tmp_path / "thresholds.json")])
    assert result.exit_code == 0, result.output
    doc = json.loads((tmp_path / "thresholds.json").read_text())
    sim = doc["trigger_simulation"]["pick_place"]
    assert doc["tasks"]["pick_place"]["threshold"] > 0 and sim["static_minutes"] > 0
    assert sim["perturbations"] == 0 and sim["detection_rate"] is None and sim["trigger_delay_s_median"] is None
    assert "detected 0/0 perturbations, median trigger delay n/a" in result.output
    assert any("no perturbation frames" in w for w in doc["warnings"]) and "no perturbation frames" in result.output
