"""The runtime under deployment faults (eventvla.runtime.loop, .latency): late chunks, policies that
raise or return NaN or the wrong shape, an estimator that fails. Each test asserts what the robot
was commanded, not only that nothing escaped."""

import numpy as np
import pytest

from eventvla.runtime.clock import SimClock
from eventvla.runtime.latency import LatencyConfig, LatencyModel
from eventvla.runtime.loop import ChunkResult, InferenceRequest, Runtime, RuntimeStopped, run_episode
from eventvla.runtime.schedulers import SchedulerConfig, build_scheduler
from eventvla.sim.world import World, WorldConfig

H, D = 50, 5


def ramp_policy(bad: dict | None = None):
    """Chunk k moves x by +1 mm per step from the request's setpoint; ``bad[k]`` replaces chunk k by
    'nan', 'shape' or 'raise'."""
    bad = bad or {}

    def policy(request: InferenceRequest) -> ChunkResult:
        kind = bad.get(request.chunk_id)
        if kind == "raise":
            raise RuntimeError("CUDA error: an illegal memory access")
        base = np.asarray(request.observation.setpoint, np.float32)
        actions = np.repeat(base[None], H, 0)
        actions[:, 0] += 0.001 * np.arange(1, H + 1)
        if kind == "nan":
            actions[10, 0] = np.nan
        if kind == "shape":
            actions = actions[:, :3]
        return ChunkResult(actions=actions)

    return policy


def fixed_gap(gap: int, latency: LatencyConfig | None = None, **kw) -> Runtime:
    sched = build_scheduler(SchedulerConfig(name="fixed_gap", gap_steps=gap, horizon=H, delay_steps=D))
    clock = SimClock(latency=None if latency is None else LatencyModel(latency, seed=1))
    return Runtime(sched, kw.pop("policy"), None, clock, **kw)


def world(task="moving_target"):
    return World(WorldConfig(task=task, condition="static", seed=2, render=False, time_limit_s=60))


def test_latency_models_are_seeded_and_named():
    assert [LatencyModel(LatencyConfig(), seed=0).sample(5) for _ in range(3)] == [5, 5, 5]
    a, b = LatencyModel(LatencyConfig(kind="jitter"), 3), LatencyModel(LatencyConfig(kind="jitter"), 3)
    draws = [a.sample(5) for _ in range(50)]
    assert draws == [b.sample(5) for _ in range(50)] and min(draws) >= 1 and len(set(draws)) > 2
    spikes = LatencyModel(LatencyConfig(kind="spikes", spike_prob=0.5, spike_factor=3.0), 0)
    assert set(spikes.sample(5) for _ in range(40)) == {5, 15}
    trace = LatencyModel(LatencyConfig(kind="trace", trace=[4, 9]), 0)
    assert [trace.sample(5) for _ in range(5)] == [4, 9, 4, 9, 4] and trace.sampled == [4, 9, 4, 9, 4]
    with pytest.raises(ValueError, match="latency.kind"):
        LatencyConfig(kind="gamma")
    with pytest.raises(ValueError, match="latency.trace"):
        LatencyConfig(kind="trace")


def test_a_late_chunk_holds_the_last_command_and_the_cube_stays_grasped():
    # g = H - d (zero margin) and the second inference takes 20 ticks instead of 5: the buffer runs dry
    rt = fixed_gap(H - D, LatencyConfig(kind="trace", trace=[5, 20, 5]), policy=ramp_policy())
    with world() as w:
        w.reset()
        assert w.grasped()  # moving_target starts holding the cube
        result = run_episode(w, rt, max_steps=110)
        held_to_the_end = w.grasped()
    chunks = result.records["chunks"]
    assert chunks[1]["delay_steps"] == 20 and chunks[1]["deadline_miss"]
    starved = [t["tick"] for t in result.records["ticks"] if t["held"] and t["tick"] >= D]
    assert starved == list(range(55, 70)) and result.summary["starved_ticks"] == 15
    last = result.actions[54]
    assert np.array_equal(result.actions[55:70], np.repeat(last[None], 15, 0))  # the last command, held
    assert held_to_the_end  # holding the command, not the measured state, keeps the gripper closed


@pytest.mark.parametrize("kind", ["nan", "shape", "raise"])
def test_a_bad_chunk_is_rejected_never_executed_and_retried(kind):
    rt = fixed_gap(20, policy=ramp_policy({1: kind}))
    with world() as w:
        result = run_episode(w, rt, max_steps=80)
    chunks = result.records["chunks"]
    assert chunks[1]["rejected"] and chunks[1]["arrival_tick"] is None
    assert {"nan": "non-finite", "shape": "shape (50, 3)", "raise": "CUDA error"}[kind] in chunks[1]["rejected"]
    assert np.isfinite(result.actions).all() and result.actions.shape == (80, 4)
    # chunk 0 goes on executing; the scheduler asks again in the tick the rejection came back
    assert chunks[2]["start_tick"] == chunks[1]["start_tick"] + D and chunks[2]["rejected"] is None
    assert [t["chunk_id"] for t in result.records["ticks"][25:35]] == [0] * 10  # then chunk 2 from tick 35
    executed = {t["chunk_id"] for t in result.records["ticks"]}
    assert 1 not in executed and result.summary["rejected_chunks"] == 1 and result.summary["stopped"] is None


def test_repeated_failures_stop_safely_with_the_reason():
    rt = fixed_gap(20, policy=ramp_policy({1: "raise", 2: "nan", 3: "raise", 4: "raise"}))
    with world() as w:
        obs = w.reset()
        commands = []
        with pytest.raises(RuntimeStopped, match="3 inferences in a row rejected"):
            for _ in range(200):
                commands.append(rt.step(obs))
                obs = w.step(commands[-1])
    assert np.isfinite(commands).all()
    assert rt.accounting.summary()["stopped"].startswith("3 inferences in a row rejected")
    assert rt.accounting.summary()["rejected_chunks"] == 3
    # run_episode ends the episode there (the robot holds) instead of raising
    with world() as w:
        result = run_episode(w, fixed_gap(20, policy=ramp_policy({1: "raise", 2: "raise", 3: "raise"})), 200)
    assert result.summary["stopped"] and result.steps < 200 and np.isfinite(result.actions).all()


@pytest.mark.parametrize("failure", ["raise", "nan"])
def test_a_failing_estimator_falls_back_to_the_gap_schedule(failure):
    class Broken:
        def encode(self, obs):
            return 0.0

        def score(self, anchor, obs):
            if failure == "raise":
                raise RuntimeError("estimator worker died")
            return float("nan")

    sched = build_scheduler(SchedulerConfig(name="event", horizon=H, delay_steps=D), threshold=0.0)
    rt = Runtime(sched, ramp_policy(), Broken(), SimClock())
    with world() as w:
        result = run_episode(w, rt, max_steps=120)
    s = result.summary
    assert s["causes"] == {"initial": 1, "gap": 2}  # no event storm: a threshold of 0 would fire on any score
    assert [c["start_tick"] for c in result.records["chunks"]] == [0, 50, 100]  # the longest gap, H - d
    assert s["estimator_failures"] > 20 and s["estimator_evaluations"] == 0
    assert np.isfinite(result.actions).all()
