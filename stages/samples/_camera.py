"""The scene's camera: the paper's ZED Mini at a scale of its 1920x1080 ([Lin26]_, "Data Acquisition").

References
----------
.. [Lin26] Y. Lin, B. Xue, M. Zhang, S. Schofield and R. Green, "Progressive
   Per-Branch Depth Optimization for DEFOM-Stereo and SAM3 Joint Analysis in
   UAV Forestry Applications", sections "Introduction" and "Data Acquisition".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = []


# The paper's ZED Mini ([Lin26], "Data Acquisition").
_FULL_WIDTH, _FULL_HEIGHT = 1920, 1080


_FULL_FOCAL_PX = 1120.0


@dataclass(frozen=True)
class _Camera:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def project(self, points: np.ndarray, origin_x: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        z = points[..., 2]
        return (
            self.fx * (points[..., 0] - origin_x) / z + self.cx,
            self.fy * points[..., 1] / z + self.cy,
        )

    def backproject(self, u: float, v: float, z: float) -> np.ndarray:
        return np.array([(u - self.cx) * z / self.fx, (v - self.cy) * z / self.fy, z])


def _camera(scale: float) -> _Camera:
    return _Camera(
        width=round(_FULL_WIDTH * scale),
        height=round(_FULL_HEIGHT * scale),
        fx=_FULL_FOCAL_PX * scale,
        fy=_FULL_FOCAL_PX * scale,
        cx=_FULL_WIDTH / 2 * scale,
        cy=_FULL_HEIGHT / 2 * scale,
    )
