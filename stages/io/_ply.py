"""Point clouds as binary PLY files, the format Open3D, MeshLab and CloudCompare read."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stages._files import write_atomic

__all__ = ["write_ply"]

# What Open3D writes for a coloured cloud: double coordinates, 8-bit colours.
_VERTEX = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])


def write_ply(path: Path, points: np.ndarray, colors: np.ndarray) -> Path:
    """Write ``points`` (N, 3) in mm with ``colors`` (N, 3) uint8 as a binary little-endian PLY.

    The file appears atomically (a temporary name, then a rename), so a
    reader never sees half a cloud. A cloud without points (a branch with
    no valid depth, a normal result) is a valid PLY with no vertex.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    colors = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    vertices = np.empty(points.shape[0], dtype=_VERTEX)
    for k, axis in enumerate("xyz"):
        vertices[axis] = points[:, k]
    for k, channel in enumerate(("red", "green", "blue")):
        vertices[channel] = colors[:, k]
    header = (
        f"ply\nformat binary_little_endian 1.0\ncomment dagpipe\nelement vertex {points.shape[0]}\n"
        + "".join(f"property {'double' if name in 'xyz' else 'uchar'} {name}\n" for name in _VERTEX.names)  # type: ignore[union-attr]  # a structured dtype has names
        + "end_header\n"
    )
    return write_atomic(path, header.encode("ascii") + vertices.tobytes())
