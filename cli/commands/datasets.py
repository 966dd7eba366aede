"""`emp datasets add|list|info|remove`: names for stores, usable wherever a store path is accepted."""

from __future__ import annotations

import json

import typer
from rich.table import Table

from emp_cli.console import console


def register(app: typer.Typer) -> None:
    sub = typer.Typer(
        help="Register, list, inspect and remove datasets (a name for one store or several shard stores).",
        no_args_is_help=True,
    )
    app.add_typer(sub, name="datasets")

    @sub.command("add")
    def add(
        name: str = typer.Argument(..., help="Dataset name (letters, digits, . _ -)."),
        paths: list[str] = typer.Argument(..., help="One store, or several shard stores that read as one."),
        replace: bool = typer.Option(False, "--replace", help="Re-point an existing name."),
    ) -> None:
        """Register NAME for one or more stores (shards must share schema and settings).

        Example: emp datasets add av2-train stores/av2-train-0 stores/av2-train-1
        """
        from emp_data.datasets import register_dataset

        entry = register_dataset(name, paths, replace=replace)
        console.print(f"registered [bold]{name}[/] -> {', '.join(entry['paths'])}", highlight=False)

    @sub.command("list")
    def list_(
        as_json: bool = typer.Option(False, "--json", help="Print JSON: the registry file and each name's "
                                     "stores."),
    ) -> None:
        """List registered datasets.

        Example: emp datasets list --json
        """
        from emp_data.registry import list_datasets, registry_file

        data = list_datasets()
        if as_json:
            typer.echo(json.dumps({
                "registry": str(registry_file()),
                "datasets": {name: {"paths": list(entry["paths"])} for name, entry in sorted(data.items())},
            }, indent=2))
            return
        if not data:
            console.print(f"no datasets registered ({registry_file()})", highlight=False)
            return
        t = Table(title=f"datasets ({registry_file()})")
        t.add_column("name")
        t.add_column("stores", overflow="fold")
        for name, entry in sorted(data.items()):
            t.add_row(name, "\n".join(entry["paths"]))
        console.print(t)

    @sub.command("info")
    def info(
        name: str = typer.Argument(..., help="Registered name or store path."),
        as_json: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
    ) -> None:
        """Schema version, frame, rate, steps, counts, lineage and size on disk of a dataset.

        Example: emp datasets info av2-train
        """
        from emp_data.store import open_store

        store = open_store(name)
        a = store.attrs
        info = {
            "name": name,
            "stores": a.get("shards", [store.path]),
            "schema_version": a.get("schema_version"),
            "frame": a.get("frame"),
            "hz": a.get("hz"),
            "history_steps": a.get("history_steps"),
            "future_steps": a.get("future_steps"),
            "source": a.get("source"),
            "precision": a.get("precision", "exact"),  # `emp normalize --precision`
            "counts": a.get("counts"),
            "lineage": a.get("lineage"),
            "size_bytes": store.size_on_disk(),
        }
        if as_json:
            typer.echo(json.dumps(info, indent=2, sort_keys=True))
            return
        t = Table(title=f"dataset {name}", show_header=False)
        t.add_column("key", style="bold")
        t.add_column("value", overflow="fold")
        for key, value in info.items():
            if key == "counts":
                value = ", ".join(f"{k} {v:,}" for k, v in (value or {}).items())
            elif key == "size_bytes":
                value = f"{value / 1e6:,.1f} MB"
            elif isinstance(value, dict | list):
                value = json.dumps(value, sort_keys=True)
            t.add_row(key, str(value))
        console.print(t)

    @sub.command("remove")
    def remove(name: str = typer.Argument(..., help="Registered name.")) -> None:
        """Forget a dataset name. The stores themselves are never deleted.

        Example: emp datasets remove av2-train
        """
        from emp_data.registry import remove_dataset

        entry = remove_dataset(name)
        console.print(f"forgot [bold]{name}[/] (data kept at {', '.join(entry['paths'])})", highlight=False)
