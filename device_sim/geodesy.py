"""The simulator's own geodesy: where its GPS receiver is in WGS84, and how its board sits in ENU.

The bridge has its conversions in bridge/gps/frames.py; the simulator keeps its own (it imports
`protocol` only, and its truth should not share code with what it tests). Both follow one
convention: ENU at the origin; the board's x axis `heading_deg` clockwise from north, levelled by
the rest's gravity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymap3d


@dataclass(frozen=True, slots=True)
class Origin:
    lat_deg: float
    lon_deg: float
    height_m: float

    def to_geodetic(self, enu: np.ndarray) -> tuple[float, float, float]:
        """ENU metres -> (lat deg, lon deg in -180..180, ellipsoidal height m)."""
        lat, lon, h = pymap3d.enu2geodetic(float(enu[0]), float(enu[1]), float(enu[2]),
                                           self.lat_deg, self.lon_deg, self.height_m)  # fmt: skip
        return float(lat), (float(lon) + 180.0) % 360.0 - 180.0, float(h)

    def to_enu(self, lat_deg: float, lon_deg: float, height_m: float) -> np.ndarray:
        e, n, u = pymap3d.geodetic2enu(lat_deg, lon_deg, height_m, self.lat_deg, self.lon_deg, self.height_m)
        return np.array([float(e), float(n), float(u)])


def board_to_enu(gravity_board: np.ndarray, heading_deg: float) -> np.ndarray:
    """R with enu = R @ board: up is the rest's specific force, north-east from the heading."""
    up = np.asarray(gravity_board, float) / float(np.linalg.norm(gravity_board))
    x_level = np.array([1.0, 0.0, 0.0]) - up[0] * up
    x_level /= np.linalg.norm(x_level)
    board = np.vstack([x_level, np.cross(up, x_level), up])  # rows: levelled x, y, up in board axes
    psi = math.radians(heading_deg)
    enu = np.array([[math.sin(psi), -math.cos(psi), 0.0], [math.cos(psi), math.sin(psi), 0.0], [0.0, 0.0, 1.0]])
    out: np.ndarray = enu @ board
    return out
