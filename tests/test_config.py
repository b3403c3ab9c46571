"""The config helper: composition, schema validation, and every conf/ entry point."""

import dataclasses
from dataclasses import dataclass, field

import pytest
from typer.testing import CliRunner

import eventvla.config as config
from eventvla.cli import app
from eventvla.cli.common import SCHEMAS, resolve_schema


@dataclass(frozen=True)
class Inner:
    rate_hz: float = 15.0


@dataclass(frozen=True)
class Schema:
    output_dir: str = "out"
    seed: int = 0
    inner: Inner = field(default_factory=Inner)
    per_task: dict[str, str] = field(default_factory=dict)


@pytest.fixture
def conf_dir(tmp_path, monkeypatch):
    head = "defaults:\n  - _schema\n  - _self_\n"
    (tmp_path / "demo.yaml").write_text(head + "seed: 3\ninner:\n  rate_hz: 30\n")
    (tmp_path / "typo.yaml").write_text(head + "sed: 3\n")
    (tmp_path / "noschema.yaml").write_text("seed: 3\n")
    monkeypatch.setattr(config, "CONF_DIR", tmp_path)
    return tmp_path


def test_compose_merges_yaml_and_overrides_into_frozen_dataclass(conf_dir):
    cfg = config.load_config("demo", Schema, ["seed=7"])
    assert isinstance(cfg, Schema) and isinstance(cfg.inner, Inner)
    assert (cfg.seed, cfg.inner.rate_hz, cfg.output_dir) == (7, 30.0, "out")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 1


def test_unknown_override_key_names_the_key(conf_dir):
    with pytest.raises(config.ConfigError, match="no_such_key"):
        config.load_config("demo", Schema, ["no_such_key=1"])


def test_unknown_yaml_key_names_the_key(conf_dir):
    with pytest.raises(config.ConfigError, match="sed"):
        config.load_config("typo", Schema)


def test_mistyped_value_names_the_key(conf_dir):
    with pytest.raises(config.ConfigError, match="seed"):
        config.load_config("demo", Schema, ["seed=abc"])


def test_a_mapping_field_takes_new_keys_while_a_dataclass_field_refuses_them(conf_dir):
    cfg = config.load_config("demo", Schema, ["per_task={moving_target: all}", "per_task.pick_place=static"])
    assert cfg.per_task == {"moving_target": "all", "pick_place": "static"}
    with pytest.raises(config.ConfigError, match="inner.rate"):
        config.load_config("demo", Schema, ["inner.rate=3"])


def test_override_of_a_key_only_the_schema_defines(conf_dir):
    assert config.load_config("demo", Schema, ["output_dir=elsewhere"]).output_dir == "elsewhere"


def test_yaml_without_schema_default_is_refused(conf_dir):
    with pytest.raises(config.ConfigError, match="_schema"):
        config.load_config("noschema", Schema)


def test_missing_config_names_the_file(conf_dir):
    with pytest.raises(config.ConfigError, match="nope.yaml"):
        config.load_config("nope", Schema)


def test_resolved_config_round_trips_through_yaml(conf_dir, tmp_path):
    cfg = config.load_config("demo", Schema, ["inner.rate_hz=12.5"])
    path = config.save_resolved(cfg, tmp_path / "run")
    (conf_dir / "again.yaml").write_text("defaults:\n  - _schema\n  - _self_\n" + path.read_text())
    assert config.load_config("again", Schema) == cfg


@pytest.mark.parametrize("command", sorted(SCHEMAS))
def test_every_entry_point_composes(command):
    schema = resolve_schema(SCHEMAS[command][1])
    cfg = config.load_config(command, schema)
    assert isinstance(cfg, schema)


def test_every_entry_point_has_a_yaml():
    assert SCHEMAS, "no command registered a config schema"
    for command in SCHEMAS:
        assert (config.CONF_DIR / f"{command}.yaml").is_file(), command


def test_help_lists_commands_and_each_has_help():
    runner = CliRunner()
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    names = [c.name for c in app.registered_commands] + [g.name for g in app.registered_groups]
    for name in names:
        assert name in result.output
    assert "env" in names


def test_unknown_override_exits_nonzero_naming_the_key():
    if not SCHEMAS:
        pytest.skip("no configurable command registered")
    argv, _ = SCHEMAS[sorted(SCHEMAS)[0]]
    result = CliRunner().invoke(app, [*argv, "definitely_not_a_key=1"])
    assert result.exit_code == 2
    assert "definitely_not_a_key" in result.output


def _same_as_schema(yaml_doc: dict, schema_doc: dict, prefix: str = "") -> list[str]:
    same = []
    for key, value in yaml_doc.items():
        if key == "defaults" or key not in schema_doc:
            continue
        if isinstance(value, dict) and isinstance(schema_doc[key], dict):
            same += _same_as_schema(value, schema_doc[key], f"{prefix}{key}.")
        elif value == schema_doc[key]:
            same.append(f"{prefix}{key}")
    return same


@pytest.mark.parametrize("command", sorted(SCHEMAS))
def test_a_primary_yaml_holds_only_what_differs_from_its_schema(command):
    from omegaconf import OmegaConf

    schema = OmegaConf.to_container(OmegaConf.structured(resolve_schema(SCHEMAS[command][1])))
    doc = OmegaConf.to_container(OmegaConf.load(config.CONF_DIR / f"{command}.yaml"))
    assert _same_as_schema(doc, schema) == [], f"conf/{command}.yaml repeats its schema's defaults"
    assert _same_as_schema({"a": 1, "b": {"c": 2, "d": 3}}, {"a": 1, "b": {"c": 2, "d": 4}}) == ["a", "b.c"]


@dataclass(frozen=True)
class Camera:
    topic: str = "/cam"
    max_age_s: float = 0.05


@dataclass(frozen=True)
class KeyedSchema:
    """Schema, then a field added later with a default that keeps the old behaviour (``extra``), and a
    mapping of dataclasses (as the topic map's cameras)."""

    seed: int = 0
    inner: Inner = field(default_factory=lambda: Inner(rate_hz=30.0))
    cameras: dict[str, Camera] = field(default_factory=dict)
    extra: Inner = field(default_factory=Inner)


def test_non_default_keeps_only_the_fields_set_away_from_the_schema():
    """What the base key hashes (pipelines/base_key.sh): a defaulted field added later leaves it as it was."""
    assert config.non_default(KeyedSchema()) == {}
    cfg = KeyedSchema(seed=3, inner=Inner(rate_hz=15.0), cameras={"front": Camera(max_age_s=0.1), "wrist": Camera()})
    # the nested default is the field's own (Inner(30)), not Inner's class default (15)
    assert config.non_default(cfg) == {"seed": 3, "inner": {"rate_hz": 15.0},
                                       "cameras": {"front": {"max_age_s": 0.1}, "wrist": {}}}
    assert config.non_default(dataclasses.replace(cfg, extra=Inner(rate_hz=1.0)))["extra"] == {"rate_hz": 1.0}


def test_a_new_defaulted_field_leaves_a_real_configs_changes_as_they_were():
    """The train-base config as the default preset resolves it, against the same schema grown by a field."""
    from eventvla.policy.train import TrainConfig

    cfg = config.load_config("train_base", TrainConfig, ["dataset_dir=@", "output_dir=@"])
    grown = dataclasses.make_dataclass("Grown", [("new_knob", bool, field(default=False))], bases=(TrainConfig,),
                                       frozen=True)
    same = grown(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)})
    changes = config.non_default(cfg)
    assert changes == config.non_default(same) and changes["output_dir"] == "@"
    assert config.to_dict(same) != config.to_dict(cfg)  # the printed config, which the key hashed before, moved
    assert "new_knob" in config.non_default(dataclasses.replace(same, new_knob=True))
