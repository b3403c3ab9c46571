"""Episode selection for training (eventvla.policy.data.select_episodes) from a dataset's sidecar."""

import pytest

from eventvla.episodes import EpisodeInfo, write_episode_infos
from eventvla.policy.data import select_episodes

# index: (task, condition)
EPISODES = {0: ("pick_place", "static"), 1: ("pick_place", "dynamic"), 2: ("moving_target", "static"),
            3: ("moving_target", "dynamic"), 4: ("pick_place", "static"), 5: ("moving_target", "dynamic")}


@pytest.fixture
def root(tmp_path):
    write_episode_infos(tmp_path, [EpisodeInfo(i, task, "do it", cond, 10) for i, (task, cond) in EPISODES.items()])
    return tmp_path


def test_conditions_select_their_episodes(root):
    assert select_episodes(root, "static") == [0, 2, 4]
    assert select_episodes(root, "dynamic") == [1, 3, 5]
    assert select_episodes(root, "all", exclude=[4]) == [0, 1, 2, 3, 5]


def test_by_task_replaces_the_condition_for_the_tasks_it_names(root):
    # Task 1 static only, Task 2 every episode (static and dynamic)
    assert select_episodes(root, "static", by_task={"moving_target": "all"}) == [0, 2, 3, 4, 5]
    assert select_episodes(root, "all", by_task={"pick_place": "dynamic"}) == [1, 2, 3, 5]


@pytest.mark.parametrize("condition, by_task, named", [
    ("most", {}, "episodes='most'"),
    ("static", {"moving_target": "some"}, "episodes_by_task.moving_target='some'"),
    ("static", {"stacking": "all"}, "episodes_by_task names ['stacking']"),
])
def test_bad_selections_are_named(root, condition, by_task, named):
    with pytest.raises(ValueError, match=named.replace("[", r"\[").replace("]", r"\]")):
        select_episodes(root, condition, by_task=by_task)


def test_an_empty_selection_names_what_selected_it(root):
    with pytest.raises(ValueError, match=r"no episodes selected by episodes=static \(episodes_by_task=\{'moving_target'"):
        select_episodes(root, "static", exclude=[0, 2, 4], by_task={"moving_target": "static"})
