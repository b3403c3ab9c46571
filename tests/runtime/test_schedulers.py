"""Scripted event sequences: each scheduler starts inferences at the expected ticks (sim time),
never stalls when g <= H - d, and the two-consecutive rule ignores a single spike."""

import json

import numpy as np
import pytest

from eventvla.runtime.blending import blend_weights
from eventvla.runtime.clock import SimClock, ThreadClock
from eventvla.runtime.loop import ChunkResult, Runtime, run_episode
from eventvla.runtime.schedulers import SchedulerConfig, build_scheduler

H, D, THRESHOLD = 50, 5, 1.0


class Obs(dict):
    """A minimal observation: the tick (scores are scripted by tick) and the robot state."""


class ScriptedPolicy:
    """Chunk i holds 100 * i + k in every dimension of action k."""

    def __init__(self, horizon=H):
        self.horizon, self.requests = horizon, []

    def __call__(self, request):
        self.requests.append(request)
        k = np.arange(self.horizon, dtype=np.float32)[:, None]
        actions = (100.0 * request.chunk_id + k).repeat(4, 1)
        return ChunkResult(actions=actions, features={"tick": request.observation["tick"]})


class ScriptedEstimator:
    """Score = 2 * threshold at the scripted ticks, else 0; records the anchors it was given."""

    def __init__(self, high_ticks):
        self.high, self.calls = set(high_ticks), []

    def encode(self, obs):
        return {"tick": obs["tick"]}

    def score(self, anchor, obs):
        self.calls.append((anchor["tick"], obs["tick"]))
        return 2 * THRESHOLD if obs["tick"] in self.high else 0.0


class TickWorld:
    """Counts ticks; the world keeps stepping while the robot holds."""

    def __init__(self):
        self.tick, self.done = 0, False

    def reset(self):
        self.tick = 0
        return Obs(tick=0, state=np.zeros(4, np.float32), setpoint=np.zeros(4, np.float32))

    def step(self, action):
        self.tick += 1
        return Obs(tick=self.tick, state=np.asarray(action, np.float32), setpoint=np.asarray(action, np.float32))


def _run(name, steps=200, high=(), **kw):
    cfg = SchedulerConfig(name=name, **kw)
    sched = build_scheduler(cfg, threshold=THRESHOLD if name == "event" else None)
    policy, est = ScriptedPolicy(cfg.horizon), ScriptedEstimator(high)
    rt = Runtime(sched, policy, est if name == "event" else None, SimClock())
    result = run_episode(TickWorld(), rt, max_steps=steps)
    json.dumps(result.records)  # JSON-able
    starts = [(c["start_tick"], c["cause"]) for c in result.records["chunks"]]
    return result, starts, policy, est


def test_event_without_events_uses_the_largest_stall_free_gap():
    result, starts, _, est = _run("event", steps=160)
    assert starts == [(0, "initial"), (50, "gap"), (100, "gap"), (150, "gap")]
    s = result.summary
    assert s["starved_ticks"] == 0 and s["initial_wait_ticks"] == D and s["deadline_misses"] == 0
    assert s["executed_per_chunk"]["min"] == s["executed_per_chunk"]["max"] == H
    # every 2nd tick from each arrival (5, 55, 105, 155), never during an inference
    ticks = [t for _, t in est.calls]
    assert ticks[:3] == [5, 7, 9] and all(5 <= t < 50 or 55 <= t < 100 or 105 <= t < 150 or t >= 155
                                          for t in ticks)
    assert {a for a, _ in est.calls} == {0, 50, 100, 150}  # anchors: the inferences' observations


def test_event_after_two_consecutive_exceedances_starts_at_once_and_blends():
    result, starts, _, _ = _run("event", steps=120, high=(21, 23))
    assert starts[:3] == [(0, "initial"), (23, "event"), (28 + 45, "gap")]
    chunk = result.records["chunks"][1]
    assert chunk["gap_steps"] == 18 and chunk["overlap"] == H - (18 + D) == 27
    # at arrival (tick 28) old chunk 0 has executed actions 0..22; blended with new chunk 1
    w = blend_weights(27, 1.2)
    expected = w * np.arange(23, 50) + (1 - w) * (100 + np.arange(27))
    np.testing.assert_allclose(result.actions[28:55, 0], expected, rtol=1e-6)
    np.testing.assert_allclose(result.actions[55:73, 0], 100 + np.arange(27, 45))
    assert result.summary["starved_ticks"] == 0
    assert result.summary["causes"] == {"initial": 1, "event": 1, "gap": 1}
    first = result.records["chunks"][0]
    assert first["executed"] == 28 - 5
    # merged[0] equals old[23] (w = 1): one step on from old[22] in each of the 4 dims
    assert chunk["jump"] == pytest.approx(2.0) and chunk["jump_max_abs"] == pytest.approx(1.0)


def test_single_spike_is_ignored_and_nonconsecutive_exceedances_do_not_fire():
    _, starts, _, _ = _run("event", steps=60, high=(21, 25, 29))
    assert starts == [(0, "initial"), (50, "gap")]


def test_event_count_restarts_with_each_new_anchor():
    # one exceedance at the end of chunk 0 (tick 49) and one at chunk 1's arrival (tick 55)
    _, starts, _, _ = _run("event", steps=70, high=(49, 55))
    assert starts == [(0, "initial"), (50, "gap")]


@pytest.mark.parametrize("gap", [0, 5, 25, 45])
def test_fixed_gap_starts_every_g_plus_d_ticks_blends_and_never_stalls(gap):
    result, starts, _, _ = _run("fixed_gap", steps=200, gap_steps=gap)
    assert [t for t, _ in starts] == list(range(0, 200, gap + D))
    assert result.summary["starved_ticks"] == 0
    overlaps = {c["overlap"] for c in result.records["chunks"][1:] if c["arrival_tick"] is not None}
    assert overlaps == {H - (gap + D)}
    assert result.summary["executed_per_chunk"]["max"] == gap + D


def test_sync_waits_during_every_inference():
    result, starts, _, _ = _run("sync", steps=170)
    assert [t for t, _ in starts] == [0, 55, 110, 165]
    s = result.summary
    assert s["starved_ticks"] == 3 * D and s["executed_per_chunk"]["max"] == H
    held = [t["tick"] for t in result.records["ticks"] if t["held"]]
    assert held[:10] == [0, 1, 2, 3, 4, 55, 56, 57, 58, 59]
    np.testing.assert_array_equal(result.actions[55:60, 0], np.full(5, 49.0))  # holds the last target


def test_dynamicvla_infers_continuously_and_drops_the_elapsed_actions():
    result, starts, _, _ = _run("dynamicvla", steps=100)
    assert [t for t, _ in starts] == list(range(0, 100, D))
    assert result.summary["starved_ticks"] == 0
    # chunk i arrives at tick 5(i+1) and executes from new[d:]
    np.testing.assert_allclose(result.actions[5:15, 0], [5, 6, 7, 8, 9, 105, 106, 107, 108, 109])
    assert {c["dropped"] for c in result.records["chunks"][:-1]} == {D}


def test_rtc_passes_delay_and_the_robot_unit_leftover_and_executes_from_new_d():
    result, starts, policy, _ = _run("rtc", steps=90, delay_steps=8, gap_steps=20)
    assert [t for t, _ in starts] == [0, 28, 56, 84]
    first, second = policy.requests[0], policy.requests[1]
    assert first.prev_chunk_left_over is None and first.inference_delay == 8
    assert second.inference_delay == 8 and second.execution_horizon == 28
    # at tick 28 chunk 0 has executed new[8:28]; the leftover is its rest [28:50] in robot units
    # (the policy maps it into the new request's model frame: PolicyHandle.actions_to_model)
    np.testing.assert_array_equal(second.prev_chunk_left_over[:, 0], np.arange(28, 50))
    assert second.prev_chunk_left_over.shape == (22, 4)
    np.testing.assert_allclose(result.actions[36:38, 0], [108, 109])
    assert result.summary["starved_ticks"] == 0 and result.summary["executed_per_chunk"]["max"] == 28


@pytest.mark.parametrize("name,kw", [("event", {}), ("fixed_gap", {"gap_steps": 0}),
                                     ("fixed_gap", {"gap_steps": 45}), ("dynamicvla", {}),
                                     ("rtc", {"delay_steps": 8, "gap_steps": 20})])
def test_never_stalls_when_gap_within_budget_even_with_random_events(name, kw):
    high = set(np.flatnonzero(np.random.default_rng(0).random(400) < 0.4).tolist())
    result, _, _, _ = _run(name, steps=400, high=high, **kw)
    assert result.summary["starved_ticks"] == 0 and result.summary["deadline_misses"] == 0


def test_gap_beyond_budget_stalls_and_is_counted():
    result, _, _, _ = _run("fixed_gap", steps=120, gap_steps=48)
    assert result.summary["starved_ticks"] > 0


def test_bad_parameters_fail_clearly():
    with pytest.raises(ValueError, match="threshold"):
        build_scheduler(SchedulerConfig(name="event"))
    with pytest.raises(ValueError, match="unknown scheduler"):
        build_scheduler(SchedulerConfig(name="often"))
    with pytest.raises(ValueError, match="divide"):
        _ = SchedulerConfig(estimator_hz=7.0).estimator_every
    with pytest.raises(ValueError, match="delay_steps"):
        build_scheduler(SchedulerConfig(name="sync", delay_steps=50))


def test_wall_clock_runs_the_same_scheduler_with_a_worker_thread():
    import time

    class SlowPolicy(ScriptedPolicy):
        def __call__(self, request):
            time.sleep(0.012)  # about 2-3 ticks at 200 Hz
            return super().__call__(request)

    cfg = SchedulerConfig(name="fixed_gap", horizon=20, delay_steps=3, gap_steps=10, control_hz=200.0)
    rt = Runtime(build_scheduler(cfg), SlowPolicy(20), clock=ThreadClock(control_hz=200.0))
    try:
        result = run_episode(TickWorld(), rt, max_steps=120)
    finally:
        rt.close()
    chunks = [c for c in result.records["chunks"] if c["arrival_tick"] is not None]
    assert len(chunks) >= 3
    assert all(c["delay_steps"] >= 1 and c["inference_s"] >= 0.012 for c in chunks)
    assert result.summary["deadline_misses"] == sum(c["delay_steps"] > 3 for c in chunks)


def test_sim_time_runs_are_reproducible():
    high = set(range(30, 60)) | set(range(120, 140))
    runs = []
    for _ in range(2):
        result, _, _, _ = _run("event", steps=200, high=high)
        chunks = [{k: v for k, v in c.items() if k != "inference_s"} for c in result.records["chunks"]]
        runs.append((chunks, result.records["ticks"], result.actions.tobytes()))
    assert runs[0] == runs[1]
    assert any(c["cause"] == "event" for c in runs[0][0])
