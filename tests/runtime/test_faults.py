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


def test_the_adaptive_margin_plans_the_gap_with_the_measured_delay():
    """Every chunk takes 8 ticks, d = 5 is planned and g = H - d has no margin: with the fixed d each chunk
    after the first arrives 3 ticks after the buffer ran out; with the adaptive margin (P95 of the
    measured delays) the gap becomes H - 8 after the first arrival and nothing starves after it."""
    late = LatencyConfig(kind="trace", trace=[8])
    fixed = fixed_gap(H - D, late, policy=ramp_policy())
    adaptive = Runtime(build_scheduler(SchedulerConfig(name="fixed_gap", gap_steps=H - D, horizon=H, delay_steps=D,
                                                       adaptive_margin=True, margin_window=5)),
                       ramp_policy(), None, SimClock(latency=LatencyModel(late, seed=1)))
    with world() as w:
        plain = run_episode(w, fixed, max_steps=170)
    with world() as w:
        margin = run_episode(w, adaptive, max_steps=170)
    assert plain.summary["deadline_misses"] == margin.summary["deadline_misses"] == 4  # 8 > 5 every time
    assert plain.summary["starved_ticks"] == 3 * 3 and margin.summary["starved_ticks"] == 0
    chunks = margin.records["chunks"]
    assert chunks[0]["delay_estimate"] == D and [c["delay_estimate"] for c in chunks[1:]] == [8, 8, 8]
    assert [c["gap_steps"] for c in chunks[1:]] == [H - 8] * 3
    assert "adaptive margin P95 of 5" in repr(adaptive.scheduler)
    # a new episode plans with d again
    adaptive.reset()
    assert adaptive.scheduler.delay_estimate == D and adaptive.scheduler.planned_gap == H - D


def test_stale_frames_are_neither_scored_nor_sent_to_the_policy():
    """A camera stall from tick 50 to 69 (frames 0.5 s old, bound 0.1 s): the estimator scores nothing on
    those ticks, and the inference due at tick 50 (arrival 5 + g 45) waits for the first fresh frame."""
    scored = []

    class Counting:
        def encode(self, obs):
            return 0.0

        def score(self, anchor, obs):
            scored.append(round(obs.t * 30))
            return 0.0

    sched = build_scheduler(SchedulerConfig(name="event", horizon=H, delay_steps=D), threshold=1.0)
    rt = Runtime(sched, ramp_policy(), Counting(), SimClock(), max_frame_age_s=0.1)
    with world() as w:
        obs = w.reset()
        for tick in range(120):
            obs.image_age_s = 0.5 if 50 <= tick < 70 else 0.0
            obs = w.step(rt.step(obs))
    records = rt.accounting.to_dict()
    assert [c["start_tick"] for c in records["chunks"]][:2] == [0, 70]
    assert scored and not any(50 <= t < 70 for t in scored) and 70 not in scored  # 70: inference running
    summary = records["summary"]
    assert summary["stale_frames"]["inference"] == 20  # asked on every stale tick, refused each time
    assert summary["stale_frames"]["score"] == 10  # every 2nd tick of the stall was due to score
    assert all(f["age_s"] == 0.5 for f in records["stale_frames"])


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the death is the point
def test_a_dead_or_hung_wall_clock_worker_stops_the_runtime_within_one_tick():
    import time

    from eventvla.runtime.clock import ThreadClock

    def run(policy_kind: str, **clock_kw):
        def policy(request: InferenceRequest) -> ChunkResult:
            if request.chunk_id == 1:
                if policy_kind == "die":
                    raise SystemExit("worker killed")  # ends the thread, not only the job
                time.sleep(2.0)
            return ramp_policy()(request)

        sched = build_scheduler(SchedulerConfig(name="fixed_gap", gap_steps=10, horizon=H, delay_steps=D))
        rt = Runtime(sched, policy, None, ThreadClock(pace=False, **clock_kw))
        with world() as w:
            obs = w.reset()
            ticks = []
            with pytest.raises(RuntimeStopped) as stop:
                for tick in range(400):
                    ticks.append(tick)
                    obs = w.step(rt.step(obs))
                    time.sleep(0.01)
        start = rt.accounting.chunks[1].start_tick
        rt.close()
        return stop.value, ticks[-1] - start, rt.accounting

    err, ticks_after, acc = run("die")
    assert "worker thread died" in str(err) and acc.summary()["stopped"].endswith("the inference worker thread died")
    assert ticks_after <= 2 and acc.chunks[1].rejected  # the first tick after the death (the thread may need one)
    err, ticks_after, acc = run("hang", timeout_s=0.2)
    assert "still running after" in str(err) and 15 <= ticks_after <= 40  # 0.2 s of 10 ms ticks, plus stepping


def test_an_estimator_that_outlasts_its_slot_costs_the_next_slot_and_scores_late():
    """Every evaluation takes 3 ticks (planned 1; the 15 Hz slot is 2 ticks): each score counts from its
    last tick, every second due evaluation is skipped, and an event still fires, two ticks later."""
    class Rising:  # scores above the threshold from tick 20 on
        def encode(self, obs):
            return 0.0

        def score(self, anchor, obs):
            return 1.0 if round(obs.t * 30) >= 20 else 0.0

    def run(latency):
        sched = build_scheduler(SchedulerConfig(name="event", horizon=H, delay_steps=D), threshold=0.5)
        model = None if latency is None else LatencyModel(latency, seed=0)
        rt = Runtime(sched, ramp_policy(), Rising(), SimClock(), estimator_latency=model)
        with world() as w:
            return run_episode(w, rt, max_steps=40)

    prompt, slow = run(None), run(LatencyConfig(kind="trace", trace=[3]))
    assert prompt.summary["estimator_slot_misses"] == 0 and slow.summary["estimator_slot_misses"] > 3
    # prompt: due at 5, 7, ...: above from 21 and 23 -> event at 23; slow: evaluations at 5, 9, 13, ...,
    # 21 (counts at 23) and 25 (counts at 27) -> event at 27
    events = {name: [c["start_tick"] for c in r.records["chunks"] if c["cause"] == "event"]
              for name, r in (("prompt", prompt), ("slow", slow))}
    assert events["prompt"][0] == 23 and events["slow"][0] == 27
    # after the event's chunk arrives (tick 32), the slow one re-fires at 38 (32 counts at 34, 34 is missed)
    assert events["slow"][1] == 38
    scored = [t["tick"] for t in slow.records["ticks"] if t["score"] is not None]
    assert scored[:3] == [5, 9, 13]  # the row of the tick it ran on carries the score
