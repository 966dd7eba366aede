"""`emp simulate`: a simulated fleet log (Eclipse SUMO) in exactly the format `emp import logs` takes."""

from __future__ import annotations

import time
from pathlib import Path

import typer
from rich.markup import escape
from rich.table import Table

from emp_cli.console import console, err_console, progress, rate_text
from emp_data.errors import ConfigError

HELP = (
    "Simulate a fleet log with Eclipse SUMO: cars, vans, trucks, buses, motorbikes, cyclists and "
    "pedestrians with SUMO's driver models on a generated or real road network, recorded as floating "
    "car data at --hz.\n\n"
    "Writes DIR/tracks.parquet, DIR/lanes.geojson, DIR/mapping.toml and DIR/meta.json: exactly what "
    "`emp import logs` takes. The same --seed gives byte-identical files; other seeds (and the networks "
    "they generate) give other roads. Real city networks that SUMO ships: emp simulate --list-networks\n\n"
    "By default the tracks carry perception errors calibrated on real AV2 tracks (position and heading "
    "noise, dropped frames, id switches, late appearance; --noise) and lanes longer than 30 m are cut "
    "into pieces (--max-lane-length).\n\n"
    "Example:\n\n"
    "    emp simulate --out sim/grid3 --network grid --minutes 5 --seed 3\n\n"
    "    emp simulate --out sim/clean --network grid --noise off --max-lane-length off\n\n"
    "    emp import logs --tracks sim/grid3/tracks.parquet --mapping sim/grid3/mapping.toml "
    "--map sim/grid3/lanes.geojson --out stores/grid3"
)


def _require_sumo() -> object:
    """find_sumo(), printing its error without rich markup: the extra's name `[sim]` is a markup tag."""
    from emp_sim.env import find_sumo

    try:
        return find_sumo()
    except ConfigError as err:
        err_console.print(f"[bold red]error:[/] {escape(str(err))}", highlight=False, soft_wrap=True)
        raise SystemExit(err.exit_code) from None


def register(app: typer.Typer) -> None:
    @app.command("simulate", help=HELP)
    def simulate_command(
        out: Path = typer.Option(None, "--out", "-o", help="Output folder (created).", show_default=False),
        network: str = typer.Option(
            "grid", "--network", "-n",
            help="grid | spider | random (generated from the seed), a shipped network's name "
            "(--list-networks) or a path to a .net.xml(.gz) file.",
        ),
        minutes: float = typer.Option(5.0, "--minutes", "-m", help="Simulated minutes to record."),
        seed: int = typer.Option(0, "--seed", "-s", help="Random seed (network, demand and SUMO)."),
        hz: float = typer.Option(10.0, "--hz", help="Recording rate; SUMO's step is 1/hz."),
        log_minutes: float = typer.Option(5.0, "--log-minutes", help="Cut the recording into logs of this length."),
        warmup: float = typer.Option(60.0, "--warmup", help="Unrecorded seconds that fill the empty network first."),
        density: float = typer.Option(1.0, "--density", help="Traffic demand factor (1 = moderate city traffic)."),
        noise: str = typer.Option(
            "default", "--noise",
            help="Perception errors in the tracks, calibrated on real AV2 tracks (docs/simulate.md): default, "
            "off (SUMO's exact tracks), or default changed by key=value pairs, e.g. "
            "'position_m=0.3,drop_share=0.05'. Seeded by --seed.",
        ),
        max_lane_length: str = typer.Option(
            "30", "--max-lane-length",
            help="Cut lanes longer than this (m) into chained pieces in lanes.geojson (AV2's lane scale, "
            "docs/transforms.md); 'off' keeps SUMO's lanes.",
        ),
        fcd_piece_rows: int = typer.Option(
            2_000_000, "--fcd-piece-rows",
            help="SUMO's output is turned into tracks this many rows at a time (whole objects), then one "
            "--log-minutes log at a time: memory grows with these, not with --minutes. The tracks do not "
            "depend on it.",
        ),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace a simulation already in --out."),
        list_networks: bool = typer.Option(False, "--list-networks", help="List the networks and exit."),
    ) -> None:
        from emp_data.transforms.lanes import parse_max_lane_length
        from emp_sim.networks import GENERATORS, available_networks, check_network_name
        from emp_sim.noise import parse_noise
        from emp_sim.sumo import check_options, simulate

        if list_networks:
            install = _require_sumo()
            table = Table(title=f"networks for emp simulate (SUMO at {install.home})")
            table.add_column("name")
            table.add_column("kind")
            table.add_column("description")
            for name in GENERATORS:
                table.add_row(name, "generated", "netgenerate, layout and size drawn from --seed")
            for shipped, present in available_networks(install):
                table.add_row(shipped.name, "real (OSM)" if present else "missing", shipped.description)
            console.print(table)
            return
        if out is None:
            raise ConfigError("--out DIR is required (the folder the simulated fleet log goes to)")
        # Bad options fail here, in one line, before any progress bar is drawn.
        check_options(minutes, seed, hz, log_minutes, warmup, density)
        if fcd_piece_rows < 1:
            raise ConfigError(f"--fcd-piece-rows must be at least 1, got {fcd_piece_rows}")
        noise_config = parse_noise(noise)
        max_length = parse_max_lane_length(max_lane_length)
        check_network_name(network)
        _require_sumo()

        with progress("sim s") as bar:
            task = bar.add_task("network", total=1, rate="")
            sim_started: list[float] = []

            def report(stage: str, done: float, total: float) -> None:
                if stage == "simulate":
                    if not sim_started:
                        sim_started.append(time.perf_counter())
                    elapsed = time.perf_counter() - sim_started[0]
                    bar.update(task, description="simulate", completed=round(done), total=round(total),
                               rate=rate_text(done, elapsed, "sim s"))
                else:
                    bar.update(task, description=stage, completed=done, total=total)

            result = simulate(out, network, minutes, seed, hz, report, log_minutes=log_minutes,
                              warmup_s=warmup, density=density, overwrite=overwrite, noise=noise_config,
                              max_lane_length=max_length, fcd_piece_rows=fcd_piece_rows)
        console.print(result.summary(), highlight=False, soft_wrap=True)
        _print_noise_and_split(result.meta)


def _print_noise_and_split(meta_path: Path) -> None:
    import json

    meta = json.loads(meta_path.read_text(encoding="utf-8"))
    fcd = meta.get("fcd_rows")
    if fcd:
        console.print(f"SUMO output: {fcd['fcd_rows']:,} rows -> {fcd['kept_rows']:,} recorded, "
                      f"{fcd['before_recording']:,} in the warm-up and {fcd['after_recording']:,} after the end "
                      "left out", highlight=False)
    split = meta["lanes"].get("split")
    if split:
        console.print(f"lane splitting at {split['max_lane_length']:g} m: {split['lanes_in']:,} lanes -> "
                      f"{split['pieces_out']:,} pieces ({split['lanes_split']:,} split)", highlight=False)
    noise = meta.get("noise")
    if noise:
        console.print(
            f"perception noise: {noise['tracks_in']:,} tracks -> {noise['tracks_out']:,} "
            f"({noise['id_switches']:,} id switches, {noise['late_tracks']:,} appear late, {noise['occlusions']:,} "
            f"occlusions), {noise['rows_in'] - noise['rows_out']:,} of {noise['rows_in']:,} rows missing "
            f"({noise['dropped_frames']:,} dropped frames)", highlight=False)
