"""The ``eventvla`` command line: a thin Typer surface over the library.

Each command group lives in a module of this package (listed in ``COMMAND_MODULES``) with a
``register(app)`` function; a command
composes its config with :func:`eventvla.cli.common.execute` and calls one library function.
Heavy libraries (torch, lerobot, mujoco) are imported inside the commands, so ``--help`` is fast.
"""

from __future__ import annotations

import importlib

import typer

app = typer.Typer(
    name="eventvla",
    help="Event-triggered asynchronous inference for VLA policies: import teleop logs, fine-tune pi0.5, "
    "build event pairs, train and calibrate the event estimator, export the deployment bundle, replay "
    "in MuJoCo. Every command takes Hydra overrides (key=value) as trailing arguments and --print-config.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    rich_markup_mode=None,  # help text as written: "[a,b]" lists are config values, not rich markup
)



@app.callback()
def _root() -> None:
    """eventvla: event-triggered asynchronous inference for VLA policies."""


#: Command modules in the order of the pipeline (logs -> dataset -> policy -> events -> decoder ->
#: bundle -> replay); each has ``register(app)``.
COMMAND_MODULES = ("sim", "ingest", "policy", "events", "decoder", "runtime", "replay", "report", "env")

for _module in COMMAND_MODULES:
    importlib.import_module(f"{__name__}.{_module}").register(app)


def main() -> None:
    app()
