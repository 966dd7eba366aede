"""`emp split-lanes`: cut a store's long lanes into chained pieces of at most --max-length metres."""

from __future__ import annotations

import typer

from emp_cli.commands.window import NAME_HELP, run_shaping, summary_table
from emp_cli.console import console


def register(app: typer.Typer) -> None:
    @app.command("split-lanes")
    def split_lanes(
        src: str = typer.Argument(..., help="Source store path or registered name (lanes as imported)."),
        out: str = typer.Option(..., "--out", "-o", help="Output store path."),
        max_length: str = typer.Option(
            "30", "--max-length",
            help="Longest piece (m); 30 is AV2's lane scale (docs/transforms.md, 'Lane splitting').",
        ),
        name: str = typer.Option(None, help=NAME_HELP),
        overwrite: bool = typer.Option(False, help="Replace an existing output store."),
    ) -> None:
        """Split every lane longer than --max-length into equal pieces of at most that length.

        Pieces keep their lane's attributes and are named <lane id>#<j>; successors and predecessors are
        chained through them and neighbours map onto the overlapping pieces. Run it before `emp window`
        and `emp filter` on a store imported with --max-lane-length off (emp import logs splits by
        default; AV2 and AV1 maps come in short segments already). Prints lanes in, pieces out and lanes
        split; scenes that shared a map still share it.

        Example: emp split-lanes stores/fleet --out stores/fleet-split --max-length 30
        """
        from emp_data.errors import ConfigError
        from emp_data.transforms.lanes import LaneSplitReport, parse_max_lane_length, split_scenes

        length = parse_max_lane_length(max_length, "--max-length")
        if length is None:
            raise ConfigError("--max-length: give a length in metres (there is nothing to do with 'off')")
        report = LaneSplitReport()

        def transform(scenes):
            return split_scenes(scenes, length, report)

        run_shaping(src, out, command="split-lanes", config={"max_lane_length": length}, transform=transform,
                    attrs={}, name=name, overwrite=overwrite, unit="scenes")
        console.print(summary_table("split-lanes", [
            ("maps", report.maps), ("lanes in", report.lanes_in), ("lanes split", report.lanes_split),
            ("pieces out", report.pieces_out), ("longest lane in (m)", f"{report.longest_in_m:.1f}"),
            ("longest piece out (m)", f"{report.longest_out_m:.1f}"),
        ]))
