"""`emp simulate`: not built yet."""

from __future__ import annotations

import typer

from emp_data.errors import NotBuiltError


def register(app: typer.Typer) -> None:
    @app.command("simulate", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
    def simulate() -> None:
        """Not built yet."""
        raise NotBuiltError("'emp simulate' is not built yet")
