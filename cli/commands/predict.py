"""`emp predict`: not built yet."""

from __future__ import annotations

import typer

from emp_data.errors import NotBuiltError


def register(app: typer.Typer) -> None:
    @app.command("predict", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
    def predict() -> None:
        """Not built yet."""
        raise NotBuiltError("'emp predict' is not built yet")
