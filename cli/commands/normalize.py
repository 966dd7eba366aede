"""`emp normalize`: not built yet."""

from __future__ import annotations

import typer

from emp_data.errors import NotBuiltError


def register(app: typer.Typer) -> None:
    @app.command("normalize", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
    def normalize() -> None:
        """Not built yet."""
        raise NotBuiltError("'emp normalize' is not built yet")
