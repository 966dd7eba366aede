"""`emp import av1`: Argoverse 1 forecasting CSVs with their city vector maps into a store.

The converter is emp_adapters.argoverse.av1; this module is only its command line.
"""

from __future__ import annotations

from pathlib import Path

import typer

from emp_adapters.argoverse.av1 import import_av1
from emp_adapters.argoverse.av1_scenario import AV1_RADIUS_M
from emp_cli.console import console, err_console
from emp_cli.import_report import JSON_HELP, import_progress, print_import_summary


def register(app: typer.Typer) -> None:
    @app.command("av1")
    def av1_command(
        src: Path = typer.Argument(..., help="Folder holding AV1 forecasting CSVs (any depth)."),
        map_dir: Path = typer.Option(..., "--map-dir", help="Folder with the AV1 map_files/ (vector-map XML)."),
        out: str = typer.Option(..., "--out", "-o", help="Store to write (a folder, or s3://bucket/prefix)."),
        split: str = typer.Option("", "--split", help="Split name to record; default: the enclosing "
                                  "train/val/test_obs folder name."),
        radius: float = typer.Option(AV1_RADIUS_M, "--radius", help="Keep lanes within this many metres "
                                     "of the focal agent."),
        workers: int = typer.Option(1, "--workers", "-j", help="Worker processes (output identical for any N)."),
        scheduler: str = typer.Option(None, "--scheduler", envvar="EMP_SCHEDULER", help="Run on this Dask cluster "
                                       "(tcp://HOST:8786): each task writes its part into --out; same bytes."),
        shard: str = typer.Option(None, "--shard", help="Import only the K-th of N disjoint parts, e.g. 2/8."),
        shards: bool = typer.Option(False, "--shards", help="Write one shard store per unit of work and a "
                                    "dataset manifest at --out (read as one dataset), locally or on --scheduler."),
        strict: bool = typer.Option(False, "--strict", help="Stop at the first bad sequence."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing store."),
        resume: bool = typer.Option(True, "--resume/--no-resume", help="Finish an interrupted import "
                                    "(default) or start over."),
        as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
    ) -> None:
        """Import Argoverse 1 forecasting CSVs with their city's vector map into a store.

        AGENT becomes the focal agent, AV the ego (track id "AV"), OTHERS keep their partial tracks;
        velocity and heading are derived from positions; each scene gets the lanes within --radius m
        of the focal agent. Bad sequences are listed in STORE.status.csv; the rest is imported.

        Example: emp import av1 ~/data/av1/train --map-dir ~/data/av1/map_files --out av1-train -j 4
        """
        with import_progress() as on_progress:
            store, report = import_av1(
                src, map_dir, out, split=split, radius=radius, workers=workers, scheduler=scheduler, shard=shard,
                shards=shards, strict=strict, overwrite=overwrite, resume=resume, on_progress=on_progress,
                log=err_console.print,
            )
        print_import_summary(report, console, out, store.size_on_disk() if store is not None else None, as_json=as_json)
