"""`emp shape`: window, filter and normalize a log in one streaming pass with one write."""

from __future__ import annotations

import typer

from emp_cli.commands.filter import LANE_TYPES_HELP, filter_config, filter_rows
from emp_cli.commands.window import (
    NAME_HELP,
    RESUME_HELP,
    SCHEDULER_HELP,
    WORKERS_HELP,
    run_shaping,
    summary_table,
    window_attrs,
    window_config,
    window_rows,
)
from emp_cli.console import console, err_console
from emp_data.errors import ConfigError


def register(app: typer.Typer) -> None:
    @app.command("shape")
    def shape(
        src: str = typer.Argument(..., help="Source store path or registered name (an imported fleet log)."),
        out: str = typer.Option(..., "--out", "-o", help="Output store path (training scenarios)."),
        history: float = typer.Option(5.0, help="History seconds, the current step included (as emp window)."),
        future: float = typer.Option(6.0, help="Future seconds after the current step."),
        stride: float = typer.Option(1.0, help="Seconds between window starts."),
        hz: float = typer.Option(10.0, help="Target rate (as emp window); 0 keeps each scene's own rate."),
        focal: str = typer.Option("auto", help="Focal policy: given, moving or auto (as emp window)."),
        focal_types: str = typer.Option(
            "vehicle,pedestrian,motorcyclist,cyclist,bus,truck", help="Object types a 'moving' focal may have."
        ),
        min_motion: float = typer.Option(2.0, help="Metres a 'moving' focal must move between the window's ends."),
        max_focal_per_window: int = typer.Option(0, help="At most this many focal agents per window (0: no limit)."),
        scored: bool = typer.Option(False, "--scored/--no-scored", help="Mark agents SCORED (as emp window)."),
        radius: float = typer.Option(
            150.0, help="Metres around the focal agent at the current step: the window's crop and the filter's "
            "agent radius (published: 150)."
        ),
        lane_radius: str = typer.Option("150", help="The filter's lane region (as emp filter); 'off'."),
        lane_shape: str = typer.Option("box", help="Lane region: box (published) or circle."),
        lane_test: str = typer.Option("segments", help="Lane region test: segments or points (as emp filter)."),
        types: str = typer.Option(None, help="Keep only these object types, e.g. vehicle,bus,cyclist."),
        lane_types: str = typer.Option(None, help=LANE_TYPES_HELP),
        min_history_steps: int = typer.Option(0, help="Drop agents with fewer valid states up to the current step."),
        max_lane_distance: str = typer.Option("5", help="Drop agents farther than this from every kept lane; 'off'."),
        precision: str = typer.Option("exact", help="'exact', 'float32' or 'mm' (as emp normalize)."),
        workers: int = typer.Option(1, help=WORKERS_HELP),
        scheduler: str = typer.Option(None, "--scheduler", envvar="EMP_SCHEDULER", help=SCHEDULER_HELP),
        shards: bool = typer.Option(False, "--shards", help="Write a dataset of many shard stores: each unit's "
                                    "task writes a complete store under OUT/shards/, then OUT/dataset.json is "
                                    "committed (no single commit pass over the data; reads as one dataset)."),
        resume: bool = typer.Option(False, help=RESUME_HELP),
        name: str = typer.Option(None, help=NAME_HELP),
        overwrite: bool = typer.Option(False, help="Replace an existing output store."),
    ) -> None:
        """Window, filter and normalize in one pass: the same bytes as the three commands in a row.

        Equal, content hash included, to
        emp window SRC --radius R ... ; emp filter --radius R ... ; emp normalize ...
        with the same options, without writing the two intermediate stores. The lineage records each
        stage's command and config. The windows of a log are read block by block (memory bounded by a
        window) and split across --workers; the output does not depend on their number. Prints what
        every stage kept and dropped.

        Example: emp shape fleet-logs --out fleet-train --stride 1 --radius 150 --workers 2

        Example (a Dask cluster, into object storage): emp shape s3://fleet/logs.zarr --out
        s3://fleet/train.zarr --scheduler tcp://head:8786

        Example (a fleet-scale dataset of shard stores): emp shape s3://fleet/logs.zarr --out
        s3://fleet/train --shards --scheduler tcp://head:8786
        """
        from emp_data.transforms.driver import Stage
        from emp_data.transforms.quantize import COMPRESSION, precision_grid
        from emp_data.transforms.shape import ShapeConfig, ShapeReport, shape_scenes
        from emp_data.transforms.units import block_planner

        wcfg = window_config(
            history=history, future=future, stride=stride, hz=hz, focal=focal, focal_types=focal_types,
            min_motion=min_motion, max_focal_per_window=max_focal_per_window, scored=scored, radius=radius,
        )
        fcfg = filter_config(
            radius=str(radius) if radius else "off", lane_radius=lane_radius, lane_shape=lane_shape,
            lane_test=lane_test, types=types, min_history_steps=min_history_steps,
            max_lane_distance=max_lane_distance, keep_unobserved=False, lane_types=lane_types,
        )
        try:
            precision_grid(precision)
        except ConfigError as err:
            raise ConfigError(f"--precision: {err}") from None
        ncfg: dict = {"frame": "focal"}
        nattrs: dict = {"frame": "focal"}
        if precision != "exact":  # as emp normalize records it
            ncfg["precision"] = precision
            nattrs.update(precision=precision, compression=COMPRESSION[precision])
        stages = [
            Stage("window", wcfg.as_dict(), window_attrs(src, wcfg)),
            Stage("filter", fcfg.as_dict(), {}),
            Stage("normalize", ncfg, nattrs),
        ]
        report = ShapeReport()
        config = ShapeConfig(wcfg, fcfg, normalize=True, precision=precision)
        run_shaping(
            src, out, command="shape", config={}, attrs={}, name=name, overwrite=overwrite, resume=resume,
            stages=stages,
            produce=lambda store, on_block: shape_scenes(store, config, report, workers=workers, on_block=on_block,
                                                         flat=True),
            scheduler=scheduler, units=block_planner(config, report), workers=workers, shards=shards,
        )
        console.print(summary_table("window", window_rows(report.window)))
        console.print(summary_table("filter", filter_rows(report.filter)))
        if report.window.scenarios == 0:
            err_console.print("[yellow]warning:[/] no window had an eligible focal agent; the store is empty")
