"""`emp query`: not built yet."""

from __future__ import annotations

import typer

from emp_data.errors import NotBuiltError


def register(app: typer.Typer) -> None:
    @app.command("query", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
    def query() -> None:
        """Not built yet."""
        raise NotBuiltError("'emp query' is not built yet")
