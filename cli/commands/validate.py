"""`emp validate STORE`: check every invariant of the schema and print a report (exit 1 on violations)."""

from __future__ import annotations

import json

import typer
from rich.table import Table

from emp_cli.console import console


def register(app: typer.Typer) -> None:
    @app.command("validate")
    def validate(
        store: str = typer.Argument(..., help="Store path, fsspec URL or registered dataset name."),
        as_json: bool = typer.Option(False, "--json", help="Print one JSON object (ok, and per store its "
                                     "scenes, checks and violations) instead of tables."),
    ) -> None:
        """Check every invariant of schema v1 on a store and print a report; exit code 1 on violations.

        Example: emp validate stores/av2-val --json
        """
        from emp_data.manifest import store_paths
        from emp_data.registry import resolve_paths
        from emp_data.validate import validate_store

        # (a dataset committed as a manifest is validated shard by shard)
        reports = [validate_store(path) for p in resolve_paths(store) for path in store_paths(p)]
        failed = any(not r.ok for r in reports)
        if as_json:
            typer.echo(json.dumps({
                "dataset": store,
                "ok": not failed,
                "stores": [{
                    "path": r.path, "ok": r.ok, "scenes": r.scenes, "checks_run": r.checks_run,
                    "violations": [{"check": v.check, "count": v.count, "example": v.example} for v in r.violations],
                } for r in reports],
            }, indent=2))
            if failed:
                raise typer.Exit(1)
            return
        for report in reports:
            if report.ok:
                console.print(
                    f"[green]ok[/] {report.path}: {report.scenes:,} scenes, {report.checks_run} checks passed",
                    highlight=False,
                )
                continue
            t = Table(title=f"{report.path}: {len(report.violations)} violated invariant(s)")
            t.add_column("invariant")
            t.add_column("rows", justify="right")
            t.add_column("first example", overflow="fold")
            for v in report.violations:
                t.add_row(v.check, f"{v.count:,}", v.example)
            console.print(t)
        if failed:
            raise typer.Exit(1)
