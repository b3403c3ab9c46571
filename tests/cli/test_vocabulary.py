"""One name per concept: the renamed config keys and flags keep working for one release, with a warning that
names the new one; -d means --dataset and -p --policy wherever they appear."""

import re

from typer.testing import CliRunner

from eventvla.cli import app


def _config(words: list[str]):
    res = CliRunner().invoke(app, [*words, "--print-config"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    return res.output


def test_renamed_keys_still_set_the_new_one_with_a_warning():
    out = _config(["build-events", "checkpoint=runs/x/finetune/final"])
    assert "config key 'checkpoint' is deprecated" in out and "use 'policy_dir'" in out
    assert re.search(r"^policy_dir: runs/x/finetune/final$", out, re.M)
    out = _config(["calibrate", "thresholds_path=runs/x/t.json"])
    assert "use 'thresholds'" in out and re.search(r"^thresholds: runs/x/t.json$", out, re.M)


def test_the_new_keys_and_flags_give_no_warning():
    out = _config(["build-events", "--policy", "runs/x/final", "--dataset", "runs/x/dataset"])
    assert "deprecated" not in out
    assert re.search(r"^policy_dir: runs/x/final$", out, re.M) and re.search(r"^dataset_dir: runs/x/dataset$", out, re.M)
    assert re.search(r"^dataset_dir: runs/x/dataset$", _config(["replay-log", "-d", "runs/x/dataset"]), re.M)
    assert re.search(r"^policy_dir: runs/x/final$", _config(["export", "-p", "runs/x/final"]), re.M)


def test_the_old_flags_still_work_with_a_warning_naming_the_new_one():
    out = _config(["export", "-d", "runs/x/decoder"])
    assert "-d is deprecated" in out and "use --decoder" in out
    assert re.search(r"^decoder_dir: runs/x/decoder$", out, re.M)
    out = _config(["calibrate", "-d", "runs/x/decoder"])
    assert re.search(r"^decoder_dir: runs/x/decoder$", out, re.M) and "use --decoder" in out
    out = _config(["build-events", "-c", "runs/x/final"])
    assert "use --policy/-p" in out and re.search(r"^policy_dir: runs/x/final$", out, re.M)


def _commands(group):
    for cmd in group.commands.values():
        if hasattr(cmd, "commands"):
            yield from _commands(cmd)
        else:
            yield cmd


def test_no_short_flag_means_two_things():
    import typer.main

    meanings: dict[str, set[str]] = {}
    for cmd in _commands(typer.main.get_command(app)):
        for param in cmd.params:
            if param.param_type_name == "option" and not param.hidden:
                longs = [o for o in param.opts if o.startswith("--")]
                for short in (o for o in param.opts if re.fullmatch(r"-[a-zA-Z]", o)):
                    meanings.setdefault(short, set()).update(longs)
    assert {k: v for k, v in meanings.items() if len(v) > 1} == {}
    assert meanings["-d"] == {"--dataset"} and meanings["-p"] == {"--policy"}
