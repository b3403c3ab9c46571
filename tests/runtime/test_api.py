"""The integrator API end to end: Controller(bundle, tiny policy) driving the real MuJoCo world,
and the `eventvla export` command."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from eventvla.cli import app
from eventvla.policy.adapter import load_policy
from eventvla.runtime.api import BundleEstimator, Controller, observation_frame
from eventvla.runtime.bundle import load_bundle
from eventvla.runtime.loop import run_episode
from eventvla.sim.world import World, WorldConfig


@pytest.fixture(scope="module")
def policy(run_dir):
    return load_policy(run_dir / "finetune" / "final", device="cpu")


def test_estimator_anchor_from_the_policy_forward_equals_bundle_encoding(run_dir, policy):
    bundle = load_bundle(run_dir / "bundle")
    with World(WorldConfig(image_size=64, seed=2)) as world:
        obs = world.reset()
    est = BundleEstimator(bundle)
    out = policy.predict_chunk(policy.make_batch([observation_frame(obs, policy.cameras)]),
                               policy.flow_noise([0]))
    np.testing.assert_allclose(out.features.numpy(), est.encode(obs).numpy(), atol=1e-5)
    assert est.score(out.features[0], obs) == pytest.approx(est.score(est.encode(obs), obs), abs=1e-5)


@pytest.mark.parametrize("scheduler,kw", [("event", {}), ("rtc", {"delay_steps": 8})])
def test_controller_drives_the_world_in_sim_time(run_dir, policy, scheduler, kw):
    ctl = Controller(run_dir / "bundle", policy, scheduler=scheduler, task="pick_place", clock="sim", **kw)
    # 60 ticks: the event scheduler's gap request (tick 5 + H - d = 50) comes whatever the random
    # decoder scores (an event before it depends on the seed's weights, which lerobot 0.7 changed)
    steps = 60
    with World(WorldConfig(image_size=64, seed=3, time_limit_s=2.5)) as world:
        result = run_episode(world, ctl.runtime, max_steps=steps)
    s = result.summary
    assert result.actions.shape == (steps, 4) and np.isfinite(result.actions).all()
    assert s["starved_ticks"] == 0 and s["initial_wait_ticks"] == ctl.scheduler_config.delay_steps
    assert s["causes"]["initial"] == 1 and s["inferences"] >= 2
    json.dumps(ctl.records())
    if scheduler == "event":
        assert s["estimator_evaluations"] > 0
        starts = [c["start_tick"] for c in ctl.records()["chunks"] if c["cause"] == "gap"]
        events = [c for c in ctl.records()["chunks"] if c["cause"] == "event"]
        assert all(c["gap_steps"] < 45 for c in events) and (not starts or starts[0] <= 50)
    else:
        chunks = ctl.records()["chunks"]
        assert [c["start_tick"] for c in chunks[:2]] == [0, 28]
        assert chunks[1]["arrival_tick"] == 36 and chunks[1]["dropped"] == 8


def test_controller_wall_clock_returns_actions_while_inference_runs(run_dir, policy):
    with Controller(run_dir / "bundle", policy, scheduler="fixed_gap", gap_steps=5) as ctl:
        with World(WorldConfig(image_size=64, seed=4)) as world:
            obs = world.reset()
            for _ in range(25):
                obs = world.step(ctl.step(obs))
        s = ctl.summary()
    assert s["ticks"] == 25 and s["inferences"] >= 1


def test_controller_needs_a_calibrated_task(run_dir, policy):
    with pytest.raises(ValueError, match="task"):
        Controller(run_dir / "bundle", policy, scheduler="event", clock="sim")
    with pytest.raises(ValueError, match="calibrated tasks"):
        Controller(run_dir / "bundle", policy, scheduler="event", task="stacking", clock="sim")


def test_export_command_writes_a_bundle_and_reports_bad_input(run_dir, tmp_path):
    runner = CliRunner()
    out = tmp_path / "bundle"
    res = runner.invoke(app, ["export", "--policy", str(run_dir / "finetune/final"), "--decoder",
                              str(run_dir / "decoder"), "--thresholds", str(run_dir / "thresholds.json"),
                              "--output", str(out), "scheduler=event", "scheduler.beta=2.0"])
    assert res.exit_code == 0, res.output
    assert load_bundle(out).meta["scheduler"]["beta"] == 2.0 and (out / "config.yaml").is_file()
    res = runner.invoke(app, ["export", f"run_dir={tmp_path / 'empty'}"])
    assert res.exit_code == 1 and "missing" in res.output


def test_controller_featdist_trigger_scores_the_feature_distance_of_its_cameras(run_dir, policy):
    from eventvla.events.featdist import FeatureDistance

    bundle = load_bundle(run_dir / "bundle")
    ctl = Controller(bundle, policy, scheduler="event", task="pick_place", clock="sim", trigger="featdist")
    assert ctl.runtime.scheduler.threshold == pytest.approx(0.3)  # featdist's own threshold, not the decoder's
    est = ctl.runtime.estimator
    observations = []
    with World(WorldConfig(image_size=64, seed=3, time_limit_s=1.0)) as world:
        result = run_episode(world, ctl.runtime, max_steps=20, on_step=lambda t, o, a: observations.append(o))
        first = world.reset()
    ticks = result.records["ticks"]
    scored = [t["tick"] for t in ticks if t["score"] is not None]
    assert scored and scored[0] == ctl.scheduler_config.delay_steps  # from the first chunk's arrival
    anchor = policy.predict_chunk(policy.make_batch([observation_frame(first, policy.cameras)]),
                                  policy.flow_noise([0])).features
    for tick in scored[:3]:
        obs = observations[tick - 1] if tick else first  # observations[i] is the one after tick i
        want = FeatureDistance(2, cameras=[0])(anchor, est.encode(obs)).item()  # pick_place: front only
        assert ticks[tick]["score"] == pytest.approx(want, rel=1e-4, abs=1e-6)
    with pytest.raises(ValueError, match="trigger 'featdist' needs task"):
        BundleEstimator(bundle, trigger="featdist")


def test_an_estimator_that_declares_its_own_anchor_gets_encode_not_the_policy_features(run_dir, policy):
    seen = []

    class TimeAnchor:  # like the sim's perturbation oracle: the anchor is the request's time
        anchor_from_policy = False

        def encode(self, obs):
            return float(obs.t)

        def score(self, anchor, obs):
            seen.append(anchor)
            return 0.0

    ctl = Controller(run_dir / "bundle", policy, scheduler="event", task="pick_place", clock="sim",
                     estimator=TimeAnchor(), threshold=0.5)
    with World(WorldConfig(image_size=64, seed=3, time_limit_s=1.0)) as world:
        run_episode(world, ctl.runtime, max_steps=12)
    assert seen and all(a == 0.0 for a in seen)  # the anchor is the first observation's time, a float
