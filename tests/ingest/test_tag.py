"""``eventvla tag-episodes`` on datasets lerobot's own API wrote (as lerobot-record writes them): the columns
and sidecar import-logs writes, rules and tags files, in place and into --output, twice = the same
dataset; bad input (an episode out of range, an unknown condition or column, no task column, a v2.1
dataset) fails naming what is wrong and leaves the dataset as it was."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from lerobot_recorded import CAMERAS, TASKS, record_dataset, write_v21_dataset
from typer.testing import CliRunner

from eventvla.cli import app
from eventvla.episodes import (
    CONDITION_COLUMN,
    EPISODE_FEATURES,
    EVENT_FEATURE,
    PERTURBATION_COLUMN,
    SIDECAR,
    TASK_COLUMN,
    infos_from_columns,
    read_episode_infos,
)

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """6 episodes of 12 frames; episodes 4 and 5 carry lerobot's second task string ("... moves the bin")."""
    return record_dataset(tmp_path_factory.mktemp("rec") / "dataset", episodes=6, frames=12, moved=(4, 5), size=16)


@pytest.fixture
def dataset(recorded, tmp_path):
    return Path(shutil.copytree(recorded, tmp_path / "dataset"))


def _run(*args) -> tuple[int, str]:
    res = CliRunner().invoke(app, ["tag-episodes", *map(str, args)])
    return res.exit_code, res.output


def _snapshot(root: Path) -> dict:
    """What must not change when tagging fails (and what twice must reproduce)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _data(root: Path) -> pa.Table:
    return pa.concat_tables([pq.read_table(f) for f in sorted((root / "data").glob("*/*.parquet"))])


def test_rules_write_the_columns_and_sidecar_of_import_logs_and_twice_is_the_same_dataset(dataset):
    code, out = _run(dataset, "static=[0-3]", "match={moves: dynamic}", "perturbations={4: [6]}",
                     "task_names={bin: bin_pick}")
    assert code == 0, out
    assert "tagged 6 episode(s)" in out and "bin_pick dynamic 2" in out and "bin_pick static 4" in out
    info = json.loads((dataset / "meta/info.json").read_text())
    for key, spec in {**EPISODE_FEATURES, PERTURBATION_COLUMN: EVENT_FEATURE}.items():  # import-logs' specs
        assert info["features"][key]["dtype"] == spec["dtype"] and tuple(info["features"][key]["shape"]) == spec["shape"]
    infos = read_episode_infos(dataset)
    assert [e.condition for e in infos] == ["static"] * 4 + ["dynamic"] * 2
    assert {e.task for e in infos} == {"bin_pick"} and infos[5].instruction == TASKS[1]
    assert infos[4].perturbation_frames == (6,) and infos[5].perturbation_frames == ()
    # the columns alone give the same tags (what lerobot's tools keep when they drop the sidecar)
    rebuilt = infos_from_columns(dataset)
    assert [(e.condition, e.task, e.perturbation_frames) for e in rebuilt] == \
        [(e.condition, e.task, e.perturbation_frames) for e in infos]
    table = _data(dataset)
    assert table[CONDITION_COLUMN].to_pylist().count(1) == 24 and set(table[TASK_COLUMN].to_pylist()) == {"bin_pick"}
    from eventvla.lerobot_datasets import lerobot_dataset

    ds = lerobot_dataset("local/dataset", root=dataset)
    assert ds.num_episodes == 6 and ds[0][f"observation.images.{CAMERAS[0]}"].shape == (3, 16, 16)
    first = _snapshot(dataset)
    assert _run(dataset, "static=[0-3]", "match={moves: dynamic}", "perturbations={4: [6]}",
                "task_names={bin: bin_pick}")[0] == 0
    assert _snapshot(dataset) == first  # byte for byte
    # a later run changes only what it names: the dataset's own tags are the first layer
    assert _run(dataset, "dynamic=[3]")[0] == 0
    assert [e.condition for e in read_episode_infos(dataset)] == ["static"] * 3 + ["dynamic"] * 3


def test_a_tags_file_into_output_leaves_the_source_as_it_was(dataset, tmp_path):
    before = _snapshot(dataset)
    tags = tmp_path / "tags.csv"
    tags.write_text("episode_index,condition,task,perturbation_frames\n"
                    + "".join(f"{i},static,reach,\n" for i in range(4)) + "4,dynamic,reach,3 9\n5,dynamic,reach,\n")
    out = tmp_path / "tagged"
    code, text = _run(dataset, "--tags", tags, "--output", out)
    assert code == 0, text
    assert _snapshot(dataset) == before
    assert [(e.condition, e.perturbation_frames) for e in read_episode_infos(out)][3:5] == \
        [("static", ()), ("dynamic", (3, 9))]
    # JSON the same way; an existing output needs overwrite=true (exit code 2)
    (tmp_path / "tags.json").write_text(json.dumps([{"episode_index": i, "condition": "static"} for i in range(6)]))
    code, text = _run(dataset, "--tags", tmp_path / "tags.json", "--output", out)
    assert code == 2 and "already exists" in text
    assert _run(dataset, "--tags", tmp_path / "tags.json", "--output", out, "overwrite=true")[0] == 0
    assert {e.condition for e in read_episode_infos(out)} == {"static"}
    assert {e.task for e in read_episode_infos(out)} == {"pick_up_the_cube_and_place_it_in_the_bin",
                                                          "pick_up_the_cube_while_someone_moves_the_bin"}


@pytest.mark.parametrize("args, message", [
    (["static=[0-9]"], "static: episode(s) 0-9 not in the dataset, which holds episodes 0..5"),
    (["static=[all]", "perturbations={7: [1]}"], "perturbations.7: episode(s) 7 not in the dataset"),
    (["static=[0-3]", "match={moves: moving}"], "episode 4: condition 'moving', expected one of ('static', 'dynamic')"),
    (["static=[0-3]"], "episode 4 has no condition"),
    (["static=[0-3]", "dynamic=[3-5]"], "episode 3 is in both static= and dynamic="),
    (["dynamic=[all]", "perturbations={2: [12]}"], "episode 2: perturbation frames [12] outside its 12 frames"),
    (["static=[all]", "perturbations={2: [5]}"], "episode 2: static, but with perturbation frames [5]"),
])
def test_bad_rules_fail_naming_what_is_wrong_and_change_nothing(dataset, args, message):
    before = _snapshot(dataset)
    code, out = _run(dataset, *args)
    assert code == 1 and message in out, out
    assert _snapshot(dataset) == before and not (dataset / SIDECAR).exists()


def test_a_tags_file_with_an_unknown_column_or_condition_fails_naming_the_row(dataset, tmp_path):
    bad = tmp_path / "tags.csv"
    bad.write_text("episode_index,condition,notes\n0,static,wobbly\n")
    code, out = _run(dataset, "--tags", bad)
    assert code == 1 and f"{bad}: row 1: unknown column(s) ['notes']" in out
    bad.write_text("episode_index,condition\n0,perturbed\n")
    code, out = _run(dataset, "--tags", bad, "static=[1-5]")
    assert code == 1 and "episode 0: condition 'perturbed', expected one of" in out
    bad.write_text("episode_index,condition\n6,static\n")
    code, out = _run(dataset, "--tags", bad)
    assert code == 1 and "row 1: episode 6 not in the dataset" in out


def test_a_dataset_without_a_task_column_fails_naming_it(dataset):
    info_path = dataset / "meta/info.json"
    info = json.loads(info_path.read_text())
    del info["features"]["task_index"]
    info_path.write_text(json.dumps(info, indent=4))
    for f in (dataset / "data").glob("*/*.parquet"):
        pq.write_table(pq.read_table(f).drop(["task_index"]), f)
    code, out = _run(dataset, "static=[all]")
    assert code == 1 and "no 'task_index' feature" in out and "no task column" in out


V21_COMMAND = "python -m lerobot.scripts.convert_dataset_v21_to_v30 --repo-id=local/old --root={root} --push-to-hub=false"


def test_a_v21_dataset_gets_lerobots_conversion_command(tmp_path):
    old = write_v21_dataset(tmp_path / "old")
    before = _snapshot(old)
    code, out = _run(old, "static=[all]")
    assert code == 1 and "codebase_version v2.1, expected v3.0" in out
    assert V21_COMMAND.format(root=old) in " ".join(out.split())
    res = CliRunner().invoke(app, ["train-base", f"dataset_dir={old}", f"output_dir={tmp_path / 'base'}"])
    assert res.exit_code == 1 and V21_COMMAND.format(root=old) in " ".join(res.output.split())  # every stage says so
    assert _snapshot(old) == before


@pytest.mark.slow
def test_the_conversion_command_named_for_a_v21_dataset_converts_it(tmp_path):
    # lerobot's own converter, run as the error message says (about 10 s: a fresh interpreter imports lerobot)
    old = write_v21_dataset(tmp_path / "old")
    command = V21_COMMAND.format(root=old).split()
    converted = subprocess.run([sys.executable, *command[1:]], capture_output=True, text=True, timeout=300)
    assert converted.returncode == 0, converted.stderr[-2000:]
    code, out = _run(old, "static=[all]")
    assert code == 0, out
    assert [e.condition for e in read_episode_infos(old)] == ["static", "static"]


def test_finetune_from_a_base_of_other_cameras_and_joints_fails_clearly(dataset, tmp_path):
    assert _run(dataset, "static=[all]")[0] == 0
    res = CliRunner().invoke(app, ["finetune", f"dataset_dir={dataset}", f"init_from={REPO / 'pipelines/base/default'}",
                                   f"output_dir={tmp_path / 'ft'}", "policy.image_size=84", "policy.device=cpu"])
    assert res.exit_code == 1
    assert "the base sees cameras ['observation.images.front', 'observation.images.wrist']" in res.output
    assert "train a base on this dataset" in res.output


def test_lerobots_delete_episodes_keeps_the_tags(dataset, tmp_path):
    from lerobot.datasets.dataset_tools import delete_episodes
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    assert _run(dataset, "static=[0-3]", "dynamic=[4-5]", "perturbations={5:[7]}", "task=bin_pick")[0] == 0
    source = LeRobotDataset("local/dataset", root=dataset, video_backend="pyav")
    delete_episodes(source, episode_indices=[1], output_dir=tmp_path / "deleted", repo_id="local/deleted")
    assert not (tmp_path / "deleted" / SIDECAR).exists()  # lerobot's tools drop the sidecar, keep the columns
    infos = read_episode_infos(tmp_path / "deleted")
    assert [(e.condition, e.perturbation_frames) for e in infos] == \
        [("static", ())] * 3 + [("dynamic", ()), ("dynamic", (7,))]
    assert {e.task for e in infos} == {"bin_pick"}
