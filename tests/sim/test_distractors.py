"""Distractors: scene changes that need no reaction. Off, the world is the one of before (MJCF, renders,
physics); on, they change pixels and nothing else, on a schedule of their own, and the logs and the
imported dataset keep them apart from the task perturbations."""

import hashlib
import json

import numpy as np
import pytest

from eventvla.sim.distractors import DISTRACTOR_KINDS, draw_schedule, scene_xml_bodies
from eventvla.sim.scene import scene_xml
from eventvla.sim.teleop import ScriptedTeleop
from eventvla.sim.world import World, WorldConfig

# Taken from the code before distractors existed (commit fff53d5): the MJCF and a teleop episode's
# renders and states. The shipped base policy and its key (tests/test_shipped_base.py) rest on them.
XML_SHA = {128: "9bd3229e95351fe6", 64: "fc70f2f096fc5bb6"}
EPISODE_SHA = {"pick_place": "647022f3c4a87681", "moving_target": "a397085902da83f3"}


def _digest(world: World, seed: int, steps: int = 90) -> tuple[str, list]:
    """Hash of every 15th tick's renders and every tick's state of a teleop episode, and its commands."""
    obs = world.reset()
    teleop, h, commands = ScriptedTeleop(world, seed=seed), hashlib.sha256(), []
    for i in range(steps):
        commands.append(action := teleop.act(obs))
        obs = world.step(action)
        if i % 15 == 0:
            for cam in ("front", "wrist"):
                h.update(obs.images[cam].tobytes())
        h.update(obs.state.tobytes())
    return h.hexdigest()[:16], commands


@pytest.mark.parametrize("size", [128, 64])
def test_the_mjcf_without_distractors_is_the_one_of_before(size):
    assert hashlib.sha256(scene_xml(size).encode()).hexdigest()[:16] == XML_SHA[size]
    assert scene_xml(size, extra_bodies="") == scene_xml(size)
    assert "distractor_walker" in scene_xml(size, extra_bodies=scene_xml_bodies())


@pytest.mark.parametrize("task", ["pick_place", "moving_target"])
def test_renders_and_states_without_distractors_are_the_ones_of_before(task):
    with World(WorldConfig(task=task, condition="dynamic", seed=3, image_size=32)) as world:
        assert world.cfg.distractors is False
        digest, _ = _digest(world, seed=3)
        assert digest == EPISODE_SHA[task] and world.distractors == []


def test_distractors_change_pixels_but_not_physics_teleop_or_perturbations():
    cfg = WorldConfig(task="pick_place", condition="dynamic", seed=4, image_size=32, render=True)
    on, off = World(WorldConfig(**{**cfg.__dict__, "distractors": True})), World(cfg)
    obs_on, obs_off = on.reset(), off.reset()
    np.testing.assert_array_equal(on.layout.cube_xy, off.layout.cube_xy)
    t_on, t_off = ScriptedTeleop(on, seed=4), ScriptedTeleop(off, seed=4)
    differing = 0
    while not off.done:
        a_on, a_off = t_on.act(obs_on), t_off.act(obs_off)
        np.testing.assert_array_equal(a_on, a_off)  # the operator does not react to them
        obs_on, obs_off = on.step(a_on), off.step(a_off)
        np.testing.assert_array_equal(obs_on.state, obs_off.state)
        differing += not np.array_equal(obs_on.images["front"], obs_off.images["front"])
    assert on.done and on.stages() == off.stages()
    assert [p.to_json() for p in on.perturbations] == [p.to_json() for p in off.perturbations]
    assert on.distractors and all(p.details["distractor"] for p in on.distractors)
    assert differing > 10
    with pytest.raises(ValueError, match="distractors"):
        on.configure(cfg)  # a world is built with or without the bodies
    on.close(), off.close()


def test_the_schedule_is_a_function_of_the_seed_with_distinct_kinds():
    a = draw_schedule(7, "moving_target", "static", 12.0)
    assert a == draw_schedule(7, "moving_target", "static", 12.0) != draw_schedule(8, "moving_target", "static", 12.0)
    kinds = [d.kind for d in a]
    assert 2 <= len(a) <= 3 and len(set(kinds)) == len(kinds) and set(kinds) <= set(DISTRACTOR_KINDS)
    assert all(0.8 <= d.t <= 11.0 for d in a) and list(np.diff([d.t for d in a]) >= 2.0).count(False) == 0
    assert len(draw_schedule(7, "moving_target", "static", 2.5)) <= 1  # none starts in the last second


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A static, a dynamic and a static distractor ``pick_place`` episode, recorded and imported."""
    from eventvla.config import load_config
    from eventvla.ingest import import_logs
    from eventvla.ingest.config import ImportConfig
    from eventvla.sim.record import EpisodeCounts, RecordConfig, record

    tmp = tmp_path_factory.mktemp("distractors")
    cfg = RecordConfig(output_dir=str(tmp / "logs"), task="pick_place", episodes=EpisodeCounts(
        static=1, dynamic=1, distractor_static=1), image_size=32, workers=1, time_limit_s=6.0)
    summary = record(cfg)
    import_logs(load_config("import_logs", ImportConfig, [f"inputs=[{tmp / 'logs'}]", f"output_dir={tmp / 'dataset'}",
                                                          "use_videos=false", "workers=1"]))
    return tmp, summary


def test_recorded_and_imported_as_distractors_not_perturbations(recorded):
    from eventvla.episodes import read_episode_infos
    from eventvla.sim.logs import read_metadata
    from eventvla.sim.record import DISTRACTOR_TOPIC

    tmp, summary = recorded
    by_seed = {(r["condition"], r["seed"]): r for r in summary["results"]}
    plain, distracted = by_seed[("static", 0)], by_seed[("static", 1)]
    assert "distractors" not in plain and distracted["distractors"] and not distracted["perturbations"]
    assert set(summary["success"]["pick_place"]) == {"static", "dynamic", "static_distractor"}
    stem = tmp / "logs" / "pick_place" / "static"
    assert "distractors" not in read_metadata(stem / "ep000000.mcap")["eventvla"]
    assert read_metadata(stem / "ep000001.mcap")["episode"]["distractor_topic"] == DISTRACTOR_TOPIC

    infos = {"/".join(i.source.rsplit("/", 2)[-2:]): i for i in read_episode_infos(tmp / "dataset")}
    marked = infos["static/ep000001.mcap"]
    assert marked.condition == "static" and marked.perturbation_frames == ()
    assert marked.distractor_kinds == tuple(d["kind"] for d in distracted["distractors"])
    # each marker on the first frame at or after its time (the importer's rule for every event)
    assert all(f / 30.0 >= d["t"] - 1 / 15 for f, d in zip(marked.distractor_frames, distracted["distractors"],
                                                           strict=True))
    assert infos["static/ep000000.mcap"].distractor_frames == () and infos["dynamic/ep000000.mcap"].perturbation_frames
    sidecar = (tmp / "dataset" / "meta" / "eventvla_episodes.jsonl").read_text().splitlines()
    assert sum("distractor_frames" in json.loads(line) for line in sidecar) == 1  # written only where there are
    features = json.loads((tmp / "dataset" / "meta" / "info.json").read_text())["features"]
    assert "event.distractor" not in features and "event.perturbation" in features


def test_expert_labels_stay_low_on_static_and_distractor_demos_and_rise_after_a_perturbation(recorded):
    """The clean-label diagnostic: the scripted expert's chunk at each anchor, re-simulated from the log,
    against the demonstration (the label before normalisation, x y)."""
    from eventvla.episodes import read_episode_infos
    from eventvla.events.build import episode_actions, episode_ranges
    from eventvla.events.labels import demo_chunks, prefix_mse
    from eventvla.lerobot_datasets import lerobot_dataset
    from eventvla.sim.expert_labels import ExpertLabelError, expert_chunks

    tmp, _ = recorded
    ds = lerobot_dataset("local/distractors", root=tmp / "dataset")
    ranges = episode_ranges(ds)
    top = {}
    for info in read_episode_infos(tmp / "dataset"):
        actions = episode_actions(ds, *ranges[info.episode_index])
        chunks = expert_chunks(info.source, actions, 50)
        assert chunks.shape == (len(actions) - 49, 50, 4)
        np.testing.assert_allclose(chunks[:, 0], actions[:len(chunks)], atol=1e-4)  # step 0 is the command given
        labels = prefix_mse(demo_chunks(actions, 50), chunks, 45, dims=[0, 1])
        top[(info.condition, bool(info.distractor_frames))] = labels.max()
        if info.perturbation_frames:
            p = info.perturbation_frames[0]
            assert labels[p - 20, -1] > 100 * max(labels[: p - 50].max(), 1e-9)  # spans the reaction: high
    assert top[("static", False)] < 1e-8 and top[("static", True)] < 1e-8 and top[("dynamic", False)] > 1e-4
    info = read_episode_infos(tmp / "dataset")[0]
    with pytest.raises(ExpertLabelError, match="not this episode's"):
        expert_chunks(info.source, episode_actions(ds, *ranges[info.episode_index]) + 0.01, 50)
    with pytest.raises(ExpertLabelError, match="MCAP"):
        expert_chunks(tmp / "missing.bag", np.zeros((60, 4)), 50)
