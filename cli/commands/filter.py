"""`emp filter`: not built yet."""

from __future__ import annotations

import typer

from emp_data.errors import NotBuiltError


def register(app: typer.Typer) -> None:
    @app.command("filter", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
    def filter() -> None:
        """Not built yet."""
        raise NotBuiltError("'emp filter' is not built yet")
