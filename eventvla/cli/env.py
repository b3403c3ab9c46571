"""``eventvla env``: the interpreter and the versions of the stack, as recorded in artifacts."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    @app.command("env")
    def env() -> None:
        """Print the Python version and the versions of the packages eventvla was pinned against."""
        from eventvla.provenance import versions

        for name, version in versions().items():
            typer.echo(f"{name:24s} {version}")
