"""`emp window`: cut long scenes (fleet logs, simulations) into fixed-length scenarios.

Also home of `run_shaping`, the progress-bar wrapper that window, filter and normalize share.
"""

from __future__ import annotations

import time
from typing import Any

import typer
from rich.table import Table

from emp_cli.console import console, err_console, progress, rate_text
from emp_data.errors import ConfigError


def parse_codes(text: str | None, option: str, enum) -> tuple[int, ...] | None:
    """'a,b' -> the codes of `enum`'s members of those names (its `parse`); None for no text. A clear
    error names the option and the known names."""
    if text is None or not text.strip():
        return None
    try:
        return tuple(int(enum.parse(t)) for t in text.split(",") if t.strip())
    except ValueError as err:
        raise ConfigError(f"{option}: {err}") from err


def parse_types(text: str | None, option: str) -> tuple[int, ...] | None:
    """'vehicle,bus' -> ObjectType codes."""
    from emp_data.schema import ObjectType

    return parse_codes(text, option, ObjectType)


def run_shaping(
    src: str, out: str, *, command: str, config: dict[str, Any], transform=None, attrs: dict[str, Any],
    name: str | None, overwrite: bool, unit: str = "scenarios", resume: bool = False, stages=None,
    produce=None, scheduler: str | None = None, units=None, workers: int = 1, shards: bool = False,
):
    """Run one shaping command with a progress bar (inputs done, outputs written per second).

    `produce(store, on_block)` replaces `transform` for the block-wise commands (window, shape): the
    bar then counts blocks of windows. `units(store)` plans the same work as units for a cluster
    (`scheduler`) or an object-store output: the bar then counts the units as their futures finish."""
    from emp_data.paths import check_output_paths
    from emp_data.store import open_store
    from emp_data.transforms.driver import run_transform
    from emp_data.transforms.units import runs_as_units, source_paths, tasks_validate
    from emp_data.validate import require_valid

    store = open_store(src)
    as_units = runs_as_units(planned=units is not None, shards=shards, scheduler=scheduler, out=out, workers=workers,
                             streaming=produce is None)
    # refused before the progress bar starts (the driver checks again, for Python callers); the tasks of a
    # manifest dataset's units validate the shards they read, so the client opens none
    check_output_paths(source_paths(store), out)
    if not tasks_validate(store, as_units):
        require_valid(store, command)
    t0 = time.perf_counter()
    with progress(unit) as bar:
        task = bar.add_task(f"emp {command}", total=len(store) if produce is None and not as_units else None,
                            rate="")
        written_box = [0]

        def on_progress(done: int, written: int) -> None:
            written_box[0] = written
            rate = f"{written:,} {unit} | " + rate_text(written, time.perf_counter() - t0, unit)
            if produce is None and not as_units:
                bar.update(task, completed=done, rate=rate)
            else:
                bar.update(task, rate=rate)

        def on_block(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        result = run_transform(
            store, out, command=command, config=config, transform=transform, attrs=attrs,
            name=name, overwrite=overwrite, on_progress=on_progress, resume=resume, stages=stages,
            produce=None if produce is None else (lambda s: produce(s, on_block)), input_validated=True,
            scheduler=scheduler, units=units, on_units=on_block, workers=workers, shards=shards,
        )
    seconds = time.perf_counter() - t0
    console.print(
        f"[green]wrote[/] {result.path}: {len(result):,} {unit} from {len(store):,} scenes in {seconds:.1f} s "
        f"({rate_text(len(result), seconds, unit) or '-'}); " + _identity(result)
        + (f"; registered as [bold]{name}[/]" if name else ""),
        highlight=False,
    )
    return result


def _identity(store) -> str:
    """'content hash H', and for a dataset of shard stores (`--shards`) how many shards its manifest names."""
    content_hash = store.attrs.get("lineage", {}).get("content_hash")
    shards = f"{len(store.shards)} shard stores, one manifest" if hasattr(store, "shards") else ""
    if content_hash is None:
        return shards
    return f"{shards}, content hash {content_hash}" if shards else f"content hash {content_hash}"


def window_config(
    *, history: float, future: float, stride: float, hz: float, focal: str, focal_types: str, min_motion: float,
    max_focal_per_window: int, scored: bool, radius: float,
):
    """WindowConfig from the command-line values (0 means 'none' for --hz, --max-focal-per-window, --radius)."""
    from emp_data.schema import ObjectType
    from emp_data.transforms.window import WindowConfig

    types = parse_types(focal_types, "--focal-types")
    if radius < 0:
        raise ConfigError(f"--radius must be >= 0 metres (0: no crop), got {radius:g}")
    cfg = WindowConfig(
        history_s=history, future_s=future, stride_s=stride, hz=hz or None, focal=focal,
        focal_types=types if types is not None else tuple(int(t) for t in ObjectType),
        min_motion=min_motion, max_focal_per_window=max_focal_per_window or None, scored=scored,
        radius=radius or None,
    )
    cfg.check()
    return cfg


def window_attrs(src: str, cfg) -> dict[str, Any]:
    """The attributes `emp window` sets: rate and history / future steps."""
    attrs: dict[str, Any] = {}
    if cfg.hz:
        h, f, _ = cfg.steps(cfg.hz)
        attrs.update(hz=float(cfg.hz), history_steps=h, future_steps=f)
    else:
        from emp_data.store import open_store

        src_hz = open_store(src).attrs.get("hz")
        if not src_hz:
            raise ConfigError(f"{src}: the store has no single rate (attrs hz); give --hz")
        h, f, _ = cfg.steps(float(src_hz))
        attrs.update(history_steps=h, future_steps=f)
    return attrs


def window_rows(report) -> list[tuple[str, Any]]:
    rows = [
        ("input scenes", report.scenes_in),
        ("gap-free segments", report.segments),
        ("gaps in timelines", report.gaps),
        ("segments shorter than a window", report.short_segments),
        ("windows", report.windows),
        ("windows without an eligible focal agent (not written)", report.windows_without_focal),
        ("scenarios written", report.scenarios),
    ] + [(f"  focal policy {k}", v) for k, v in sorted(report.per_policy.items())]
    rows += [
        ("agents in windows (summed over scenarios)", report.agents_in),
        ("  dropped by the crop: not observed at the current step", report.dropped_not_observed_at_current),
        ("  dropped by the crop: --radius", report.dropped_radius),
        ("agents kept", report.agents_out),
    ]
    return rows


WORKERS_HELP = "Worker processes; the windows of one log are split across them (the output does not change)."
RESUME_HELP = "Continue an interrupted run from the parts it wrote (same bytes as an uninterrupted run)."


def summary_table(title: str, rows: list[tuple[str, Any]]) -> Table:
    t = Table(title=title, title_justify="left")
    t.add_column("")
    t.add_column("count", justify="right")
    for k, v in rows:
        t.add_row(k, f"{v:,}" if isinstance(v, int) else str(v))
    return t


NAME_HELP = "Register the output under this dataset name (like 'emp datasets add')."
UNIT_WORKERS_HELP = ("Worker processes: above 1, runs of scenes are shaped in parallel as durable parts (the output "
                     "does not change); 1 streams in this process.")
SCHEDULER_HELP = ("Run the units on this Dask cluster (tcp://HOST:8786, or $EMP_SCHEDULER); its workers read SRC "
                  "by its path or URL and write their parts straight into --out (the same bytes as a local run).")


def register(app: typer.Typer) -> None:
    @app.command("window")
    def window(
        src: str = typer.Argument(..., help="Source store path or registered name (e.g. an imported fleet log)."),
        out: str = typer.Option(..., "--out", "-o", help="Output store path."),
        history: float = typer.Option(5.0, help="History seconds, the current step included (AV2: 5)."),
        future: float = typer.Option(6.0, help="Future seconds after the current step (AV2: 6)."),
        stride: float = typer.Option(1.0, help="Seconds between window starts."),
        hz: float = typer.Option(
            10.0, help="Target rate: exact decimation where the rates divide, interpolation otherwise; "
            "0 keeps each scene's own rate."
        ),
        focal: str = typer.Option(
            "auto", help="Focal policy: given (the source's focal, AV2/AV1), moving (logs), or auto "
            "(given when a scene has a focal agent, else moving)."
        ),
        focal_types: str = typer.Option(
            "vehicle,pedestrian,motorcyclist,cyclist,bus,truck", help="Object types a 'moving' focal may have."
        ),
        min_motion: float = typer.Option(2.0, help="Metres a 'moving' focal must move between the window's ends."),
        max_focal_per_window: int = typer.Option(
            0, help="At most this many focal agents per window, most moving first (0: no limit)."
        ),
        scored: bool = typer.Option(
            False, "--scored/--no-scored", help="Mark other agents of the focal types valid over the window SCORED."
        ),
        radius: float = typer.Option(
            150.0, help="Keep only agents observed at the current step within this many metres of the focal "
            "agent, what 'emp filter --radius' with the same or a smaller radius can keep (published: 150); "
            "0: keep every agent of the window."
        ),
        workers: int = typer.Option(1, help=WORKERS_HELP),
        scheduler: str = typer.Option(None, "--scheduler", envvar="EMP_SCHEDULER", help=SCHEDULER_HELP),
        resume: bool = typer.Option(False, help=RESUME_HELP),
        name: str = typer.Option(None, help=NAME_HELP),
        overwrite: bool = typer.Option(False, help="Replace an existing output store."),
    ) -> None:
        """Cut long scenes into scenarios of history + future seconds, one per (window, focal agent).

        Windows never span a gap in a log's timeline and never mix logs; windows without an eligible
        focal agent are counted, not written. Each scenario keeps the agents within --radius of its
        focal agent; all windows of a log share one stored map. Logs are read block by block (memory
        is bounded by a window, not by the log) and the blocks are split across --workers.

        Example: emp window fleet-logs --out fleet-scenarios --history 5 --future 6 --stride 1 --workers 2

        Example (a Dask cluster, into object storage): emp window s3://fleet/logs.zarr --out
        s3://fleet/scenarios.zarr --scheduler tcp://head:8786
        """
        from emp_data.transforms.shape import ShapeConfig, ShapeReport, shape_scenes
        from emp_data.transforms.units import block_planner

        cfg = window_config(
            history=history, future=future, stride=stride, hz=hz, focal=focal, focal_types=focal_types,
            min_motion=min_motion, max_focal_per_window=max_focal_per_window, scored=scored, radius=radius,
        )
        report = ShapeReport()
        run_shaping(
            src, out, command="window", config=cfg.as_dict(), attrs=window_attrs(src, cfg), name=name,
            overwrite=overwrite, resume=resume,
            produce=lambda store, on_block: shape_scenes(store, ShapeConfig(cfg), report, workers=workers,
                                                         on_block=on_block),
            scheduler=scheduler, units=block_planner(ShapeConfig(cfg), report), workers=workers,
        )
        console.print(summary_table("windows", window_rows(report.window)))
        if report.window.scenarios == 0:
            err_console.print("[yellow]warning:[/] no window had an eligible focal agent; the store is empty")
