"""`emp import <adapter>`: one subcommand per adapter registered under the `emp.adapters` entry points.

The built-in adapters (av2, av1, logs) are found the same way as a user's plug-in, so `emp import --help`
lists whatever is installed. A plug-in that fails to load is named in a one-line warning and skipped.
"""

from __future__ import annotations

import importlib
import importlib.util

import typer

from emp_adapters.base import discover_adapters
from emp_cli.console import err_console


def register(app: typer.Typer) -> None:
    sub = typer.Typer(
        help=(
            "Import a source (av2, av1, logs or a plug-in adapter) into a scenario store.\n\n"
            "Example: emp import av2 ~/data/av2/val --out av2-val --workers 4"
        ),
        no_args_is_help=True,
    )
    app.add_typer(sub, name="import")
    adapters, problems = discover_adapters()
    for problem in problems:
        err_console.print(f"[yellow]warning:[/] {problem}", highlight=False, soft_wrap=True)
    registered = set()
    for adapter in adapters.values():
        try:
            adapter.register(sub)
            registered.add(adapter.name)
        except Exception as err:  # a broken plug-in must not take the whole CLI down
            err_console.print(
                f"[yellow]warning:[/] adapter {adapter.name!r} could not add its command: "
                f"{type(err).__name__}: {err}",
                highlight=False,
                soft_wrap=True,
            )
    # The logs command may live in its own CLI module rather than behind an entry point.
    if "logs" not in registered and importlib.util.find_spec("emp_cli.commands.import_logs") is not None:
        importlib.import_module("emp_cli.commands.import_logs").register(sub)
