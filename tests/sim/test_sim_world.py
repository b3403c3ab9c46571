"""The MuJoCo world: determinism, observations, stage checks, and a protocol that reacts to any driver."""

import numpy as np
import pytest

from eventvla.sim.scene import OBSTACLE_PARK
from eventvla.sim.world import World, WorldConfig


def test_reset_is_deterministic_and_observation_has_the_pinned_shapes():
    cfg = WorldConfig(task="pick_place", condition="static", image_size=64, seed=5)
    with World(cfg) as a, World(cfg) as b:
        oa, ob = a.reset(), b.reset()
        for _ in range(5):
            oa, ob = a.step(oa.state + [0.01, 0, 0, 0]), b.step(ob.state + [0.01, 0, 0, 0])
        assert set(oa.images) == {"front", "wrist"}
        for cam in oa.images:
            assert oa.images[cam].shape == (64, 64, 3) and oa.images[cam].dtype == np.uint8
            np.testing.assert_array_equal(oa.images[cam], ob.images[cam])
        assert oa.state.dtype == np.float32 and oa.state.shape == (4,)
        np.testing.assert_array_equal(oa.state, ob.state)
        assert oa.t == pytest.approx(5 / 30) and "cube" in oa.instruction
    with World(WorldConfig(seed=6, render=False)) as c:
        c.reset()
        assert not np.allclose(c.cube_pos(), a.cube_pos())  # the layout varies with the seed


def test_joint_states_are_sampled_at_100_hz():
    with World(WorldConfig(render=False)) as w:
        obs = w.reset()
        times = [0.0]
        for _ in range(30):
            w.step(obs.state)
            times += [t for t, _, _ in w.joint_samples]
        assert np.allclose(np.diff(times), 0.01) and times[-1] == pytest.approx(1.0)


def test_gripper_really_grasps_and_lifts_the_cube():
    with World(WorldConfig(render=False, seed=2)) as w:
        w.reset()
        cube = w.cube_pos()
        for target in ([*cube[:2], 0.08, 1], [*cube[:2], cube[2], 1], [*cube[:2], cube[2], 0], [*cube[:2], 0.12, 0]):
            for _ in range(25):
                w.step(np.array(target))
        assert w.grasped() and w.cube_pos()[2] > 0.1
        assert w.stages() == {"pick": True, "avoid": False, "place": False, "full": False}


def test_idle_robot_succeeds_at_nothing_and_times_out():
    with World(WorldConfig(render=False, time_limit_s=1.0)) as w:
        obs = w.reset()
        while not w.done:
            w.step(obs.state)
        assert w.t == pytest.approx(1.0) and not any(w.stages().values()) and w.perturbations == []


def test_bad_config_names_the_field():
    with pytest.raises(ValueError, match="condition"):
        WorldConfig(condition="windy")


def _straight_driver(w):
    """Not the teleop: grasp, lift, then a straight line to the plate that ignores the hand."""
    cube, plate = w.cube_pos(), w.plate_pos()
    plan = [([*cube[:2], 0.08, 1], 25), ([*cube[:2], cube[2], 1], 20), ([*cube[:2], cube[2], 0], 12),
            ([*cube[:2], 0.11, 0], 15)]
    for target, n in plan:
        for _ in range(n):
            yield np.array(target)
    start = np.array([*cube[:2], 0.11])
    goal = np.array([*plate[:2], 0.11])
    for k in range(1, 60):
        yield np.array([*(start + (goal - start) * min(k / 45, 1.0)), 0])


def test_obstruction_follows_whatever_drives_the_robot():
    """A policy that ignores the hand gets it put on its own straight path, then collides with it."""
    with World(WorldConfig(task="pick_place", condition="dynamic", seed=1, render=False)) as w:
        w.reset()
        cube, plate = w.cube_pos()[:2], w.plate_pos()[:2]
        for action in _straight_driver(w):
            w.step(action)
        assert w.perturbations and w.perturbations[0].kind == "obstacle_moved"
        spot = np.array(w.perturbations[0].details["to"])
        line = (plate - cube) / np.linalg.norm(plate - cube)
        offset = spot - cube
        assert abs(offset[0] * line[1] - offset[1] * line[0]) < 0.02  # on the driver's own line
        assert w.obstacle_contact and w.stages()["pick"] and not w.stages()["avoid"]


def test_obstacle_contact_sensors_see_exactly_the_contacts_mujoco_lists():
    """The latch reads two contact sensors; on every physics step they must agree with a scan of
    ``data.contact`` for a pair of the obstacle and the palm, a finger or the cube."""
    import types

    import mujoco

    with World(WorldConfig(task="pick_place", condition="dynamic", seed=1, render=False)) as w:
        w.reset()
        g = {n: w.model.geom(n).id for n in ("obstacle", "palm", "finger_left", "finger_right", "cube")}
        touch = {g["palm"], g["finger_left"], g["finger_right"], g["cube"]}
        seen = []

        def step(m, d):
            mujoco.mj_step(m, d)
            pairs = d.contact.geom[:d.ncon].tolist()
            scan = any((a == g["obstacle"] and b in touch) or (b == g["obstacle"] and a in touch) for a, b in pairs)
            seen.append((scan, bool(d.sensordata[0] or d.sensordata[1])))

        w._mj = types.SimpleNamespace(mj_step=step)
        for action in _straight_driver(w):
            w.step(action)
        scans, sensors = zip(*seen, strict=True)
        assert any(scans) and scans == sensors
        assert w.obstacle_contact


def test_static_obstacle_stays_and_plate_never_moves_in_static_conditions(teleop_episode):
    w, _, _ = teleop_episode("pick_place", "static", 4)
    assert w.perturbations == [] and not np.allclose(w.obstacle_pos()[:2], OBSTACLE_PARK[:2])
    np.testing.assert_allclose(w.plate_pos()[:2], w.layout.plate_xy)
    w, _, _ = teleop_episode("moving_target", "static", 4)
    assert w.perturbations == []
    np.testing.assert_allclose(w.plate_pos()[:2], w.layout.plate_xy)


def test_reset_with_a_new_config_equals_a_fresh_world(teleop_episode):
    from eventvla.sim.teleop import ScriptedTeleop

    def roll(world, cfg):
        obs = world.reset(cfg)
        teleop = ScriptedTeleop(world, seed=cfg.seed)
        for _ in range(90):
            obs = world.step(teleop.act(obs))
        return obs

    first, second = (WorldConfig(task="moving_target", condition="dynamic", seed=s, image_size=32) for s in (1, 2))
    with World(first) as reused, World(second) as fresh:
        roll(reused, first)
        a, b = roll(reused, second), roll(fresh, second)
        np.testing.assert_array_equal(a.state, b.state)
        np.testing.assert_array_equal(a.images["front"], b.images["front"])
        assert [p.t for p in reused.perturbations] == [p.t for p in fresh.perturbations]
        with pytest.raises(ValueError, match="image_size"):
            reused.reset(WorldConfig(image_size=64))
