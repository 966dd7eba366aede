"""`emp datasets`: not built yet."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    sub = typer.Typer(help="Register, list, inspect and forget datasets.")
    app.add_typer(sub, name="datasets")
