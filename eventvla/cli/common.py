"""What every command shares: config composition, --print-config, error reporting.

Usage (inside a command module):
    @app.command("finetune")
    def finetune(overrides: Overrides = None, print_config: PrintConfig = False):
        from eventvla.policy.finetune import FinetuneConfig, finetune as run
        execute("finetune", FinetuneConfig, run, overrides, print_config)
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Annotated, Any

import typer

from eventvla.config import ConfigError, load_config, to_yaml

#: Registry of config name (``conf/<name>.yaml``) -> (argv of the command, ``"module:Class"`` schema),
#: filled by each command module's register(); the config test composes every entry here.
SCHEMAS: dict[str, tuple[tuple[str, ...], str]] = {}

Overrides = Annotated[
    list[str] | None,
    typer.Argument(help="Hydra overrides, e.g. seed=3 output_dir=runs/x (see --print-config for keys).",
                   show_default=False),
]
PrintConfig = Annotated[bool, typer.Option("--print-config", help="Print the resolved config and exit.")]


class UserError(RuntimeError):
    """An error caused by input (a file, a field, a value); reported without a traceback.

    ``exit_code`` lets stages report what happened (the importer uses distinct codes).
    """

    def __init__(self, message: str, exit_code: int = 1):
        super().__init__(message)
        self.exit_code = exit_code


def register_schema(config_name: str, schema_path: str, argv: tuple[str, ...] | None = None) -> None:
    """Records that ``conf/<config_name>.yaml`` validates against ``schema_path`` (``"module:Class"``,
    imported lazily) and is used by the command ``eventvla <argv...>`` (default: ``(config_name,)``)."""
    SCHEMAS[config_name] = (tuple(argv or (config_name,)), schema_path)


def resolve_schema(schema_path: str) -> type:
    import importlib

    module, name = schema_path.split(":")
    return getattr(importlib.import_module(module), name)


def execute[T](command: str, schema: type[T], run: Callable[[T], Any], overrides: list[str] | None,
            print_config: bool, extra: list[str] = ()) -> Any:
    """Composes ``conf/<command>.yaml`` into ``schema``, then prints it or calls ``run(cfg)``.

    Args:
        extra: Overrides derived from real options (``--output`` -> ``output_dir=...``); the
            trailing overrides win over them.
    """
    try:
        cfg = load_config(command, schema, [*extra, *(overrides or [])])
    except ConfigError as err:
        typer.secho(f"error: {err}", fg="red", err=True)
        raise typer.Exit(2) from err
    if print_config:
        typer.echo(to_yaml(cfg), nl=False)
        return None
    try:
        return run(cfg)
    except UserError as err:
        typer.secho(f"error: {err}", fg="red", err=True)
        sys.stderr.flush()
        raise typer.Exit(err.exit_code) from err
