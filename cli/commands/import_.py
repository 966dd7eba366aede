"""`emp import <adapter>`: the adapters registered under the `emp.adapters` entry-point group."""

from __future__ import annotations

import typer

from emp_data.errors import NotBuiltError


def register(app: typer.Typer) -> None:
    sub = typer.Typer(help="Import a source (av2, av1, logs or a plug-in adapter) into a scenario store.")
    app.add_typer(sub, name="import")

    @sub.command("av2")
    def av2() -> None:
        """Not built yet."""
        raise NotBuiltError("'emp import av2' is not built yet")
