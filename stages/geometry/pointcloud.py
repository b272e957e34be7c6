"""Per-branch 3-D point clouds by pinhole back-projection."""

from __future__ import annotations

import numpy as np

from dagpipe import Config, stage
from stages.types import BranchDepths, Calibration, PointClouds, StereoPair


def back_project(u: np.ndarray, v: np.ndarray, z: np.ndarray, calibration: Calibration) -> np.ndarray:
    """Pinhole back-projection, Eq. (2) of [Lin26]_.

    .. math:: X = \\frac{(u - c_x) Z}{f_x}, \\quad Y = \\frac{(v - c_y) Z}{f_y}

    Returns ``(N, 3)`` float32 points (X, Y, Z) in the units of ``z`` (mm).
    """
    z = np.asarray(z, dtype=np.float64)
    x = (np.asarray(u, dtype=np.float64) - calibration.cx) * z / calibration.fx
    y = (np.asarray(v, dtype=np.float64) - calibration.cy) * z / calibration.fy
    return np.stack([x, y, z], axis=-1).astype(np.float32)


class PointCloudConfig(Config):
    pass


@stage("point_cloud", outputs={"clouds": PointClouds})
def point_cloud(config: PointCloudConfig, branch_depths: BranchDepths, stereo: StereoPair) -> PointClouds:
    """One RGB point cloud per branch (and merged when exported as PLY), in mm."""
    points, colors, owners = [], [], []
    for k, (depth, mask) in enumerate(zip(branch_depths.depths, branch_depths.masks)):
        valid = mask & np.isfinite(depth)
        if not valid.any():
            continue
        box = branch_depths.box(k)
        rows, cols = np.nonzero(valid)
        v, u = rows + box.y0, cols + box.x0
        points.append(back_project(u, v, depth[rows, cols], stereo.calibration))
        colors.append(stereo.left[v, u])
        owners.append(np.full(rows.size, branch_depths.ids[k], dtype=np.int32))
    return PointClouds(
        points=np.concatenate(points) if points else np.zeros((0, 3), np.float32),
        colors=np.concatenate(colors) if colors else np.zeros((0, 3), np.uint8),
        branch=np.concatenate(owners) if owners else np.zeros(0, np.int32),
        ids=branch_depths.ids.astype(np.int32),
    )
