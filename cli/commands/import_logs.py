"""`emp import logs`: your fleet logs + a TOML column mapping -> a scenario store (one scene per log)."""

from __future__ import annotations

import time
from pathlib import Path

import typer
from rich.table import Table

from emp_cli.console import console, err_console, progress, rate_text
from emp_cli.import_report import JSON_HELP, print_import_summary, store_size

HELP = (
    "Import your fleet logs (one row per log, time and object) into a scenario store, one scene per log.\n\n"
    "A TOML mapping names your columns and their units, so no code is needed: timestamps in s, ms, us, ns or "
    "datetimes; positions in metres or lat/lon; heading in rad or deg (enu or compass; absent: derived from "
    "motion); speed in m/s, km/h, mph or vx/vy (absent: derived); object types through a value table. Tracks are "
    "resampled to \\[resample] hz (default 10) without interpolating across gaps longer than max_gap. Files: "
    "Parquet, CSV, Arrow IPC / Feather, NDJSON; a glob or a folder reads many. Problems are reported in a status "
    "table next to the store (--strict: fatal). Map lanes longer than 30 m are cut into chained pieces "
    "(--max-lane-length). See docs/adapters.md, 'Fleet logs'.\n\n"
    "Example:\n\n"
    "emp import logs --tracks 'logs/*.parquet' --mapping mapping.toml --map lanes.geojson --out stores/fleet\n\n"
    "Dry-run a mapping on the first rows (prints what each column becomes, writes nothing):\n\n"
    "emp import logs --tracks 'logs/*.parquet' --mapping mapping.toml --check"
)


def register(import_app: typer.Typer) -> None:
    @import_app.command("logs", help=HELP)
    def logs(
        tracks: str = typer.Option(..., "--tracks", help="Track file, folder or glob (quote globs)."),
        mapping: Path = typer.Option(..., "--mapping", help="TOML mapping of your columns and units."),
        map_path: Path | None = typer.Option(None, "--map", help="Lanes: GeoJSON LineString centre lines."),
        out: str | None = typer.Option(None, "--out", help="Store to write (a folder, or s3://bucket/prefix; "
                                        "required unless --check)."),
        strict: bool = typer.Option(False, "--strict", help="Fail on the first bad row / log instead of reporting it."),
        check: bool = typer.Option(False, "--check", help="Dry-run the mapping on the first rows; write nothing."),
        check_rows: int = typer.Option(10, "--check-rows", min=1, help="Rows --check reads."),
        workers: int = typer.Option(1, "--workers", min=1, help="Worker processes converting logs in parallel."),
        scheduler: str = typer.Option(None, "--scheduler", envvar="EMP_SCHEDULER", help="Run on this Dask cluster "
                                       "(tcp://HOST:8786): each task writes its part into --out; same bytes."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing store at --out."),
        shards: bool = typer.Option(False, "--shards", help="Write one shard store per unit of logs and a "
                                    "dataset manifest at --out (read as one dataset), locally or on --scheduler."),
        max_lane_length: str = typer.Option(
            "30", "--max-lane-length",
            help="Cut map lanes longer than this (m) into chained pieces, AV2's lane scale (docs/transforms.md); "
            "'off' keeps the lanes as given.",
        ),
        resume: bool = typer.Option(
            True,
            "--resume/--no-resume",
            help="Finish an interrupted import of the same inputs (default) or start over.",
        ),
        as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
    ) -> None:
        if check:
            _print_check(tracks, mapping, map_path, check_rows)
            return
        if out is None:
            raise typer.BadParameter("--out is required (or use --check to dry-run the mapping)", param_hint="--out")
        from emp_data.transforms.lanes import parse_max_lane_length

        max_length = parse_max_lane_length(max_lane_length)
        _run_import(tracks, mapping, map_path, out, strict, workers, overwrite, resume, max_length, as_json,
                    scheduler, shards)


def _run_import(
    tracks: str,
    mapping: Path,
    map_path: Path | None,
    out: str,
    strict: bool,
    workers: int,
    overwrite: bool,
    resume: bool,
    max_lane_length: float | None = None,
    as_json: bool = False,
    scheduler: str | None = None,
    shards: bool = False,
) -> None:
    from emp_adapters.logs.importer import import_logs, plan_import

    t0 = time.perf_counter()
    plan = plan_import(tracks, mapping, strict)  # mapping and file errors show before the progress bar
    with progress("rows") as bar:
        task = bar.add_task("import logs", total=None, rate="")

        def on_progress(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total, rate=rate_text(done, time.perf_counter() - t0, "rows"))

        store, report = import_logs(
            tracks,
            mapping,
            out,
            map_path=map_path,
            strict=strict,
            workers=workers,
            scheduler=scheduler,
            shards=shards,
            overwrite=overwrite,
            resume=resume,
            on_progress=on_progress,
            plan=plan,
            log=lambda message: err_console.print(message, highlight=False),
            max_lane_length=max_lane_length,
        )
    if "://" in out:  # a store on object storage: its status table stays with the command's output
        print_import_summary(report, console, None, None, as_json=as_json)
        return
    report.write(out)
    print_import_summary(report, console, out, store_size(out), as_json=as_json)
    if as_json:
        return
    rows = report.counters.get("input rows", 0)
    seconds = time.perf_counter() - t0
    console.print(f"{rows:,} input rows in {seconds:.1f} s ({rate_text(rows, seconds, 'rows')})", highlight=False)
    del store


def _print_check(tracks: str, mapping: Path, map_path: Path | None, rows: int) -> None:
    from emp_adapters.logs.check import check_mapping

    result = check_mapping(tracks, mapping, map_path, rows)
    t = Table(title=f"{result.file}: first {result.sample_rows} rows ({result.files} file(s) match)")
    for col in ("field", "your column", "type", "conversion", "your values", "becomes"):
        t.add_column(col, overflow="fold")
    for r in result.rows:
        style = None if r.ok else "red"
        t.add_row(r.field, r.column, r.dtype, r.conversion, r.raw, r.converted, style=style)
    console.print(t)
    for note in result.notes:
        console.print(note, highlight=False)
    for p in result.issues.problems:
        err_console.print(f"[yellow]problem:[/] {p.file}: {p.reason}", highlight=False, soft_wrap=True)
    for key, n in result.issues.counters.items():
        console.print(f"in the sample: {key}: {n}", highlight=False)
    if any(not r.ok for r in result.rows):
        raise typer.Exit(1)
