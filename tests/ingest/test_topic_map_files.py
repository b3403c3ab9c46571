"""A user's topic map lives in a folder of their own (``topic_map=/path/rig.yaml``), and conf/ ships
inside the package so that a non-editable install has every preset."""

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from typer.testing import CliRunner

import eventvla.config as config
from eventvla.cli import app
from eventvla.config import ConfigError, load_config
from eventvla.ingest import ImportConfig, import_logs

SIM_MAP = Path(config.CONF_DIR) / "topic_map" / "sim.yaml"


def user_map(folder: Path, text: str = "") -> Path:
    """The sim preset, renamed and with 32x32 images, in ``folder`` (outside the checkout)."""
    folder.mkdir(parents=True, exist_ok=True)
    body = SIM_MAP.read_text().replace("name: sim", "name: my_rig").replace("image_size: [64, 64]",
                                                                             "image_size: [32, 32]")
    path = folder / "my_rig.yaml"
    path.write_text(body + text)
    return path


def test_a_topic_map_in_the_users_own_folder_imports_a_log(make_log, cfg_for, tmp_path):
    rig = user_map(tmp_path / "elsewhere")
    log = make_log("pick_place/dynamic/ep000001.mcap", duration_s=1.0)
    cfg = cfg_for(log, f"topic_map={rig}", "topic_map.fps=15")  # overrides apply on top of the file
    assert (cfg.topic_map.name, cfg.topic_map.image_size, cfg.topic_map.fps) == ("my_rig", [32, 32], 15)
    report = import_logs(cfg)
    assert report.exit_code == 0 and report.episodes == 1
    from eventvla.lerobot_datasets import lerobot_dataset

    ds = lerobot_dataset("eventvla/dataset", root=tmp_path / "dataset")
    assert ds.meta.fps == 15 and tuple(ds[0]["observation.images.front"].shape) == (3, 32, 32)
    assert "name: my_rig" in (tmp_path / "dataset" / "import_config.yaml").read_text()


def test_a_relative_path_works_from_the_current_folder(tmp_path, monkeypatch):
    user_map(tmp_path / "maps")
    monkeypatch.chdir(tmp_path)
    assert load_config("import_logs", ImportConfig, ["topic_map=maps/my_rig.yaml"]).topic_map.name == "my_rig"


@pytest.mark.parametrize(("content", "needles"), [
    (None, ["no such file", "missing.yaml", "sim"]),
    ("fpss: 30\n", ["my_rig.yaml", "fpss"]),
    ("cameras: [\n", ["my_rig.yaml", "not a valid topic_map file"]),
])
def test_a_bad_topic_map_file_is_a_config_error_naming_the_file(tmp_path, content, needles):
    path = tmp_path / "missing.yaml" if content is None else user_map(tmp_path, content)
    with pytest.raises(ConfigError) as err:
        load_config("import_logs", ImportConfig, [f"topic_map={path}"])
    for needle in needles:
        assert needle in str(err.value), (needle, str(err.value))


def test_the_cli_takes_a_topic_map_path_and_reports_a_missing_one_with_exit_code_2(tmp_path):
    rig = user_map(tmp_path / "maps")
    res = CliRunner().invoke(app, ["import-logs", "x.mcap", f"topic_map={rig}", "--print-config"])
    assert res.exit_code == 0 and "name: my_rig" in res.output and "- 32" in res.output, res.output
    res = CliRunner().invoke(app, ["import-logs", "x.mcap", f"topic_map={tmp_path / 'nope.yaml'}"])
    assert res.exit_code == 2 and "nope.yaml" in res.output and "no such file" in res.output, res.output


def test_the_wheel_ships_every_config(tmp_path):
    """A non-editable install reads its configs from eventvla/conf inside the wheel."""
    import shutil

    root = Path(__file__).resolve().parents[2]
    src = tmp_path / "src"  # a copy: setuptools builds in the source tree (build/, *.egg-info)
    for name in ("eventvla", "conf"):
        shutil.copytree(root / name, src / name, symlinks=True, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(root / name, src / name)
    res = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                          "-w", str(tmp_path), str(src)], capture_output=True, text=True, timeout=300,
                         cwd=tmp_path, env={"PYTHONWARNINGS": "ignore", "PATH": "/usr/bin:/bin"})
    assert res.returncode == 0, res.stderr[-2000:]
    (wheel,) = tmp_path.glob("eventvla-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    shipped = {f"eventvla/conf/{p.relative_to(root / 'conf')}" for p in (root / "conf").rglob("*.yaml")}
    assert shipped and shipped <= names, sorted(shipped - names)
    assert "eventvla/conf/topic_map/sim.yaml" in names and "eventvla/conf/import_logs.yaml" in names
