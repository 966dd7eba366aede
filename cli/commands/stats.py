"""`emp stats`: dataset statistics as rich tables, several stores side by side, or stable JSON."""

from __future__ import annotations

import json
from typing import Any

import typer
from rich.table import Table

from emp_cli.console import console


def _num(v: Any, digits: int = 1) -> str:
    if v is None:
        return "-"
    if isinstance(v, int):
        return f"{v:,}"
    return f"{v:,.{digits}f}"


def _pct(n: int, total: int) -> str:
    return f"{n:,} ({100.0 * n / total:.1f}%)" if total else f"{n:,}"


def _table(title: str, labels: list[str], rows: list[tuple[str, list[str]]], caption: str | None = None) -> Table:
    t = Table(title=title, title_justify="left", caption=caption, caption_justify="left")
    t.add_column("")
    for lab in labels:
        t.add_column(lab, justify="right", overflow="fold")
    for name, cells in rows:
        t.add_row(name, *cells)
    return t


def _keys(docs: list[dict], *path: str) -> list[str]:
    seen: list[str] = []
    for d in docs:
        node = d
        for p in path:
            node = node.get(p, {})
        for k in node:
            if k not in seen:
                seen.append(k)
    return seen


def render(doc: dict[str, Any]) -> list[Table]:
    """The stats document as rich tables, one column per store."""
    stores = doc["stores"]
    labels = [s["label"] for s in stores]
    out = []
    out.append(_table("overview", labels, [
        ("frame / hz", [f"{s['frame']} / {_num(s['hz'], 1)}" for s in stores]),
        ("history + future steps", [f"{s['history_steps']} + {s['future_steps']}" for s in stores]),
        ("scenes", [_num(s["scenes"]["count"]) for s in stores]),
        ("total duration (h)", [_num(s["scenes"]["duration_s"]["total"] / 3600.0, 2) for s in stores]),
        ("scene duration min / p50 / max (s)", [
            " / ".join(_num(s["scenes"]["duration_s"][k]) for k in ("min", "p50", "max")) for s in stores
        ]),
        ("logs", [_num(s["logs"]["count"]) for s in stores]),
        ("scenes per log min / p50 / max", [
            " / ".join(_num(s["logs"]["scenes_per_log"][k], 1) for k in ("min", "p50", "max")) for s in stores
        ]),
        ("agents", [_num(s["agents"]["count"]) for s in stores]),
        ("agents per scene mean / p50 / max", [
            " / ".join(_num(s["agents"]["per_scene"][k]) for k in ("mean", "p50", "max")) for s in stores
        ]),
        ("states", [_num(s["agents"]["states"]) for s in stores]),
        ("size on disk (MB)", [_num(s["size_bytes"] / 1e6, 1) if s["size_bytes"] >= 0 else "-" for s in stores]),
        ("content hash", [s["content_hash"][:12] for s in stores]),
    ]))
    for key, title in (("splits", "scenarios per split"), ("cities", "scenarios per city")):
        rows = [(k or "''", [_pct(s[key].get(k, 0), s["scenes"]["count"]) for s in stores]) for k in _keys(stores, key)]
        out.append(_table(title, labels, rows))
    depth = max((len(s["logs"]["top"]) for s in stores), default=0)
    out.append(_table("largest logs (scenarios)", labels, [
        (str(i + 1), [f"{s['logs']['top'][i]['log_id']}: {s['logs']['top'][i]['scenes']:,}"
                      if i < len(s["logs"]["top"]) else "" for s in stores])
        for i in range(depth)
    ]))
    for key, title in (("per_type", "agents per type"), ("per_category", "agents per category")):
        rows = [(k, [_pct(s["agents"][key].get(k, 0), s["agents"]["count"]) for s in stores])
                for k in _keys(stores, "agents", key)]
        out.append(_table(title, labels, rows))
    rows = []
    for t in _keys(stores, "tracks"):
        for metric, name in (("duration_s", "observed s"), ("path_length_m", "path m"),
                             ("mean_speed_mps", "mean speed m/s"), ("max_speed_mps", "max speed m/s")):
            cells = []
            for s in stores:
                tr = s["tracks"].get(t)
                cells.append(" / ".join(_num(tr[metric][p], 1) for p in ("p5", "p50", "p95")) if tr else "-")
            rows.append((f"{t} {name}", cells))
    out.append(_table("tracks per type (p5 / p50 / p95)", labels, rows))
    rows = [(k, [_pct(s["lanes"]["per_type"].get(k, 0), s["lanes"]["count"]) for s in stores])
            for k in _keys(stores, "lanes", "per_type")]
    rows.append(("in intersections", [
        f"{100 * s['lanes']['intersection_fraction']:.1f}%" if s["lanes"]["intersection_fraction"] is not None
        else "-" for s in stores
    ]))
    out.append(_table("lanes per type (stored rows; a shared map counts once)", labels, rows))
    th = stores[0]["focal_motion"]["thresholds"] if stores else {}
    out.append(_table("focal motion", labels, [
        (k, [_pct(s["focal_motion"][k], s["focal_motion"]["scenes_with_focal"]) for s in stores])
        for k in ("stationary", "straight", "turning")
    ], caption=(
        f"first to last valid focal state: stationary if displaced < {th.get('stationary_displacement_m')} m, "
        f"else turning if |heading change| >= {th.get('turning_heading_change_deg')} deg"
    )))
    out.append(_table("map coverage", labels, [
        ("scenes with a map", [_pct(s["map"]["scenes_with_map"], s["scenes"]["count"]) for s in stores]),
        ("distinct maps", [_num(s["map"]["distinct_maps"]) for s in stores]),
        ("lanes per scene mean / p50 / p95 / max", [
            " / ".join(_num(s["map"]["lanes_per_scene"][k]) for k in ("mean", "p50", "p95", "max")) for s in stores
        ]),
        ("lane rows / lane points", [f"{s['lanes']['count']:,} / {s['map']['lane_points']:,}" for s in stores]),
        ("polygons", [_num(s["map"]["polygons"]) for s in stores]),
    ]))
    return out


def register(app: typer.Typer) -> None:
    @app.command("stats")
    def stats(
        stores: list[str] = typer.Argument(..., help="One or more store paths or registered names."),
        as_json: bool = typer.Option(False, "--json", help="Print the stable JSON document (docs/stats.md)."),
    ) -> None:
        """Summarise one or more stores: scenes, splits, cities, logs, agents per type and category,
        track length and speed percentiles, lanes, focal motion and map coverage; several stores are
        shown side by side (e.g. your fleet data next to AV2 before fine-tuning).

        Example: emp stats av2-train fleet-train --json > stats.json
        """
        from emp_data.stats import stats_document
        from emp_data.store import open_store

        opened = [open_store(s) for s in stores]
        doc = stats_document(opened, labels=list(stores))
        if as_json:
            typer.echo(json.dumps(doc, indent=2, sort_keys=False))
            return
        for table in render(doc):
            console.print(table)
