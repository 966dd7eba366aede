"""`emp validate STORE`: check every invariant of the schema and print a report (exit 1 on violations)."""

from __future__ import annotations

import typer
from rich.table import Table

from emp_cli.console import console


def register(app: typer.Typer) -> None:
    @app.command("validate")
    def validate(
        store: str = typer.Argument(..., help="Store path, fsspec URL or registered dataset name."),
    ) -> None:
        """Check every invariant of schema v1 on a store and print a report; exit code 1 on violations.

        Example: emp validate stores/av2-val
        """
        from emp_data.registry import resolve_paths
        from emp_data.validate import validate_store

        failed = False
        for path in resolve_paths(store):
            report = validate_store(path)
            if report.ok:
                console.print(
                    f"[green]ok[/] {report.path}: {report.scenes:,} scenes, {report.checks_run} checks passed",
                    highlight=False,
                )
                continue
            failed = True
            t = Table(title=f"{report.path}: {len(report.violations)} violated invariant(s)")
            t.add_column("invariant")
            t.add_column("rows", justify="right")
            t.add_column("first example", overflow="fold")
            for v in report.violations:
                t.add_row(v.check, f"{v.count:,}", v.example)
            console.print(t)
        if failed:
            raise typer.Exit(1)
