"""`emp import <adapter>`: one subcommand per adapter registered under the `emp.adapters` entry points.

The built-in adapters (av2, av1, logs) are found the same way as a user's plug-in, so `emp import --help`
lists whatever is installed. Each adapter is a converter; its command is, in this order: the one this
CLI ships for a built-in (cli/commands/import_<name>.py, with hand-written option help), the Typer
command a plug-in ships in its own package (`Adapter.register`), or one built here from the
converter's signature and docstring (`command_from_converter`). A plug-in that fails to load is named
in a one-line warning and skipped.
"""

from __future__ import annotations

import inspect
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

import typer

from emp_adapters.base import Adapter, ImportReport, discover_adapters
from emp_cli.commands import import_av1, import_av2, import_logs
from emp_cli.console import console, err_console
from emp_cli.import_report import JSON_HELP, import_progress, print_import_summary, store_size

BUILTIN_COMMANDS: dict[str, Callable[[typer.Typer], None]] = {
    "av1": import_av1.register,
    "av2": import_av2.register,
    "logs": import_logs.register,
}
HIDDEN = ("on_progress", "log")  # given by the CLI, never options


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
    for adapter in adapters.values():
        try:
            if adapter.name in BUILTIN_COMMANDS:
                BUILTIN_COMMANDS[adapter.name](sub)
            elif adapter.register is not None:
                adapter.register(sub)
            else:
                sub.command(adapter.name, help=_help(adapter))(command_from_converter(adapter))
        except Exception as err:  # a broken plug-in must not take the whole CLI down
            err_console.print(
                f"[yellow]warning:[/] adapter {adapter.name!r} could not add its command: "
                f"{type(err).__name__}: {err}",
                highlight=False,
                soft_wrap=True,
            )


def _help(adapter: Adapter) -> str:
    doc = inspect.getdoc(adapter.run) or ""
    return doc if doc else adapter.help


JSON_PARAM = "emp_json_summary"  # a name no converter's own parameter will have


def command_from_converter(adapter: Adapter) -> Callable[..., None]:
    """A Typer command for `adapter.run`: positional parameters become arguments, keyword-only ones
    (after `*`) `--options`, required where they have no default, all typed by their annotations; it
    runs under a progress bar and prints the summary."""
    run = adapter.run
    assert run is not None
    hints = typing.get_type_hints(run)  # resolves string annotations (`from __future__ import annotations`)
    signature = inspect.signature(run)
    shown = []
    for p in signature.parameters.values():
        if p.name in HIDDEN or p.kind not in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY):
            continue
        p = p.replace(annotation=hints.get(p.name, p.annotation))
        if p.kind is p.KEYWORD_ONLY and p.default is p.empty:
            p = p.replace(default=typer.Option(..., "--" + p.name.replace("_", "-")))
        shown.append(p)
    for p in signature.parameters.values():
        if p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
            raise TypeError(f"{adapter.name}: the converter's *args / **kwargs cannot become options")

    def command(**options: Any) -> None:
        as_json = options.pop(JSON_PARAM, False)
        extra: dict[str, Any] = {}
        if "log" in signature.parameters:
            extra["log"] = lambda message: err_console.print(message, highlight=False)
        with import_progress(f"import {adapter.name}") as on_progress:
            if "on_progress" in signature.parameters:
                extra["on_progress"] = on_progress
            result = run(**options, **extra)
        report = result[-1] if isinstance(result, tuple) else result
        out = options.get("out")
        if isinstance(report, ImportReport):
            print_import_summary(report, console, out, store_size(out) if isinstance(out, (str, Path)) else None,
                                 as_json=as_json)

    # keyword-only in the wrapper's signature: Typer reads it, and the call passes every value by name
    json_option = inspect.Parameter(JSON_PARAM, inspect.Parameter.KEYWORD_ONLY, annotation=bool,
                                    default=typer.Option(False, "--json", help=JSON_HELP))
    command.__signature__ = inspect.Signature(  # type: ignore[attr-defined]
        [*(p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in shown), json_option]
    )
    command.__name__ = adapter.name
    return command
