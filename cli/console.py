"""Shared console, debug state, progress bars and the one-line error policy of the CLI."""

from __future__ import annotations

import errno
import os
import sys
import traceback
from collections.abc import Callable
from dataclasses import dataclass

import click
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

    def invoke(self, ctx: click.Context):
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
    except click.exceptions.Abort:
        err_console.print("aborted")
        return 130
    except click.ClickException as e:
        e.show()
        return e.exit_code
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
