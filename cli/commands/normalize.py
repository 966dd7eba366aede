"""`emp normalize`: put every scenario in its focal agent's frame, keeping the inverse transform."""

from __future__ import annotations

import typer

from emp_cli.commands.window import NAME_HELP, RESUME_HELP, SCHEDULER_HELP, UNIT_WORKERS_HELP, run_shaping
from emp_cli.console import console
from emp_data.errors import ConfigError


def register(app: typer.Typer) -> None:
    @app.command("normalize")
    def normalize(
        src: str = typer.Argument(..., help="Source store (windowed: every scene has a focal agent)."),
        out: str = typer.Option(..., "--out", "-o", help="Output store path."),
        frame: str = typer.Option("focal", help="Target frame; 'focal' is the only one."),
        name: str = typer.Option(None, help=NAME_HELP),
        overwrite: bool = typer.Option(False, help="Replace an existing output store."),
        resume: bool = typer.Option(False, help=RESUME_HELP),
        scheduler: str = typer.Option(None, "--scheduler", envvar="EMP_SCHEDULER", help=SCHEDULER_HELP),
        workers: int = typer.Option(1, help=UNIT_WORKERS_HELP),
        precision: str = typer.Option(
            "exact", help="'exact' keeps every float as computed; 'float32' rounds positions, velocities and "
            "headings to the nearest float32 (the published .pt's precision; ~0.7x the bytes); 'mm' rounds "
            "positions to 1/1024 m, velocities to 1/128 m/s, headings to 1/4096 rad, z to 1/128 m and "
            "compresses with zstd: about a third of the bytes, for training stores (docs/transforms.md).",
        ),
    ) -> None:
        """Rotate and translate every scene into the focal agent's frame at the current step.

        The origin is the focal agent's position, +x its heading; headings are wrapped, velocities
        and lane points rotated. Each scene keeps origin_x / origin_y / origin_heading, the frame's
        pose in the global frame, so predictions map back exactly. A store already in the focal frame
        is left alone (nothing is written).

        Example: emp normalize fleet-filtered --out fleet-normalized --name fleet-train

        Example (compact training store): emp normalize fleet-filtered --out fleet-mm --precision mm

        Example (the published .pt's precision): emp normalize fleet-filtered --out fleet-f32 --precision float32

        Example (a Dask cluster): emp normalize s3://fleet/filtered.zarr --out s3://fleet/train.zarr
        --scheduler tcp://head:8786
        """
        from emp_data.store import open_store
        from emp_data.transforms.normalize import normalize_scene
        from emp_data.transforms.quantize import COMPRESSION, precision_grid, quantize_scene
        from emp_data.transforms.units import scene_planner

        if frame != "focal":
            raise ConfigError(f"--frame {frame!r}: only 'focal' is supported")
        try:
            precision_grid(precision)
        except ConfigError as err:
            raise ConfigError(f"--precision: {err}") from None
        store = open_store(src)
        have = store.attrs.get("precision", "exact")
        if store.attrs.get("frame") == "focal" and (precision == have or precision == "exact"):
            # (an exact copy of a rounded store cannot restore the bits; a rounded copy of an exact
            # normalized store can be made, and is: normalize_scene leaves focal-frame scenes unchanged)
            console.print(
                f"{store.path} is already in the focal frame (attrs frame = 'focal', precision {have}): "
                f"nothing to do, nothing written", highlight=False,
            )
            return

        def transform(scenes):
            for scene in scenes:
                yield quantize_scene(normalize_scene(scene), precision)

        config: dict = {"frame": frame}
        attrs: dict = {"frame": "focal"}
        if precision != "exact":  # (exact stores stay byte-identical to those written before the option)
            config["precision"] = precision
            attrs.update(precision=precision, compression=COMPRESSION[precision])
        run_shaping(
            src, out, command="normalize", config=config, transform=transform,
            attrs=attrs, name=name, overwrite=overwrite, resume=resume, scheduler=scheduler,
            units=scene_planner(precision), workers=workers,
        )
