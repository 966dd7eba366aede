"""`emp finetune`: not built yet."""

from __future__ import annotations

import typer

from emp_data.errors import NotBuiltError


def register(app: typer.Typer) -> None:
    @app.command("finetune", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
    def finetune() -> None:
        """Not built yet."""
        raise NotBuiltError("'emp finetune' is not built yet")
