"""Configuration: Hydra's compose API over structured dataclass schemas.

Every command has one primary YAML, ``conf/<command>.yaml``, holding presets and differences only;
the dataclass schema holds the fields and their defaults. ``load_config`` composes the YAML with
the command line's overrides, merges it into the schema (an unknown or mistyped key fails, naming
the key) and returns a frozen dataclass instance; the library never sees a DictConfig.

Usage:
    cfg = load_config("record", RecordConfig, ["task=moving_target", "episodes=4"])
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

from eventvla.errors import UsageError

# eventvla/conf links to the checkout's conf/ and is the shipped copy in an installed wheel.
CONF_DIR = Path(os.environ.get("EVENTVLA_CONF_DIR", Path(__file__).resolve().parent / "conf"))


#: Name under which the command's dataclass is stored in Hydra's ConfigStore; every primary YAML
#: starts with ``defaults: [_schema, _self_]`` so that the schema's defaults, types and key set apply
#: to the YAML and to the overrides alike.
SCHEMA_DEFAULT = "_schema"


class ConfigError(UsageError):
    """A configuration that does not compose or does not match its schema."""


def load_config[T](command: str, schema: type[T], overrides: list[str] | tuple[str, ...] = ()) -> T:
    """Composes ``conf/<command>.yaml`` with ``overrides`` and validates it against ``schema``.

    Args:
        command: Name of the primary config file in ``conf/`` (without ``.yaml``).
        schema: A dataclass type (frozen) describing every field of the config.
        overrides: Hydra override strings, e.g. ``["seed=3", "policy=tiny"]``.

    Returns:
        An instance of ``schema``.

    Raises:
        ConfigError: The file is missing, an override is malformed, or a key is unknown or mistyped.
    """
    from hydra import compose, initialize_config_dir
    from hydra.core.config_store import ConfigStore
    from hydra.errors import HydraException
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    path = CONF_DIR / f"{command}.yaml"
    if not path.is_file():
        raise ConfigError(f"no config '{command}': expected the file {path}")
    if SCHEMA_DEFAULT not in path.read_text():
        raise ConfigError(f"{path}: its defaults list must start with '{SCHEMA_DEFAULT}' (the dataclass schema)")
    node = OmegaConf.structured(schema)
    _writable(node)  # frozen dataclasses give read-only nodes, which Hydra cannot merge into
    _open_mappings(node)  # so that key={task: value} may name keys the default lacks, without '+'
    ConfigStore.instance().store(name=SCHEMA_DEFAULT, node=node)
    overrides = [_group_file(_renamed(o, schema), schema) for o in overrides]
    try:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base=None):
            composed = compose(config_name=command, overrides=overrides)
        _writable(composed)  # dict-valued fields come back read-only from Hydra's merge
        return OmegaConf.to_object(composed)
    except (HydraException, OmegaConfBaseException) as err:
        raise ConfigError(f"config '{command}': {_describe(err)}") from err


#: The class attribute of a schema that maps a renamed key to its new name (``{"old": "new"}``): the old
#: key keeps working for one release, with a warning that names the new one.
RENAMED_KEYS = "RENAMED_KEYS"


def _renamed(override: str, schema: type) -> str:
    """``old=value`` (or ``old.sub=value``) -> ``new=...`` for a key the schema renamed, with a warning."""
    import logging

    key, sep, value = override.partition("=")
    prefix = key[: len(key) - len(key.lstrip("+~"))]
    head, dot, rest = key[len(prefix):].partition(".")
    new = getattr(schema, RENAMED_KEYS, {}).get(head)
    if not sep or new is None:
        return override
    logging.getLogger(__name__).warning("warning: config key '%s' is deprecated and goes in the next release; "
                                        "use '%s'", head, new)
    return f"{prefix}{new}{dot}{rest}={value}"


def _group_file(override: str, schema: type) -> str:
    """``group=path/to/file.yaml`` -> ``group=<name>`` of that file, validated and registered in Hydra's
    ConfigStore, so that a preset (e.g. a topic map) can live outside ``conf/``; others pass unchanged.

    A value is a path when it ends in ``.yaml``/``.yml`` or holds a ``/``; a name stays a preset of
    ``conf/<group>/``. Later overrides (``group.key=value``) apply on top of the file.
    """
    import hashlib
    import typing

    import yaml
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    key, sep, value = override.partition("=")
    group = key.lstrip("+~")
    if not sep or "." in group or not (CONF_DIR / group).is_dir():
        return override
    value = value.strip().strip("'\"")
    if not (value.endswith((".yaml", ".yml")) or "/" in value):
        return override
    path = Path(value).expanduser()
    presets = sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml"))
    if not path.is_file():
        raise ConfigError(f"{group}={value}: no such file {path.resolve()} (expected a YAML file, or a "
                          f"preset name from {CONF_DIR / group}: {', '.join(presets)})")
    try:
        loaded = OmegaConf.load(path)
        field_type = typing.get_type_hints(schema).get(group)
        if dataclasses.is_dataclass(field_type):  # check the file on its own, so the error names it
            node = OmegaConf.structured(field_type)
            _writable(node)
            OmegaConf.merge(node, loaded)
    except (OmegaConfBaseException, yaml.YAMLError, ValueError) as err:
        raise ConfigError(f"{path}: not a valid {group} file: {_describe(err)}") from err
    from hydra.core.config_store import ConfigStore

    name = f"file-{path.stem}-{hashlib.sha1(str(path.resolve()).encode()).hexdigest()[:8]}"
    ConfigStore.instance().store(group=group, name=name, node=loaded)
    return f"{key}={name}"


def _writable(node: Any) -> None:
    from omegaconf import DictConfig, ListConfig

    node._set_flag("readonly", None)
    if isinstance(node, DictConfig | ListConfig):
        keys = node.keys() if isinstance(node, DictConfig) else range(len(node))
        for key in keys:
            _writable(node._get_node(key))


def _open_mappings(node: Any) -> None:
    """Lifts Hydra's struct lock off mapping-typed fields (``dict[str, X]``), whose keys are data, not
    schema; dataclass-typed fields keep it, so a misspelt key there is still an error."""
    from omegaconf import DictConfig, OmegaConf

    for key in node:
        child = node._get_node(key)
        if isinstance(child, DictConfig):
            if OmegaConf.get_type(child) is dict:
                OmegaConf.set_struct(child, False)
            else:
                _open_mappings(child)


def _describe(err: Exception) -> str:
    """The error's sentences plus the key it concerns (Hydra and OmegaConf nest them in causes)."""
    parts, key = [], None
    while err is not None:
        lines = [line.strip() for line in str(err).splitlines() if line.strip()]
        for line in lines:
            if line.startswith("full_key:"):
                key = key or line.removeprefix("full_key:").strip()
            elif not line.startswith(("object_type=", "reference_type=", "To append")) and line not in parts:
                parts.append(line)
        err = err.__cause__
    return " ".join(parts) + (f" (key: {key})" if key else "")


def scheduler_presets() -> dict[str, dict[str, Any]]:
    """Every scheduler preset of ``conf/scheduler/`` as ``{name: fields}`` (comments dropped): read by the
    simulated methods and recorded in the bundle at export."""
    from omegaconf import OmegaConf

    return {p.stem: dict(OmegaConf.to_container(OmegaConf.load(p)))
            for p in sorted((CONF_DIR / "scheduler").glob("*.yaml"))}


def to_dict(cfg: Any) -> dict[str, Any]:
    """A dataclass config as plain JSON-able data (paths and enums as strings)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


def non_default(cfg: Any) -> dict[str, Any]:
    """The fields of a dataclass config that differ from its schema's defaults, nested, as plain
    JSON-able data (as :func:`to_dict`). A field without a default always counts.

    What a cache key should hash: a field added later with a default that keeps the old behaviour
    leaves it unchanged (``pipelines/base_key.sh`` keys the shipped base policy so).

    Example:
        non_default(load_config("train_base", TrainBaseConfig, ["steps=5"]))  # {"steps": 5, ...}
    """
    return _changed(cfg, None)


_SAME = object()  # _difference: nothing to record


def _changed(value: Any, default: Any) -> dict[str, Any]:
    """Fields of the dataclass ``value`` unlike ``default``'s (an instance of the same class), or unlike
    the class's own field defaults when ``default`` is None."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(value):
        if default is not None:
            reference = getattr(default, f.name)
        elif f.default is not dataclasses.MISSING:
            reference = f.default
        elif f.default_factory is not dataclasses.MISSING:
            reference = f.default_factory()
        else:
            reference = _SAME  # no default: always recorded
        diff = _difference(getattr(value, f.name), reference)
        if diff is not _SAME:
            out[f.name] = diff
    return out


def _difference(current: Any, reference: Any) -> Any:
    """``_SAME``, or what to record of ``current``: a dataclass as its changed fields (against
    ``reference`` when it is of the same class, else its class's defaults), a mapping key by key."""
    if dataclasses.is_dataclass(current) and not isinstance(current, type):
        if type(reference) is type(current):
            return _changed(current, reference) or _SAME
        return _changed(current, None)
    if isinstance(current, dict) and isinstance(reference, dict):
        out = {str(k): d for k, v in current.items() if (d := _difference(v, reference.get(k, _SAME))) is not _SAME}
        out.update({str(k): None for k in reference if k not in current})
        return out or _SAME
    plain = _plain(current)
    return _SAME if reference is not _SAME and plain == _plain(reference) else plain


def _plain(value: Any) -> Any:
    """JSON-able data; a dataclass inside as its changed fields (so a defaulted new field stays out)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return _changed(value, None)
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return json.loads(json.dumps(value, default=str))


def to_yaml(cfg: Any) -> str:
    """A dataclass config as YAML, the form written next to every artifact."""
    from omegaconf import OmegaConf

    return OmegaConf.to_yaml(OmegaConf.create(to_dict(cfg)))


def save_resolved(cfg: Any, out_dir: Path | str, name: str = "config.yaml") -> Path:
    """Writes the resolved config into ``out_dir`` atomically and returns its path."""
    from eventvla.io import atomic_write_text

    return atomic_write_text(Path(out_dir) / name, to_yaml(cfg))
