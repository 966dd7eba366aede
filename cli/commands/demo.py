"""`emp demo`: not built yet."""

from __future__ import annotations

import typer

from emp_data.errors import NotBuiltError


def register(app: typer.Typer) -> None:
    @app.command("demo", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
    def demo() -> None:
        """Not built yet."""
        raise NotBuiltError("'emp demo' is not built yet")
