"""Closed-loop replay with tiny artifacts (random-init tiny policy, random-init decoder, exported
bundle) in the real MuJoCo world, the mp4 overlay, resume, the CLI, and the open-loop replay of a
real LeRobot dataset episode."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from replay_fixtures import run_dir  # noqa: F401  (session fixture)
from typer.testing import CliRunner

from eventvla.cli import app
from eventvla.events.openloop import ReplayLogConfig, replay_log
from eventvla.runtime.schedulers import build_scheduler
from eventvla.sim.closed_loop import Replayer, smoothness
from eventvla.sim.methods import METHODS
from eventvla.sim.replay import ReplayConfig, replay
from eventvla.sim.trials import trial_path


def bundle_with_threshold(run_dir, tmp_path, value):  # noqa: F811
    """A copy of the bundle whose pick_place threshold is ``value`` (bundle.json is where it is read)."""
    out = tmp_path / f"bundle_thr{value:g}"
    shutil.copytree(run_dir / "bundle", out)
    meta = json.loads((out / "bundle.json").read_text())
    meta["thresholds"]["tasks"] = {t: value for t in meta["thresholds"]["tasks"]}
    (out / "bundle.json").write_text(json.dumps(meta))
    return out


def replay_cfg(run_dir, out, **kw):  # noqa: F811
    base = dict(bundle_dir=str(run_dir / "bundle"), policy_dir=str(run_dir / "finetune/final"), output_dir=str(out),
                method="event", setting="dynamic_obstacle", trials=1, time_limit_s=2.0)
    return ReplayConfig(**{**base, **kw})


def test_event_replay_is_driven_by_the_bundle_and_records_outcomes(run_dir, tmp_path):  # noqa: F811
    low = bundle_with_threshold(run_dir, tmp_path, 0.0)    # every score exceeds: events fire
    high = bundle_with_threshold(run_dir, tmp_path, 1e9)   # none does: the gap H - d rules
    recs = {}
    for name, bundle in (("low", low), ("high", high)):
        cfg = replay_cfg(run_dir, tmp_path / name, bundle_dir=str(bundle))
        summary = replay(cfg)
        assert summary["trials"] == 1 and set(summary) >= {"pick", "avoid", "place", "full", "events"}
        recs[name] = json.loads(trial_path(tmp_path / name / "trials", "event", "dynamic_obstacle", 0).read_text())
        assert (tmp_path / name / "_SUCCESS").is_file() and (tmp_path / name / "config.yaml").is_file()
    low_rec, high_rec = recs["low"], recs["high"]
    for rec in (low_rec, high_rec):
        assert rec["steps"] == 60 and len(rec["actions"]) == 60 and np.isfinite(rec["actions"]).all()
        assert set(rec["stages"]) == {"pick", "avoid", "place", "full"} and isinstance(rec["perturbations"], list)
        scores = [s for s in rec["ticks"]["score"] if s is not None]
        assert len(scores) == rec["accounting"]["estimator_evaluations"] > 0 and min(scores) >= 0
    # threshold 0: two consecutive evaluations (arrival, arrival + 2) -> an event at gap 2, every chunk
    events = [c for c in low_rec["chunks"] if c["cause"] == "event"]
    assert low_rec["threshold"] == 0.0 and len(events) >= 3 and {c["gap_steps"] for c in events} == {2}
    assert low_rec["accounting"]["causes"]["event"] == len(events)
    # threshold 1e9: no event; the next inference starts H - d = 45 actions after the arrival
    assert "event" not in high_rec["accounting"]["causes"]
    assert [c["gap_steps"] for c in high_rec["chunks"] if c["cause"] == "gap"] == [45]
    # same policy and seed: the first chunk is the same in both, what the bundle decides differs
    assert low_rec["actions"][:7] == high_rec["actions"][:7] and low_rec["chunks"] != high_rec["chunks"]


def test_trial_video_has_one_frame_per_step_with_the_strip(run_dir, tmp_path):  # noqa: F811
    import av

    from eventvla.sim.trials import VideoOptions

    rep = Replayer(run_dir / "bundle", run_dir / "finetune/final")
    path = tmp_path / "t.mp4"
    rec = rep.run_trial("gap5", "moving_target", trial=1, seed=4, time_limit_s=1.0,
                        video=VideoOptions(enabled=True, size=96, strip_px=32), video_path=path)
    with av.open(str(path)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == rec["steps"] == 30 and frames[0].shape == (128, 96, 3)
    assert rec["scheduler"]["gap_steps"] == 5 and rec["threshold"] is None and rec["seed"] == 5
    assert rec["task"] == "moving_target" and rec["condition"] == "dynamic"


def test_replay_resumes_and_refuses_other_parameters(run_dir, tmp_path):  # noqa: F811
    cfg = replay_cfg(run_dir, tmp_path / "r", method="sync", setting="static_obstacle", time_limit_s=1.0)
    replay(cfg)
    path = trial_path(tmp_path / "r" / "trials", "sync", "static_obstacle", 0)
    stamp = path.stat().st_mtime_ns
    replay(cfg)
    assert path.stat().st_mtime_ns == stamp  # skipped, not recomputed
    with pytest.raises(ValueError, match="other parameters"):
        replay(replay_cfg(run_dir, tmp_path / "r", method="sync", setting="static_obstacle", time_limit_s=1.5))
    rec = json.loads(path.read_text())
    # synchronous: the robot holds d ticks after each chunk runs out
    assert rec["accounting"]["initial_wait_ticks"] == 5 and rec["scheduler"]["name"] == "sync"


def test_noise_scale_reaches_the_policy_and_the_trial_fingerprint(run_dir, tmp_path):  # noqa: F811
    zero = Replayer(run_dir / "bundle", run_dir / "finetune/final", noise_scale=0.0)
    assert zero.policy.noise_scale == 0.0
    rec = zero.run_trial("gap5", "static_obstacle", trial=0, seed=3, time_limit_s=0.5)
    unit = Replayer(run_dir / "bundle", run_dir / "finetune/final").run_trial(
        "gap5", "static_obstacle", trial=0, seed=3, time_limit_s=0.5)
    assert rec["actions"] != unit["actions"]  # same world and seed, other samples
    with pytest.raises(ValueError, match="noise_scale"):
        Replayer(run_dir / "bundle", run_dir / "finetune/final", noise_scale=-1.0)
    cfg = replay_cfg(run_dir, tmp_path / "r", method="gap5", setting="static_obstacle", time_limit_s=0.5)
    replay(cfg)
    with pytest.raises(ValueError, match="other parameters"):  # a folder of standard samples is not resumed
        replay(replay_cfg(run_dir, tmp_path / "r", method="gap5", setting="static_obstacle", time_limit_s=0.5,
                          noise_scale=0.0))


def test_methods_map_to_the_papers_schedulers(run_dir):  # noqa: F811
    from eventvla.runtime.bundle import load_bundle
    from eventvla.sim.methods import scheduler_for

    bundle = load_bundle(run_dir / "bundle")
    got = {m: scheduler_for(bundle, m) for m in METHODS}
    assert got["rtc"].delay_steps == 8 and got["rtc"].gap_steps == 20
    assert build_scheduler(got["rtc"]).execution_horizon == 28  # s = g + d
    assert [got[f"gap{g}"].gap_steps for g in (0, 5, 25, 45)] == [0, 5, 25, 45]
    assert got["event"].delay_steps == 5 and got["event"].horizon == 50 and got["dynamicvla"].gap_steps == 0
    assert scheduler_for(bundle, "gap5", delay_steps=7).delay_steps == 7
    assert got["event_adaptive"].adaptive_margin and not got["event"].adaptive_margin
    assert {k: v for k, v in vars(got["event_adaptive"]).items() if k != "adaptive_margin"} == \
        {k: v for k, v in vars(got["event"]).items() if k != "adaptive_margin"}
    with pytest.raises(ValueError, match="unknown method"):
        scheduler_for(bundle, "ours")


@pytest.mark.parametrize("method", ["event", "gap5", "rtc"])
def test_lockstep_trials_equal_one_at_a_time(run_dir, method):  # noqa: F811
    rep = Replayer(run_dir / "bundle", run_dir / "finetune/final", render_size=96)
    together = rep.run_trials(method, "dynamic_obstacle", [0, 1, 2], seed=5, time_limit_s=1.0)
    alone = [rep.run_trial(method, "dynamic_obstacle", trial=i, seed=5, time_limit_s=1.0) for i in range(3)]
    assert len({json.dumps(r["actions"]) for r in together}) == 3  # three different trials
    for a, b in zip(together, alone, strict=True):
        assert (a["seed"], a["stages"], a["steps"]) == (b["seed"], b["stages"], b["steps"])
        assert [(c["cause"], c["start_tick"]) for c in a["chunks"]] == [(c["cause"], c["start_tick"]) for c in b["chunks"]]
        np.testing.assert_allclose(a["actions"], b["actions"], atol=1e-4)
        if method == "event":
            scores = [(x, y) for x, y in zip(a["ticks"]["score"], b["ticks"]["score"], strict=True) if x is not None]
            assert scores and np.allclose(*zip(*scores, strict=True), atol=1e-4)


def test_pooled_worlds_give_the_records_of_new_ones(run_dir):  # noqa: F811
    """The Replayer keeps its worlds between groups; one reused for another task and seed records
    byte-identically to a new Replayer's, and close() leaves the Replayer usable."""
    with Replayer(run_dir / "bundle", run_dir / "finetune/final") as rep:
        rep.run_trials("gap5", "moving_target", [0, 1], seed=5, time_limit_s=1.0)
        reused = rep.run_trials("gap5", "dynamic_obstacle", [1], seed=5, time_limit_s=1.0)
        rep.close()
        rebuilt = rep.run_trial("gap5", "dynamic_obstacle", trial=1, seed=5, time_limit_s=1.0)
    with Replayer(run_dir / "bundle", run_dir / "finetune/final") as fresh:
        new = fresh.run_trial("gap5", "dynamic_obstacle", trial=1, seed=5, time_limit_s=1.0)
    assert json.dumps(reused[0], sort_keys=True) == json.dumps(new, sort_keys=True) == json.dumps(rebuilt, sort_keys=True)


def test_trials_under_a_latency_model_record_their_delays(run_dir):  # noqa: F811
    from eventvla.runtime.latency import LatencyConfig
    from eventvla.sim.trials import TrialSettings, fingerprint

    rep = Replayer(run_dir / "bundle", run_dir / "finetune/final")
    spikes = LatencyConfig(kind="spikes", spike_prob=0.5, spike_factor=3.0)
    recs = rep.run_trials("gap45", "static_obstacle", [0, 1], seed=3, time_limit_s=3.0, latency=spikes)
    for rec in recs:
        sampled = rec["latency"]["sampled"]
        assert len(sampled) == rec["accounting"]["inferences"] and set(sampled) <= {5, 15}
        arrived = [c for c in rec["chunks"] if c["arrival_tick"] is not None]
        assert [c["delay_steps"] for c in arrived] == sampled[:len(arrived)]
        assert rec["accounting"]["deadline_misses"] == sum(d > 5 for d in sampled[:len(arrived)])
        assert np.isfinite(rec["actions"]).all()
    assert "latency" not in rep.run_trial("gap45", "static_obstacle", trial=0, seed=3, time_limit_s=0.5)
    base = dict(bundle_dir=str(run_dir / "bundle"), policy_dir=str(run_dir / "finetune/final"))
    assert fingerprint(TrialSettings(**base)) != fingerprint(TrialSettings(**base, latency=spikes))

    # the estimator's compute time: every evaluation takes 3 ticks (its slot is 2), so slots are missed
    slow = LatencyConfig(kind="trace", trace=[3])
    rec = rep.run_trials("event", "dynamic_obstacle", [0], seed=3, time_limit_s=3.0, estimator_latency=slow)[0]
    assert set(rec["estimator_latency"]["sampled"]) == {3} and rec["accounting"]["estimator_slot_misses"] > 0
    assert rec["accounting"]["estimator_evaluations"] <= len(rec["estimator_latency"]["sampled"])
    assert fingerprint(TrialSettings(**base)) != fingerprint(TrialSettings(**base, estimator_latency=slow))


def test_smoothness_of_a_known_trajectory():
    t = np.arange(10) / 30.0
    cubic = np.stack([t**3, np.zeros(10), np.zeros(10), np.zeros(10)], axis=1)
    s = smoothness(cubic)
    assert s["mean_jerk"] == pytest.approx(6.0, rel=1e-6) and s["max_jerk"] == pytest.approx(6.0, rel=1e-6)
    assert smoothness(cubic[:3])["mean_jerk"] is None


def test_replay_cli_reports_and_rejects_bad_input(run_dir, tmp_path):  # noqa: F811
    runner = CliRunner()
    out = tmp_path / "cli"
    args = ["replay", "--bundle", str(run_dir / "bundle"), "--policy", str(run_dir / "finetune/final"),
            "--output", str(out), "trials=1", "time_limit_s=0.5", "method=rtc", "setting=moving_target"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "rtc / moving_target (policy chunks): pick" in res.output and (out / "summary.json").is_file()
    rec = json.loads(trial_path(out / "trials", "rtc", "moving_target", 0).read_text())
    assert rec["accounting"]["initial_wait_ticks"] == 8 and rec["scheduler"]["execution_horizon"] == 28
    res = runner.invoke(app, [*args[:-2], "method=ours"])
    assert res.exit_code == 2 and "unknown method 'ours'" in res.output
    res = runner.invoke(app, ["replay", "--bundle", str(tmp_path / "none"), "--output", str(tmp_path / "x")])
    assert res.exit_code == 1 and "bundle" in res.output


def test_open_loop_replay_of_a_dataset_episode(run_dir, tmp_path):  # noqa: F811
    from eventvla.policy.synthetic import make_synthetic_dataset

    ds = make_synthetic_dataset(tmp_path / "ds", n_static=1, n_dynamic=1, frames=36, image_size=64, seed=2)
    pert = json.loads((ds / "meta/eventvla_episodes.jsonl").read_text().splitlines()[1])["perturbation_frames"]
    docs = {}
    for value in (0.0, 1e9):
        cfg = ReplayLogConfig(bundle_dir=str(bundle_with_threshold(run_dir, tmp_path, value)), dataset_dir=str(ds),
                              threshold_task="pick_place", output_dir=str(tmp_path / f"ol{value:g}"))
        docs[value] = replay_log(cfg)
        assert (tmp_path / f"ol{value:g}" / "episode_000001.png").stat().st_size > 1000
        saved = json.loads((tmp_path / f"ol{value:g}" / "episode_000001.json").read_text())
        assert saved == json.loads(json.dumps(docs[value]))
    low, high = docs[0.0], docs[1e9]
    assert low["episode"] == 1 and low["condition"] == "dynamic" and low["frames"] == 36
    assert [p["frame"] for p in low["perturbations"]] == pert and low["perturbations"][0]["t"] == pert[0] / 30
    # the same frames are scored (estimator every 2nd frame from each arrival), only the trigger differs
    assert high["scores"][0]["frame"] == 5 and not high["triggers"] and high["detected"] == 0
    assert low["triggers"] and low["triggers"][0]["frame"] == 7 and low["detected"] == 1
    assert all(s["score"] >= 0 for s in low["scores"])


def test_a_policy_returning_nan_stops_the_trial_safely_with_exit_code_5(run_dir, tmp_path):  # noqa: F811
    """A checkpoint whose action statistics are NaN (a corrupted file): every chunk is rejected, the runtime
    stops after three in a row with the robot holding, the trial record says why, the CLI exits 5."""
    policy = Path(shutil.copytree(run_dir / "finetune" / "final", tmp_path / "broken"))
    stats = json.loads((policy / "stats.json").read_text())
    key = next(k for k in stats if k.startswith("action"))
    stats[key] = {name: (np.full(np.shape(v), np.nan).tolist() if isinstance(v, list) else v)
                  for name, v in stats[key].items()}
    (policy / "stats.json").write_text(json.dumps(stats))
    out = tmp_path / "stopped"
    res = CliRunner().invoke(app, ["replay", "--bundle", str(run_dir / "bundle"), "--policy", str(policy),
                                   "--output", str(out), "trials=1", "time_limit_s=2", "method=gap5",
                                   "setting=static_obstacle"])
    assert res.exit_code == 5, res.output
    assert "stopped safely in 1 of 1 trials" in res.output and "non-finite" in res.output
    rec = json.loads(trial_path(out / "trials", "gap5", "static_obstacle", 0).read_text())
    assert rec["accounting"]["stopped"].startswith("3 inferences in a row rejected")
    assert np.isfinite(np.asarray(rec["actions"], float)).all()  # nothing unsafe was executed
    assert json.loads((out / "summary.json").read_text())["stopped"] == 1
