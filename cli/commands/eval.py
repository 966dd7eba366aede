"""`emp eval`: not built yet."""

from __future__ import annotations

import typer

from emp_data.errors import NotBuiltError


def register(app: typer.Typer) -> None:
    @app.command("eval", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
    def eval() -> None:
        """Not built yet."""
        raise NotBuiltError("'emp eval' is not built yet")
