"""Every stage command answers a finished output the same way (eventvla.stage): the same config is done
(exit 0, nothing rewritten), another config exits 2 naming overwrite=true, overwrite=true runs again; and
a run folder copied elsewhere is the same run. On the smoke pipeline's own commands, through the CLI."""

import shlex
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from eventvla.cli import app

#: pipeline stage -> (its output folder under the run or the base cache, an override of another config)
STAGES = {
    "base-import": ("dataset", "topic_map.fps=15"),
    "train-base": ("train", "seed=7"),
    "import": ("dataset", "topic_map.fps=15"),
    "finetune": ("finetune", "seed=7"),
    "build-events": ("events", "seed=7"),
    "train-decoder": ("decoder", "seed=7"),
    "calibrate": ("calibration", "percentile=80"),
    "export": ("bundle", "seed=7"),
    "benchmark": ("benchmark", "seed=7"),
}


def _commands(stdout: str) -> dict[str, list[str]]:
    """The pipeline's ``[stage] .venv/bin/eventvla WORDS`` lines, as the words after ``eventvla``."""
    out = {}
    for line in stdout.splitlines():
        if line.startswith("[") and "] " in line and "/eventvla " in line:
            name, cmd = line[1:].split("] ", 1)
            out[name] = shlex.split(cmd)[1:]
    return out


def _output_dir(words: list[str]) -> Path:
    return Path(next(w.split("=", 1)[1] for w in words if w.startswith("output_dir=")))


def _snapshot(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}


def _invoke(words: list[str]):
    return CliRunner().invoke(app, words, catch_exceptions=False)


@pytest.fixture(scope="module")
def commands(smoke_run):
    assert smoke_run.returncode == 0, smoke_run.stderr[-3000:]
    found = _commands(smoke_run.stdout)
    assert set(STAGES) <= set(found), sorted(found)
    return found


@pytest.fixture(scope="module")
def copied(smoke_run, commands, tmp_path_factory):
    """The run folder copied elsewhere, and the commands with its paths."""
    moved = tmp_path_factory.mktemp("moved") / "run"
    shutil.copytree(smoke_run.run, moved, symlinks=True)
    old = str(smoke_run.run)
    return moved, {n: [w.replace(old, str(moved)) for w in words] for n, words in commands.items()}


@pytest.mark.parametrize("name", list(STAGES))
def test_the_same_config_on_a_finished_output_is_done_and_rewrites_nothing(name, commands, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    out = _output_dir(commands[name])
    before = _snapshot(out)
    res = _invoke(commands[name])
    assert res.exit_code == 0, res.output
    assert _snapshot(out) == before


@pytest.mark.parametrize("name", list(STAGES))
def test_another_config_on_a_finished_output_exits_2_naming_overwrite(name, commands):
    out = _output_dir(commands[name])
    before = _snapshot(out)
    res = _invoke([*commands[name], STAGES[name][1]])
    assert res.exit_code == 2, res.output
    assert "overwrite=true" in res.output and str(out) in res.output
    assert _snapshot(out) == before


@pytest.mark.parametrize("name", ["import", "finetune", "build-events", "train-decoder", "calibrate", "export",
                                  "benchmark"])
def test_a_copied_run_folder_is_the_same_run(name, copied):
    moved, words = copied
    out = _output_dir(words[name])
    assert str(out).startswith(str(moved))
    before = _snapshot(out)
    res = _invoke(words[name])
    assert res.exit_code == 0, res.output
    assert _snapshot(out) == before


@pytest.mark.slow
@pytest.mark.parametrize("name", ["import", "finetune", "build-events", "train-decoder", "calibrate", "export",
                                  "benchmark"])
def test_overwrite_runs_a_finished_stage_again(name, copied):
    _, words = copied
    out = _output_dir(words[name])
    marker = out / "_SUCCESS"
    before = marker.stat().st_mtime_ns
    res = _invoke([*words[name], "overwrite=true"])
    assert res.exit_code == 0, res.output
    assert marker.stat().st_mtime_ns > before


def test_print_config_of_every_stage_shows_overwrite(commands):
    for name in STAGES:
        words = commands[name]
        res = _invoke([*words[: words.index(next(w for w in words if "=" in w))], "--print-config"])
        assert res.exit_code == 0 and "overwrite:" in res.output, (name, res.output[-500:])
