"""`emp import logs --check`: dry-run a mapping on the first rows of the first file.

Nothing is written. For every field the mapping names it shows the user's column, its type, the unit
or convention applied and a few values before and after conversion, then what the sample's checks
found (bad rows, unmapped type labels) and, with a map, what the lanes GeoJSON becomes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import polars as pl

from emp_adapters.base import ImportReport
from emp_adapters.logs.geo import Projection
from emp_adapters.logs.lanes_geojson import load_lanes
from emp_adapters.logs.mapping import Mapping, load_mapping
from emp_adapters.logs.read import (
    ROW,
    canonical_exprs,
    check_rows,
    expand_tracks,
    file_schema,
    label_codes,
    scan,
)
from emp_data.schema import ObjectType


@dataclass
class CheckRow:
    field: str
    column: str
    dtype: str
    conversion: str
    raw: str
    converted: str
    ok: bool = True


@dataclass
class CheckResult:
    file: Path
    files: int
    sample_rows: int
    rows: list[CheckRow] = field(default_factory=list)
    issues: ImportReport = field(default_factory=ImportReport)
    notes: list[str] = field(default_factory=list)


def _fmt(values: list, n: int = 3) -> str:
    out = []
    for v in values[:n]:
        if isinstance(v, float):
            out.append("NaN" if math.isnan(v) else f"{v:.6g}")
        else:
            out.append(str(v))
    return ", ".join(out)


def _conversion(mapping: Mapping, name: str) -> str:
    tm = mapping.tracks
    spec = getattr(tm, name, None)
    if name == "timestamp":
        return f"{spec.unit} -> ns" + (f" (format {spec.format})" if spec.format else "")
    if name in ("x", "y", "z", "length", "width"):
        return f"{spec.unit} -> m"
    if name == "lat":
        return "degrees -> y, local metres (projected)"
    if name == "lon":
        return "degrees -> x, local metres (projected)"
    if name == "heading":
        return f"{spec.unit}, {spec.convention} -> rad, 0 = east, counter-clockwise"
    if name in ("speed", "vx", "vy"):
        return f"{spec.unit} -> m/s"
    if name == "object_type":
        if not spec.values:
            return f"labels must be canonical type names; others -> {spec.default}"
        return f"value table ({len(spec.values)} labels), others -> {spec.default}"
    return "as string"


def check_mapping(
    tracks: str, mapping_path: str | Path, map_path: str | Path | None = None, rows: int = 10
) -> CheckResult:
    mapping = load_mapping(mapping_path)
    files = expand_tracks(str(tracks))
    path = files[0]
    schema = file_schema(path, mapping)
    result = CheckResult(file=path, files=len(files), sample_rows=0)
    tm = mapping.tracks
    sources = tm.source_columns()
    missing = [c for c in sources.values() if c not in schema]
    lf = scan(path, mapping).with_row_index(ROW).head(rows)
    present = [c for c in dict.fromkeys(sources.values()) if c in schema]
    raw = lf.select(present).collect() if present else pl.DataFrame()
    result.sample_rows = raw.height
    conv = None
    if not missing:
        conv = lf.select(canonical_exprs(mapping, schema)).collect()
        checked = check_rows(conv, path, mapping, result.issues)
        if tm.geographic and checked.height:
            centre = (float(checked["lat"].mean()), float(checked["lon"].mean()))
            projection = Projection.from_config(mapping.projection, centre, mapping.path)
            x, y = projection.to_xy(checked["lat"].to_numpy(), checked["lon"].to_numpy())
            conv = conv.join(
                checked.select(ROW).with_columns(pl.Series("x_m", x), pl.Series("y_m", y)), on=ROW, how="left"
            )
            result.notes.append(f"projection (centred on the sample; the import centres on all rows): {projection.crs}")
        if "label" in conv.columns:
            codes = label_codes(conv["label"], tm.object_type, result.issues)
            conv = conv.with_columns(pl.Series("type", [ObjectType(int(c)).name.lower() for c in codes]))
    canon = {"log_id": None, "track_id": "track", "timestamp": "t", "x": "x", "y": "y", "lat": "y_m", "lon": "x_m"}
    canon.update({k: k for k in ("heading", "speed", "vx", "vy", "length", "width")})
    canon["object_type"] = "type"
    for name, column in sources.items():
        dtype = str(schema[column]) if column in schema else "-"
        sample = _fmt(raw[column].to_list()) if column in raw.columns else ""
        target = canon.get(name)
        if column not in schema:
            result.rows.append(CheckRow(name, column, dtype, "column not in the file", "", "", ok=False))
            continue
        out = ""
        if conv is not None and target is not None and target in conv.columns:
            out = _fmt(conv[target].to_list())
        elif name == "log_id":
            out = "scene per value"
        elif name == "z":
            out = "not stored (schema v1 states have no height)"
        result.rows.append(CheckRow(name, column, dtype, _conversion(mapping, name), sample, out))
    if tm.log_id is None:
        result.rows.append(CheckRow("log_id", "-", "-", "one log per file", "", path.stem))
    if tm.heading is None:
        result.rows.append(CheckRow("heading", "-", "-", "derived from motion", "", ""))
    if tm.speed is None and tm.vx is None:
        result.rows.append(CheckRow("speed", "-", "-", "derived from positions", "", ""))
    if tm.object_type is None:
        result.rows.append(CheckRow("object_type", "-", "-", "not mapped: every track is unknown", "", ""))
    result.notes.append(
        f"resample: {mapping.resample.hz:g} Hz, no interpolation across gaps > {mapping.resample.max_gap:g} s; "
        f"checks: jumps > {mapping.checks.max_speed:g} m/s, |coordinate| > {mapping.checks.max_abs_coordinate:g} m"
    )
    if map_path is not None and not missing:
        projection = None
        if tm.geographic and conv is not None and conv.height:
            centre = (float(conv["lat"].drop_nans().mean() or 0.0), float(conv["lon"].drop_nans().mean() or 0.0))
            projection = Projection.from_config(mapping.projection, centre, mapping.path)
        lanes = load_lanes(map_path, mapping, projection, result.issues)
        links = lanes.lane_links["target"]
        result.notes.append(
            f"map {map_path}: {lanes.num_lanes} lanes, {len(lanes.lane_points['x'])} points, "
            f"{len(links)} links ({int((links < 0).sum())} dangling)"
        )
    return result
