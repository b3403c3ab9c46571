"""eventvla.stage: one fingerprint of a run and one answer to an output that is already there."""

import dataclasses
import json
import shutil

import pytest

from eventvla import stage
from eventvla.errors import EXIT_USAGE, InputError
from eventvla.io import mark_done


@dataclasses.dataclass(frozen=True)
class Inner:
    dataset_dir: str = ""
    share: float = 0.25


@dataclasses.dataclass(frozen=True)
class Cfg:
    dataset_dir: str = ""
    output_dir: str = "out"
    lr: float = 0.1
    steps: int = 10
    inner: Inner = dataclasses.field(default_factory=Inner)
    inputs: list[str] = dataclasses.field(default_factory=list)


@dataclasses.dataclass(frozen=True)
class CfgWithNewField(Cfg):
    added_later: int = 3  # a field added with a default that keeps the old behaviour


def _fp(cfg):
    return stage.fingerprint(cfg, resumable=("steps",), inputs=("dataset_dir", "inner.dataset_dir", "inputs"))


def _dataset(path, payload=b"frames"):
    (path / "data").mkdir(parents=True)
    (path / "data" / "chunk-000.parquet").write_bytes(payload)
    (path / ".tmp-killed").write_bytes(b"a killed write's leftovers are not the dataset")
    return path


def test_fingerprint_drops_outputs_and_resumable_fields_and_keeps_what_differs_from_the_defaults(tmp_path):
    fp = _fp(Cfg(output_dir=str(tmp_path / "a"), steps=99, lr=0.2))
    assert fp == {"fingerprint_version": stage.FINGERPRINT_VERSION, "lr": 0.2, "dataset_dir": "",
                  "inner": {"dataset_dir": ""}, "inputs": []}
    assert _fp(CfgWithNewField()) == _fp(Cfg())  # the added field at its default: the same run
    assert _fp(CfgWithNewField(added_later=4)) != _fp(Cfg())


def test_inputs_are_identified_by_what_they_hold_not_where_they_sit(tmp_path):
    a = _dataset(tmp_path / "a")
    b = tmp_path / "elsewhere" / "b"
    shutil.copytree(a, b)
    (b / ".tmp-killed").write_bytes(b"other leftovers")
    assert _fp(Cfg(dataset_dir=str(a), inputs=[str(a)])) == _fp(Cfg(dataset_dir=str(b), inputs=[str(b)]))
    assert stage.identify(a).startswith("tree:")
    (b / "data" / "chunk-000.parquet").write_bytes(b"other frames")
    assert stage.identify(a) != stage.identify(b)
    # a stage output is identified by its record, which identifies its own inputs in turn
    stage.record(a, {"fingerprint_version": 2, "lr": 0.1})
    assert stage.identify(a).startswith("run:")
    assert stage.identify(tmp_path / "missing") == str(tmp_path / "missing") and stage.identify("") == ""


def test_large_files_are_identified_by_size_and_edges(tmp_path, monkeypatch):
    monkeypatch.setattr(stage, "WHOLE_FILE_BYTES", 8)
    monkeypatch.setattr(stage, "_EDGE_BYTES", 4)
    f = tmp_path / "weights.bin"
    f.write_bytes(b"head" + b"middle" + b"tail")
    before = stage.identify(f)
    f.write_bytes(b"head" + b"MIDDLE" + b"tail")
    assert stage.identify(f) == before  # the middle of a large file is not read
    f.write_bytes(b"head" + b"middle" + b"TAIL")
    assert stage.identify(f) != before


def test_answer_new_resume_done_and_another_config_exits_2_naming_overwrite(tmp_path):
    out = tmp_path / "run"
    fp = _fp(Cfg())
    assert stage.answer(out, fp, overwrite=False, error=InputError) == "new"
    stage.record(out, fp)
    (out / "checkpoint").write_text("partial")
    assert stage.answer(out, _fp(Cfg(steps=20)), overwrite=False, error=InputError) == "resume"
    mark_done(out, {})
    assert stage.answer(out, fp, overwrite=False, error=InputError) == "done"
    with pytest.raises(InputError, match=r"another config .*lr: \(default\) -> 0.3.*overwrite=true") as err:
        stage.answer(out, _fp(Cfg(lr=0.3)), overwrite=False, error=InputError)
    assert err.value.exit_code == EXIT_USAGE
    assert stage.answer(out, _fp(Cfg(lr=0.3)), overwrite=True, error=InputError) == "new"
    assert not out.exists()


def test_answer_keeps_an_atomic_stages_output_until_its_commit_and_never_clears_a_foreign_folder(tmp_path):
    out = tmp_path / "bundle"
    out.mkdir()
    mark_done(out, {})  # a finished output written before the record
    with pytest.raises(InputError, match=r"no run_config.json.*overwrite=true") as err:
        stage.answer(out, _fp(Cfg()), overwrite=False, error=InputError)
    assert err.value.exit_code == EXIT_USAGE
    assert stage.answer(out, _fp(Cfg()), overwrite=True, error=InputError, atomic=True) == "new"
    assert (out / "_SUCCESS").exists()  # replaced only when the new output commits
    home = tmp_path / "home"
    home.mkdir()
    (home / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="not a stage's output"):
        stage.answer(home, _fp(Cfg()), overwrite=True, error=InputError)
    assert (home / "notes.txt").read_text() == "mine"
    ranks = tmp_path / "dataset"
    (ranks / ".ranks" / "rank-00000").mkdir(parents=True)  # hidden entries: other ranks' work in progress
    assert stage.answer(ranks, _fp(Cfg()), overwrite=False, error=InputError) == "new"


def test_a_record_older_than_version_2_is_compared_by_its_own_rule(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / stage.RUN_CONFIG).write_text(json.dumps({"lr": 0.1, "dataset_dir": "/abs/data"}))
    mark_done(out, {})
    legacy = stage.legacy_record({"lr": 0.1, "dataset_dir": "/abs/data", "steps": 10}, ignore=("steps",))
    assert stage.answer(out, _fp(Cfg()), overwrite=False, error=InputError, legacy=legacy) == "done"
    with pytest.raises(InputError, match="dataset_dir: '/abs/data' -> '/moved'"):
        stage.answer(out, _fp(Cfg()), overwrite=False, error=InputError,
                     legacy=lambda: {"lr": 0.1, "dataset_dir": "/moved"})
