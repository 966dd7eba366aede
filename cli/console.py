"""Shared console, debug state, progress bars and the one-line error policy of the CLI."""

from __future__ import annotations

import errno
import importlib
import os
import sys
import traceback
from collections.abc import Callable
from dataclasses import dataclass

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from typer.core import TyperGroup

from emp_data.errors import EmpError


def _click_classes(name: str) -> tuple[type[BaseException], ...]:
    """`name` from the click that typer runs on (typer >= 0.20 vendors it as typer._click) and from
    click itself: an `except` that names only one of them misses what the other raises."""
    found = []
    for module in ("typer._click.exceptions", "click.exceptions"):
        try:
            found.append(getattr(importlib.import_module(module), name))
        except (ImportError, AttributeError):
            continue
    return tuple(found)


CLICK_ERRORS = _click_classes("ClickException")  # usage errors and the like: they carry exit_code 2
CLICK_ABORTS = _click_classes("Abort") + (typer.Abort,)

class _Console(Console):
    def on_broken_pipe(self) -> None:
        """`emp stats | head -1`: rich points stdout at /dev/null and exits 1; a reader that went away is
        not our failure, so exit as a process ended by SIGPIPE does (128 + 13), quietly."""
        try:
            super().on_broken_pipe()
        except SystemExit:
            pass
        raise SystemExit(141)


console = _Console()
err_console = Console(stderr=True)


@dataclass
class CliState:
    debug: bool = False


state = CliState()


def progress(unit: str = "scenes") -> Progress:
    """A rich progress bar with a rate column in `unit`/s; transient on non-terminals is fine."""
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TaskProgressColumn(),
        TextColumn("{task.fields[rate]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=err_console,
    )


def rate_text(done: float, seconds: float, unit: str) -> str:
    return f"{done / seconds:,.0f} {unit}/s" if seconds > 0 else ""


def fail(message: str, code: int = 1) -> None:
    err_console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    raise SystemExit(code)


class GuardedGroup(TyperGroup):
    """The root command group: every failure below it becomes one readable line and an exit code."""

    def invoke(self, ctx: typer.Context):
        code = run_guarded(lambda: super(GuardedGroup, self).invoke(ctx))
        if code:
            raise SystemExit(code)


def run_guarded(fn: Callable[[], object]) -> int:
    """Run the click app; turn every failure into one readable line (traceback only under --debug)."""
    try:
        result = fn()
        return int(result) if isinstance(result, int) else 0
    except SystemExit as e:
        return int(e.code) if isinstance(e.code, int) else (0 if e.code is None else 1)
    except typer.Exit as e:
        return e.exit_code
    except CLICK_ABORTS:
        err_console.print("aborted")
        return 130
    except CLICK_ERRORS as e:
        return _usage_error(e)
    except KeyboardInterrupt:
        err_console.print("interrupted")
        return 130
    except BrokenPipeError:
        return _stdout_closed()
    except OSError as e:
        if e.errno == errno.EPIPE:
            return _stdout_closed()
        return _unexpected(e)
    except EmpError as e:
        if state.debug:
            err_console.print(traceback.format_exc(), highlight=False, markup=False)
        err_console.print(f"[bold red]error:[/] {escape(str(e))}", highlight=False, soft_wrap=True)
        return e.exit_code
    except Exception as e:  # a bug or an unexpected environment problem: still one line
        return _unexpected(e)


def _usage_error(e: BaseException) -> int:
    """A bad command line: one line with click's message and where the help is; click's exit code (2)."""
    ctx = getattr(e, "ctx", None)
    where = f" (see {ctx.command_path} --help)" if ctx is not None else ""
    message = e.format_message() if hasattr(e, "format_message") else str(e)
    if not message.strip():  # `emp datasets` alone: click has printed the help, there is nothing to add
        return int(getattr(e, "exit_code", 2))
    err_console.print(f"[bold red]error:[/] {escape(message)}{escape(where)}", highlight=False, soft_wrap=True)
    return int(getattr(e, "exit_code", 2))


def _unexpected(e: BaseException) -> int:
    if state.debug:
        err_console.print(traceback.format_exc(), highlight=False, markup=False)
    else:
        err_console.print(
            f"[bold red]error:[/] {escape(f'{type(e).__name__}: {e}')} (run with --debug for the traceback)",
            highlight=False,
            soft_wrap=True,
        )
    return 1


def _stdout_closed() -> int:
    """The reader of our output went away (`emp stats ... | head -1`): not an error, nothing to say.

    stdout is pointed at /dev/null so that the interpreter's last flush does not fail again; the exit
    code is the shell's for a process ended by SIGPIPE (128 + 13), as other command-line tools give."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    return 141
