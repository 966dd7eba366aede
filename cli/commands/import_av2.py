"""`emp import av2`: Argoverse 2 motion-forecasting scenarios into a store.

The converter is emp_adapters.argoverse.av2; this module is only its command line.
"""

from __future__ import annotations

from pathlib import Path

import typer

from emp_adapters.argoverse.av2 import import_av2
from emp_cli.console import console, err_console
from emp_cli.import_report import JSON_HELP, import_progress, print_import_summary


def register(app: typer.Typer) -> None:
    @app.command("av2")
    def av2_command(
        src: Path = typer.Argument(..., help="Folder holding AV2 scenario folders (any depth: train/val/test)."),
        out: str = typer.Option(..., "--out", "-o", help="Store to write (a folder, or s3://bucket/prefix)."),
        split: str = typer.Option("", "--split", help="Split name to record; default: the enclosing "
                                  "train/val/test folder name."),
        workers: int = typer.Option(1, "--workers", "-j", help="Worker processes (output identical for any N)."),
        scheduler: str = typer.Option(None, "--scheduler", envvar="EMP_SCHEDULER", help="Run on this Dask cluster "
                                       "(tcp://HOST:8786): each task writes its part into --out; same bytes."),
        shard: str = typer.Option(None, "--shard", help="Import only the K-th of N disjoint parts, e.g. 2/8."),
        shards: bool = typer.Option(False, "--shards", help="Write one shard store per unit of work and a "
                                    "dataset manifest at --out (read as one dataset), locally or on --scheduler."),
        strict: bool = typer.Option(False, "--strict", help="Stop at the first bad scenario."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing store."),
        resume: bool = typer.Option(True, "--resume/--no-resume", help="Finish an interrupted import "
                                    "(default) or start over."),
        as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
    ) -> None:
        """Import Argoverse 2 motion-forecasting scenarios (parquet + map JSON) into a store.

        Every track and state is kept with its type and category, exact timestamps, the focal agent
        and current step 49, and the map's lanes (centerline, boundaries, links), drivable areas and
        crossings. Bad scenarios are listed in STORE.status.csv; the rest is imported.

        Example: emp import av2 ~/data/av2/train --out av2-train --workers 4

        Example (4 machines): emp import av2 train --out av2-train-2 --shard 2/4

        Example (a Dask cluster, into S3): emp import av2 train --out s3://fleet/av2-train --scheduler tcp://head:8786

        Example (one shard store per task, one manifest): emp import av2 train --out av2-train --shards -j 4
        """
        with import_progress() as on_progress:
            store, report = import_av2(
                src, out, split=split, workers=workers, scheduler=scheduler, shard=shard, shards=shards, strict=strict,
                overwrite=overwrite, resume=resume, on_progress=on_progress, log=err_console.print,
            )
        print_import_summary(report, console, out, store.size_on_disk() if store is not None else None, as_json=as_json)
