"""Latitude / longitude to a local metric frame (pyproj), shared by a log's tracks and its map.

The default frame is a transverse Mercator centred on the data (scale 1 at the origin), so within a few
kilometres distances are true to millimetres and grid north is within ~0.1 degrees of true north. The
projection is written to the store's attributes, so positions can be mapped back to lat / lon.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from emp_adapters.logs.mapping import ProjectionConfig
from emp_data.errors import ConfigError

WGS84 = "EPSG:4326"


@dataclass(frozen=True)
class Projection:
    crs: str  # target CRS (PROJ string or authority code), metric axes
    origin_lat: float | None = None
    origin_lon: float | None = None

    @staticmethod
    def local(lat: float, lon: float) -> Projection:
        crs = f"+proj=tmerc +lat_0={lat:.7f} +lon_0={lon:.7f} +k=1 +x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs"
        return Projection(crs, lat, lon)

    @staticmethod
    def from_config(cfg: ProjectionConfig, centre: tuple[float, float] | None, where: str) -> Projection:
        """The projection the mapping asks for; `centre` (lat, lon of the data) when it names none."""
        if cfg.crs is not None:
            from pyproj import CRS
            from pyproj.exceptions import CRSError

            try:
                crs = CRS.from_user_input(cfg.crs)
            except CRSError as err:
                raise ConfigError(f"{where}: [projection] crs {cfg.crs!r} is not a CRS pyproj knows ({err})") from err
            units = {ax.unit_name for ax in crs.axis_info}
            if not crs.is_projected or not units <= {"metre", "meter"}:
                raise ConfigError(f"{where}: [projection] crs {cfg.crs!r} must be a projected CRS in metres")
            return Projection(cfg.crs)
        lat, lon = cfg.origin if cfg.origin is not None else centre
        # a round origin is easier to read back from the attributes and identical across re-runs
        return Projection.local(round(lat, 5), round(lon, 5))

    def to_xy(self, lat: np.ndarray, lon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from pyproj import Transformer  # imported here: workers of metric logs never need it

        forward = Transformer.from_crs(WGS84, self.crs, always_xy=True)
        x, y = forward.transform(np.asarray(lon, np.float64), np.asarray(lat, np.float64))
        return np.asarray(x), np.asarray(y)

    def to_latlon(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from pyproj import Transformer

        lon, lat = Transformer.from_crs(self.crs, WGS84, always_xy=True).transform(x, y)
        return np.asarray(lat), np.asarray(lon)

    def to_attrs(self) -> dict[str, Any]:
        return {
            "source_crs": WGS84,
            "crs": self.crs,
            "origin_lat": self.origin_lat,
            "origin_lon": self.origin_lon,
            "note": "states and lane points are in `crs` metres; heading 0 = grid east",
        }
