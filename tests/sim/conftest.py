"""Helpers of the sim tests: run a scripted teleop episode without rendering."""

import pytest

from eventvla.sim.teleop import ScriptedTeleop
from eventvla.sim.world import World, WorldConfig


def run_teleop(task, condition, seed, reaction_delay_s=0.3, render=False, actions=None, moved_hand_side="swerve",
               **world):
    """Runs one episode to ``done``; returns (world, teleop, observations). The world is closed.
    ``actions``, a list, receives every command sent."""
    w = World(WorldConfig(task=task, condition=condition, seed=seed, render=render, **world))
    obs = w.reset()
    teleop = ScriptedTeleop(w, reaction_delay_s=reaction_delay_s, seed=seed, moved_hand_side=moved_hand_side)
    observations = [obs]
    while not w.done:
        action = teleop.act(obs)
        if actions is not None:
            actions.append(action.tolist())
        obs = w.step(action)
        observations.append(obs)
    w.close()
    return w, teleop, observations


@pytest.fixture
def teleop_episode():
    return run_teleop
