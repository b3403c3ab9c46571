"""``eventvla sim record`` and ``eventvla sim video`` end to end through the CLI."""

from pathlib import Path

from typer.testing import CliRunner

from eventvla.cli import app


def test_record_cli_writes_the_layout_and_reports_success(tmp_path):
    out = tmp_path / "logs"
    result = CliRunner().invoke(app, ["sim", "record", "-o", str(out), "sim_preset=tiny", "task=moving_target",
                                      "format=bag"])
    assert result.exit_code == 0, result.output
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*.bag")) == [
        "moving_target/dynamic/ep000000.bag", "moving_target/static/ep000000.bag"]
    assert "success 1/1" in result.output and (out / "record_summary.json").is_file()


def test_record_cli_bad_value_is_a_user_error(tmp_path):
    result = CliRunner().invoke(app, ["sim", "record", "-o", str(tmp_path), "format=zip"])
    assert result.exit_code == 2 and "format" in result.output
    result = CliRunner().invoke(app, ["sim", "record", "-o", str(tmp_path), "moved_hand_side=left"])
    assert result.exit_code == 2 and "'moved_hand_side': 'left', expected one of ('swerve', 'glance')" in result.output


def test_base_corpus_preset_composes():
    result = CliRunner().invoke(app, ["sim", "record", "--print-config", "sim_preset=base_corpus"])
    assert result.exit_code == 0
    assert "layout: scatter" in result.output and "static: 200" in result.output


def test_video_cli_writes_a_decodable_mp4(tmp_path):
    import av

    result = CliRunner().invoke(app, ["sim", "video", "-o", str(tmp_path), "task=moving_target",
                                      "condition=dynamic", "image_size=64"])
    assert result.exit_code == 0, result.output
    path = Path(result.output.strip().splitlines()[-1])
    assert path.name == "moving_target_dynamic_ep000000.mp4"
    with av.open(str(path)) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) > 60 and frames[0].shape == (64, 128, 3)


def test_replay_help_lists_every_method_and_setting_of_the_one_source():
    import re

    from eventvla.sim.methods import METHODS, SETTINGS

    result = CliRunner().invoke(app, ["replay", "--help"], env={"COLUMNS": "400", "TERMINAL_WIDTH": "400"})
    assert result.exit_code == 0
    text = re.sub(r"[\s│]+", "", result.output)  # rich wraps and boxes the help text
    assert "method=" + "|".join(METHODS) in text and "event_featdist" in METHODS
    assert "setting=" + "|".join(SETTINGS) in text
