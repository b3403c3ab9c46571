"""The two harness traps of closed-loop replay: what the robot holds before its first chunk, and the
frame RTC's leftover is given in (real MuJoCo world, real tiny pi05 through the adapter)."""

import dataclasses

import numpy as np
import pytest
import torch

from eventvla.policy.adapter import load_policy
from eventvla.runtime.api import observation_frame, policy_callable
from eventvla.runtime.clock import SimClock
from eventvla.runtime.loop import ChunkResult, InferenceRequest, Runtime
from eventvla.runtime.schedulers import SchedulerConfig, build_scheduler
from eventvla.sim.methods import METHODS, method_preset
from eventvla.sim.world import World, WorldConfig


def _held_after_first_inference(method: str, seed: int, hold_fn=None) -> tuple[bool, float]:
    """Runs ``method``'s scheduler until its first chunk arrives; (grasped, cube drop in m) then."""
    cfg = SchedulerConfig(**method_preset(method))
    sched = build_scheduler(cfg, threshold=1e9 if cfg.name == "event" else None)

    def never_used(request: InferenceRequest) -> ChunkResult:
        return ChunkResult(actions=np.repeat(request.observation.setpoint[None], cfg.horizon, 0))

    estimator = type("E", (), {"encode": lambda self, o: None, "score": lambda self, a, o: 0.0})()
    rt = Runtime(sched, never_used, estimator if sched.uses_estimator else None, SimClock(), hold_fn=hold_fn)
    with World(WorldConfig(task="moving_target", condition="static", seed=seed, render=False)) as world:
        obs = world.reset()
        z0 = world.cube_pos()[2]
        for _ in range(cfg.delay_steps):
            action = rt.step(obs)
            assert rt.accounting.ticks[-1].held  # nothing arrived yet: the robot holds
            obs = world.step(action)
        return world.grasped(), float(z0 - world.cube_pos()[2])


@pytest.mark.parametrize("method", sorted(METHODS))
def test_a_held_cube_is_still_held_when_the_first_chunk_arrives(method):
    for seed in (0, 1, 2):
        grasped, drop = _held_after_first_inference(method, seed)
        assert grasped and drop < 0.003, (method, seed, drop)


def test_holding_the_measured_state_drops_the_cube():
    """The trap the setpoint hold avoids: the measured opening is the cube's width, not the squeeze."""
    results = [_held_after_first_inference("rtc", seed, hold_fn=lambda o: o.state) for seed in (0, 1, 2)]
    assert all(not grasped or drop > 0.01 for grasped, drop in results), results


def test_runtime_without_a_setpoint_asks_for_hold_fn():
    rt = Runtime(build_scheduler(SchedulerConfig(name="sync")), lambda r: None, clock=SimClock())
    with pytest.raises(ValueError, match="hold_fn"):
        rt.step({"state": np.zeros(4, np.float32)})


@pytest.fixture(scope="module")
def policy(run_dir):
    return load_policy(run_dir / "finetune" / "final", device="cpu")


def test_actions_to_model_inverts_the_post_processing(policy):
    state = torch.tensor([[0.05, -0.02, 0.1, 0.5]])
    actions = state[:, None, :] + torch.linspace(-0.03, 0.03, 12)[None, :, None]
    model = policy.actions_to_model(actions, state)
    assert model.shape == (1, 12, policy.max_action_dim) and torch.all(model[..., policy.action_dim:] == 0)
    back = policy._postprocess(model[..., : policy.action_dim], state)
    torch.testing.assert_close(back, actions, atol=1e-5, rtol=0)


def test_rtc_guides_the_new_chunk_onto_the_leftover_in_absolute_space(policy):
    """The leftover is given in robot units and mapped into the *new* request's frame: the guided
    prefix then lands on the old chunk's remaining targets although the state moved 5 cm between
    the two requests; the old chunk's own model-space rows (the former behaviour) miss by about that."""
    rtc = policy.rtc(enabled=True, execution_horizon=28)
    with World(WorldConfig(image_size=64, seed=2, render=True)) as world:
        obs_a = world.reset()
    obs_b = dataclasses.replace(obs_a, state=obs_a.state + np.array([0.05, -0.04, 0.03, 0.0], np.float32))
    fn = policy_callable(rtc, seed=0)
    first = fn(InferenceRequest(observation=obs_a, tick=0, chunk_id=0, inference_delay=8, execution_horizon=28))
    left = first.actions[10:]
    req_b = InferenceRequest(observation=obs_b, tick=10, chunk_id=1, inference_delay=8,
                             prev_chunk_left_over=left, execution_horizon=28)
    guided = fn(req_b).actions[:8, :3]
    err = float(np.abs(guided - left[:8, :3]).mean())

    # the former behaviour: the old chunk's model-space rows, relative to the old state
    batch_a = policy.make_batch([observation_frame(obs_a, policy.cameras)])
    old_model = policy.predict_chunk(batch_a, policy.flow_noise([0])).actions_model[:, 10:]
    batch_b = rtc.make_batch([observation_frame(obs_b, policy.cameras)])
    stale = rtc.predict_chunk(batch_b, policy.flow_noise([1]), inference_delay=8, prev_chunk_left_over=old_model,
                              execution_horizon=28).actions[0, :8, :3].numpy()
    stale_err = float(np.abs(stale - left[:8, :3]).mean())
    assert err < 0.004 and stale_err > 0.02, (err, stale_err)
