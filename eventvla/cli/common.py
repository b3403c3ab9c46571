"""What every command shares: config composition, --print-config, options as overrides, error reporting.

Usage (inside a command module):
    @app.command("finetune")
    def finetune(overrides: Overrides = None, print_config: PrintConfig = False):
        from eventvla.policy.finetune import FinetuneConfig, finetune as run
        execute("finetune", FinetuneConfig, run, overrides, print_config, extra=as_overrides(output_dir=output))

Errors: library code raises :class:`eventvla.errors.EventvlaError` subclasses; :func:`execute` is the one
place that turns them into a message on stderr (no traceback) and the error's exit code.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Iterator
from typing import Annotated, Any

import typer

from eventvla.config import load_config, to_yaml
from eventvla.errors import EventvlaError

#: Registry of config name (``conf/<name>.yaml``) -> (argv of the command, ``"module:Class"`` schema),
#: filled by each command module's register(); the config test composes every entry here.
SCHEMAS: dict[str, tuple[tuple[str, ...], str]] = {}

Overrides = Annotated[
    list[str] | None,
    typer.Argument(help="Hydra overrides, e.g. seed=3 output_dir=runs/x (see --print-config for keys).",
                   show_default=False),
]
PrintConfig = Annotated[bool, typer.Option("--print-config", help="Print the resolved config and exit.")]


def quote(value: object) -> str:
    """A value as a Hydra string literal (paths may hold characters the override grammar reserves)."""
    return "'" + str(value).replace("\\", "\\\\").replace("'", "\\'") + "'"


def as_overrides(**options: object) -> list[str]:
    """Typed CLI options as overrides: ``key='value'`` for each option given (None = not given);
    a list becomes ``key=['a','b']``, a bool ``key=true|false``, a number stays a number."""
    out = []
    for key, value in options.items():
        if value is None:
            continue
        if isinstance(value, list | tuple):
            out.append(f"{key}=[{','.join(quote(v) for v in value)}]")
        elif isinstance(value, bool):
            out.append(f"{key}={str(value).lower()}")
        elif isinstance(value, int | float):
            out.append(f"{key}={value}")
        else:
            out.append(f"{key}={quote(value)}")
    return out


def register_schema(config_name: str, schema_path: str, argv: tuple[str, ...] | None = None) -> None:
    """Records that ``conf/<config_name>.yaml`` validates against ``schema_path`` (``"module:Class"``,
    imported lazily) and is used by the command ``eventvla <argv...>`` (default: ``(config_name,)``)."""
    SCHEMAS[config_name] = (tuple(argv or (config_name,)), schema_path)


def resolve_schema(schema_path: str) -> type:
    import importlib

    module, name = schema_path.split(":")
    return getattr(importlib.import_module(module), name)


def deprecated_flag(old: str, new: str, value: str | None) -> str | None:
    """``value`` of a flag kept for one release, with a warning on stderr that names its replacement."""
    if value is not None:
        typer.secho(f"warning: {old} is deprecated and goes in the next release; use {new} "
                    "(wherever they appear, -d means --dataset and -p --policy)", fg="yellow", err=True)
    return value


def configure_logging() -> None:
    """eventvla's own log lines (a stage's "already complete", "resuming at step N", a renamed key's
    warning) as plain lines on stderr; other libraries' loggers are left as they are."""
    import logging

    class Stderr(logging.StreamHandler):  # whatever sys.stderr is when a line is written (tests swap it)
        stream = property(lambda self: sys.stderr, lambda self, _value: None)

    logger = logging.getLogger("eventvla")
    if not any(type(h).__name__ == "Stderr" for h in logger.handlers):
        handler = Stderr()
        handler.setFormatter(logging.Formatter("%(message)s"))
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)
        logger.propagate = False


def execute[T](command: str, schema: type[T], run: Callable[[T], Any], overrides: list[str] | None,
            print_config: bool, extra: list[str] = ()) -> Any:
    """Composes ``conf/<command>.yaml`` into ``schema``, then prints it or calls ``run(cfg)``.

    Args:
        extra: Overrides derived from real options (``--output`` -> ``output_dir=...``); the
            trailing overrides win over them.
    """
    configure_logging()
    with reported_errors():
        cfg = load_config(command, schema, [*extra, *(overrides or [])])
        if print_config:
            typer.echo(to_yaml(cfg), nl=False)
            return None
        return run(cfg)


@contextlib.contextmanager
def reported_errors() -> Iterator[None]:
    """The one place an :class:`EventvlaError` becomes ``error: <message>`` on stderr (no traceback)
    and the error's exit code; every command runs inside it (through :func:`execute`)."""
    try:
        yield
    except EventvlaError as err:
        sys.stdout.flush()
        typer.secho(f"error: {err}", fg="red", err=True)
        sys.stderr.flush()
        raise typer.Exit(err.exit_code) from err
