"""`emp filter`: keep the agents and lanes around each scenario's focal agent."""

from __future__ import annotations

import typer

from emp_cli.commands.window import (
    NAME_HELP,
    RESUME_HELP,
    SCHEDULER_HELP,
    UNIT_WORKERS_HELP,
    parse_codes,
    parse_types,
    run_shaping,
    summary_table,
)
from emp_cli.console import console
from emp_data.errors import ConfigError


def parse_distance(text: str, option: str) -> float | None:
    """A distance in metres, or 'off' to disable the rule."""
    if text.strip().lower() in ("off", "none"):
        return None
    try:
        value = float(text)
    except ValueError as err:
        raise ConfigError(f"{option}: expected metres or 'off', got {text!r}") from err
    if not value >= 0:
        raise ConfigError(f"{option}: must be >= 0 (or 'off'), got {text!r}")
    return value


LANE_TYPES_HELP = ("Of the lanes in the region, keep only these lane types, e.g. vehicle,bike,bus (what AV2's maps "
                   "hold: no sidewalks); default: every type.")


def parse_lane_types(text: str | None) -> tuple[int, ...] | None:
    """'vehicle,bike,bus' -> LaneType codes."""
    from emp_data.schema import LaneType

    return parse_codes(text, "--lane-types", LaneType)


def register(app: typer.Typer) -> None:
    @app.command("filter")
    def filter_(
        src: str = typer.Argument(..., help="Source store (windowed: every scene has a focal agent)."),
        out: str = typer.Option(..., "--out", "-o", help="Output store path."),
        radius: str = typer.Option(
            "150", help="Drop agents farther than this (L2, metres) from the focal agent at the current step; 'off'."
        ),
        lane_radius: str = typer.Option(
            "150", help="Keep lanes (and polygons) with any point within this of the focal agent; 'off'."
        ),
        lane_shape: str = typer.Option(
            "box", help="Lane region: box (|x'|,|y'| <= r in the focal frame, the published rule) or circle."
        ),
        lane_test: str = typer.Option(
            "segments", help="Lane region test: segments (any part of a polyline) or points (its vertices only, "
            "the published waypoint test; drops long straight lanes whose ends are outside)."
        ),
        types: str = typer.Option(None, help="Keep only these object types, e.g. vehicle,bus,cyclist."),
        lane_types: str = typer.Option(None, help=LANE_TYPES_HELP),
        min_history_steps: int = typer.Option(
            0, help="Drop agents with fewer valid states than this up to the current step."
        ),
        max_lane_distance: str = typer.Option(
            "5", help="Drop agents farther than this (m) from every kept lane's centre line (published: 5); 'off'."
        ),
        keep_unobserved: bool = typer.Option(
            False, help="Keep agents with no valid state at the current step (the published code drops them)."
        ),
        workers: int = typer.Option(1, help=UNIT_WORKERS_HELP),
        scheduler: str = typer.Option(None, "--scheduler", envvar="EMP_SCHEDULER", help=SCHEDULER_HELP),
        resume: bool = typer.Option(False, help=RESUME_HELP),
        name: str = typer.Option(None, help=NAME_HELP),
        overwrite: bool = typer.Option(False, help="Replace an existing output store."),
    ) -> None:
        """Filter agents, lanes and polygons around the focal agent at the current step.

        Rules, in order: --types, observed at the current step, --radius, --min-history-steps, the
        lane region, --lane-types, --max-lane-distance. The focal agent is always kept. Prints how many agents and
        lanes each rule removed. Defaults are the published EMP preprocessing.

        Example: emp filter fleet-scenarios --out fleet-filtered --radius 150 --max-lane-distance 5

        Example (lanes as AV2's maps hold them, no sidewalks): emp filter sim-scenarios --out sim-filtered
        --lane-types vehicle,bike,bus

        Example (a Dask cluster): emp filter s3://fleet/scenarios.zarr --out s3://fleet/filtered.zarr
        --scheduler tcp://head:8786
        """
        from emp_data.transforms.filter import FilterReport, filter_scene
        from emp_data.transforms.units import filter_planner

        cfg = filter_config(radius=radius, lane_radius=lane_radius, lane_shape=lane_shape, lane_test=lane_test,
                            types=types, min_history_steps=min_history_steps, max_lane_distance=max_lane_distance,
                            keep_unobserved=keep_unobserved, lane_types=lane_types)
        report = FilterReport()

        def transform(scenes):
            for scene in scenes:
                yield filter_scene(scene, cfg, report)

        run_shaping(
            src, out, command="filter", config=cfg.as_dict(), transform=transform,
            attrs={}, name=name, overwrite=overwrite, resume=resume, scheduler=scheduler,
            units=filter_planner(cfg, report), workers=workers,
        )
        console.print(summary_table("filter", filter_rows(report)))


def filter_config(
    *, radius: str, lane_radius: str, lane_shape: str, lane_test: str, types: str | None, min_history_steps: int,
    max_lane_distance: str, keep_unobserved: bool, lane_types: str | None = None,
):
    """FilterConfig from the command-line values ('off' turns a distance rule off)."""
    from emp_data.transforms.filter import FilterConfig

    cfg = FilterConfig(
        radius=parse_distance(radius, "--radius"),
        lane_radius=parse_distance(lane_radius, "--lane-radius"),
        lane_shape=lane_shape,
        lane_test=lane_test,
        types=parse_types(types, "--types"),
        min_history_steps=min_history_steps,
        max_lane_distance=parse_distance(max_lane_distance, "--max-lane-distance"),
        require_current=not keep_unobserved,
        lane_types=parse_lane_types(lane_types),
    )
    cfg.check()
    return cfg


def filter_rows(report) -> list:
    """What each rule removed, for the summary table."""
    rules = {
        "types": "--types",
        "not_observed_at_current": "not observed at the current step",
        "radius": "--radius",
        "min_history": "--min-history-steps",
        "off_lane": "--max-lane-distance",
    }
    rows = [("scenes", report.scenes), ("agents in", report.agents_in)]
    rows += [(f"  removed by {label}", report.agents_removed[k]) for k, label in rules.items()]
    rows += [("agents kept", report.agents_out), ("lanes in", report.lanes_in),
             ("  removed by --lane-radius", report.lanes_removed),
             ("  removed by --lane-types", report.lanes_removed_by_type), ("lanes kept", report.lanes_out),
             ("polygons removed by --lane-radius", report.polygons_removed)]
    if report.off_lane_skipped_no_lanes:
        rows.append(("scenes without lanes (off-lane rule skipped)", report.off_lane_skipped_no_lanes))
    return rows
