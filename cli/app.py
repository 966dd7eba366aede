"""The top-level `emp` app. Each command group lives in its own module under cli/commands/.

Every module exposes `register(app: typer.Typer) -> None`; this file only wires them up and owns the
global options (`--version`, `--debug`) and the one-line error policy.
"""

from __future__ import annotations

import importlib
import sys

import typer

from emp_cli.console import GuardedGroup, run_guarded, state

app = typer.Typer(
    name="emp",
    cls=GuardedGroup,
    help=(
        "EMP toolkit: import AV1 / AV2 / your fleet logs into one scenario store, shape it, query it in "
        "SQL, and train, evaluate and export the EMP motion-prediction model on it.\n\n"
        "Example: emp demo --out emp-demo"
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)

# Order is the order of `emp --help`.
COMMAND_MODULES = [
    "emp_cli.commands.demo",
    "emp_cli.commands.import_",
    "emp_cli.commands.simulate",
    "emp_cli.commands.split_lanes",
    "emp_cli.commands.window",
    "emp_cli.commands.filter",
    "emp_cli.commands.normalize",
    "emp_cli.commands.stats",
    "emp_cli.commands.query",
    "emp_cli.commands.datasets",
    "emp_cli.commands.validate",
    "emp_cli.commands.train",
    "emp_cli.commands.finetune",
    "emp_cli.commands.eval",
    "emp_cli.commands.predict",
    "emp_cli.commands.export",
]


def _version(value: bool) -> None:
    if value:
        from emp_data import __version__

        typer.echo(f"emp {__version__}")
        raise typer.Exit()


@app.callback()
def root(
    debug: bool = typer.Option(False, "--debug", help="Show full tracebacks on errors."),
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """EMP toolkit."""
    state.debug = debug


for _name in COMMAND_MODULES:
    importlib.import_module(_name).register(app)


def main() -> None:
    if "--debug" in sys.argv[1:]:
        state.debug = True
    sys.exit(run_guarded(lambda: app(standalone_mode=False)))


if __name__ == "__main__":
    main()
