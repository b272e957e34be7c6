"""Writing point clouds as PLY files with Open3D (imported only when writing)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dagpipe.errors import DagpipeError


_EMPTY_PLY = (
    "ply\nformat binary_little_endian 1.0\ncomment no points\nelement vertex 0\n"
    "property double x\nproperty double y\nproperty double z\n"
    "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
).encode("ascii")


def write_ply(path: Path, points: np.ndarray, colors: np.ndarray) -> Path:
    """Write ``points`` (N, 3) in mm with ``colors`` (N, 3) uint8 as binary PLY.

    The file appears atomically: Open3D writes a temporary name that is then
    renamed, so a reader never sees half a cloud. A cloud without points (a
    branch with no valid depth, a normal result) is a valid PLY with the
    same properties and no vertex, written here since Open3D refuses it.
    """
    if not len(points):
        from ._files import write_atomic

        return write_atomic(path, _EMPTY_PLY)
    try:
        import open3d as o3d
    except ImportError as exc:
        raise DagpipeError(
            f"writing {path.name} needs Open3D: pip install 'dagpipe[pointcloud]' "
            f"(on Debian also apt-get install libusb-1.0-0) ({exc})"
        ) from None
    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    cloud.colors = o3d.utility.Vector3dVector(np.asarray(colors, dtype=np.float64).reshape(-1, 3) / 255.0)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.partial.ply")
    if not o3d.io.write_point_cloud(str(tmp), cloud, write_ascii=False, print_progress=False):
        tmp.unlink(missing_ok=True)
        raise OSError(f"Open3D could not write {path}")
    os.replace(tmp, path)
    return path
