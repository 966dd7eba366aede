"""The top-level `emp` app. Each command group lives in its own module under cli/commands/.

Every module exposes `register(app: typer.Typer) -> None`; this file only wires them up and owns the
global options (`--version`, `--debug`) and the one-line error policy.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable

import typer
import typer.main
from typer.core import TyperGroup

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
    add_completion=True,  # --install-completion / --show-completion for bash, zsh, fish, PowerShell
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)

# Order is the order of `emp --help`.
COMMAND_MODULES = [
    "emp_cli.commands.demo",
    "emp_cli.commands.simulate",
    "emp_cli.commands.split_lanes",
    "emp_cli.commands.window",
    "emp_cli.commands.filter",
    "emp_cli.commands.normalize",
    "emp_cli.commands.shape",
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


class LazyGroup(TyperGroup):
    """A command group built on first use: `emp --help` shows its one-line help without importing it.

    `emp import` discovers the installed adapters (entry points), which import polars, pyarrow and
    the adapters' code: ~1 s that no other command should pay. The real group is made by the module's
    `register()` on a scratch app, and every lookup is handed to it."""

    loader: Callable[[], TyperGroup]

    def real(self) -> TyperGroup:
        if getattr(self, "_real", None) is None:
            self._real = type(self).loader()
        return self._real

    def list_commands(self, ctx: typer.Context) -> list[str]:
        return self.real().list_commands(ctx)

    def get_command(self, ctx: typer.Context, name: str):
        return self.real().get_command(ctx, name)


def lazy_group(module: str, name: str, help_text: str) -> None:
    """Add `name` to the app, loaded from `module` (its `register(app)`) only when it is used."""

    def load() -> TyperGroup:
        scratch = typer.Typer()
        scratch.command("_")(lambda: None)  # a group of one is not collapsed into its command
        importlib.import_module(module).register(scratch)
        return typer.main.get_group(scratch).commands[name]

    cls = type(f"Lazy_{name}", (LazyGroup,), {"loader": staticmethod(load)})
    app.add_typer(typer.Typer(cls=cls, no_args_is_help=True), name=name, help=help_text)


for _name in COMMAND_MODULES:
    importlib.import_module(_name).register(app)
lazy_group("emp_cli.commands.import_", "import", (
    "Import a source (av2, av1, logs or a plug-in adapter) into a scenario store.\n\n"
    "Example: emp import av2 ~/data/av2/val --out av2-val --workers 4"
))


def main() -> None:
    if "--debug" in sys.argv[1:]:
        state.debug = True
    sys.exit(run_guarded(lambda: app(standalone_mode=False, prog_name="emp")))


if __name__ == "__main__":
    main()
