"""The scripted teleoperator: completes every task and condition, reacts after its reaction delay."""

import numpy as np
import pytest

SEEDS = (0, 1, 2)


@pytest.mark.parametrize("task", ["pick_place", "moving_target"])
@pytest.mark.parametrize("condition", ["static", "dynamic"])
@pytest.mark.parametrize("layout", ["default", "scatter"])
def test_teleop_completes_the_task(teleop_episode, task, condition, layout):
    for seed in SEEDS:
        w, _, _ = teleop_episode(task, condition, seed, layout=layout)
        assert w.stages() == {"pick": True, "avoid": True, "place": True, "full": True}, (task, condition, seed, layout)
        assert not w.obstacle_contact and w.t < 9.0
        if condition == "dynamic" and layout == "default":  # a short scattered transport may leave no room
            assert w.perturbations, "a dynamic episode without perturbation"


def _plan_changes(teleop, jump_m):
    times = np.array([t for t, _, _ in teleop.plan_log])
    waypoints = np.array([p[:2] for _, p, _ in teleop.plan_log])
    moved = np.r_[False, np.linalg.norm(np.diff(waypoints, axis=0), axis=1) > jump_m]
    return times[moved]


@pytest.mark.parametrize("task,jump_m", [("pick_place", 0.01), ("moving_target", 1e-3)])
@pytest.mark.parametrize("delay_s", [0.3, 0.5])
def test_plan_changes_after_the_reaction_delay_not_before(teleop_episode, task, jump_m, delay_s):
    step = 1 / 30
    for seed in SEEDS:
        w, teleop, _ = teleop_episode(task, "dynamic", seed, reaction_delay_s=delay_s)
        changes = _plan_changes(teleop, jump_m)
        assert w.perturbations
        for p in w.perturbations:
            after = changes[changes >= p.t - 1e-9] - p.t
            assert after.size, f"no reaction to {p}"
            # The plate starts sliding one control step after its event is logged.
            assert delay_s - 1e-6 <= after[0] <= delay_s + step + 0.1, (seed, p, after[0])


def test_motion_is_smooth_and_bounded(teleop_episode):
    _, _, obs = teleop_episode("pick_place", "dynamic", 0)
    states = np.array([o.state[:3] for o in obs])
    speed = np.linalg.norm(np.diff(states, axis=0), axis=1) * 30
    assert speed.max() < 0.35  # m/s (the operator's cap is <= 0.25; tracking overshoot is small)
    accel = np.linalg.norm(np.diff(states, n=2, axis=0), axis=1) * 900
    assert np.percentile(accel, 99) < 3.0  # m/s^2


def test_operators_vary_per_episode():
    from eventvla.sim.teleop import ScriptedTeleop
    from eventvla.sim.world import World, WorldConfig

    with World(WorldConfig(render=False)) as w:
        a, b = ScriptedTeleop(w, seed=1), ScriptedTeleop(w, seed=2)
        assert a.vmax != b.vmax and a.carry_z != b.carry_z
        assert ScriptedTeleop(w, seed=1).vmax == a.vmax


def _pass_offset_y(world, observations):
    """How far in y the gripper passes the standing hand at its closest (negative: in front of it)."""
    xy = np.array([o.state[:2] for o in observations])
    closest = int(np.argmin(np.linalg.norm(xy - world.layout.obstacle_xy, axis=1)))
    return float(xy[closest, 1] - world.layout.obstacle_xy[1])


@pytest.mark.parametrize("layout", ["default", "scatter"])
def test_a_standing_hand_is_always_passed_on_the_same_side(teleop_episode, layout):
    # One rule (in front of the hand), whatever centimetres the hand sits off the straight path: the
    # demonstrations of a static obstacle are unimodal. The old rule split them about 13 to 17.
    seeds = range(40, 52) if layout == "default" else range(40, 46)
    offsets = []
    for seed in seeds:
        w, _, obs = teleop_episode("pick_place", "static", seed, layout=layout)
        assert w.stages()["full"], (layout, seed)
        offsets.append(_pass_offset_y(w, obs))
    if layout == "default":  # paths run left to right: always in front
        assert max(offsets) < -0.05, offsets


def _moved_hand_offsets_y(world, observations):
    """For each hand moved into the path: how far in y the gripper passes it at its closest."""
    ts = np.array([o.t for o in observations])
    xy = np.array([o.state[:2] for o in observations])
    moves = [p for p in world.perturbations if p.kind == "obstacle_moved"]
    offsets = []
    for i, move in enumerate(moves):
        after = moves[i + 1] if i + 1 < len(moves) else None
        window = (ts >= move.t) & (ts <= (after.t if after else ts[-1]))
        hand = np.asarray(move.details["to"])
        closest = int(np.argmin(np.linalg.norm(xy[window] - hand, axis=1)))
        offsets.append(float(xy[window][closest, 1] - hand[1]))
    return offsets


def test_moved_hand_side_glance_passes_a_moved_hand_by_the_standing_hands_rule(teleop_episode):
    # Left-to-right paths (the default layout): the standing hand's rule passes in front (smaller y).
    # "swerve" (the default) takes the side the path already runs, which for a hand put on the
    # gripper's heading splits the episodes between the two sides.
    sides = {}
    for rule in ("swerve", "glance"):
        firsts = []
        for seed in range(41, 48):
            w, _, obs = teleop_episode("pick_place", "dynamic", seed, moved_hand_side=rule)
            assert w.stages()["full"] and not w.obstacle_contact, (rule, seed)
            firsts.append(_moved_hand_offsets_y(w, obs)[0])
        sides[rule] = np.sign(firsts)
    assert (sides["glance"] < 0).all(), sides
    assert (sides["swerve"] > 0).any() and (sides["swerve"] < 0).any(), sides


def test_scatter_layouts_cover_the_table_and_stay_doable():
    from eventvla.sim.scene import sample_layout

    rng = np.random.default_rng(0)
    pick = [sample_layout(rng, "pick_place", "static", "scatter") for _ in range(300)]
    moving = [sample_layout(rng, "moving_target", "static", "scatter") for _ in range(300)]
    # Every direction of travel (not only left to right) and plates on both sides of the gripper.
    travel = np.array([lay.plate_xy - lay.cube_xy for lay in pick + moving])
    angles = np.degrees(np.arctan2(travel[:, 1], travel[:, 0]))
    assert np.histogram(angles, bins=8, range=(-180, 180))[0].min() > 10
    assert all(np.linalg.norm(lay.plate_xy - lay.cube_xy) >= 0.28 for lay in pick)
    assert all(np.linalg.norm(lay.plate_xy - lay.cube_xy) >= 0.12 for lay in moving)
    assert all(np.allclose(lay.hand_start[:2], lay.cube_xy) and lay.holding for lay in moving)
