"""Camera poses from files: one pose per frame, or a trajectory of time-stamped poses (TUM's format [Stu12]_).

A pose is ``[time] tx ty tz qx qy qz qw``: the camera centre in the world
(metres) and the world-from-camera rotation as a Hamilton quaternion, the
scalar last, as TUM RGB-D's ground-truth trajectories write them; the
pipeline takes millimetres.

References
----------
.. [Stu12] J. Sturm, N. Engelhard, F. Endres, W. Burgard and D. Cremers, "A
   Benchmark for the Evaluation of RGB-D SLAM Systems", IROS 2012 (the
   file formats: https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from dagpipe.errors import InputError
from stages.types import CameraPose

__all__ = ["pose_of", "read_pose", "read_trajectory", "trajectory_poses"]


def pose_of(values: list[float], frame: str, *, field: str, file: str | None = None) -> CameraPose:
    """The pose ``[time] tx ty tz qx qy qz qw`` (7 or 8 numbers).

    The quaternion is normalised; one far from unit length (beyond 10 %) is
    refused as numbers in another layout.
    """
    if len(values) not in (7, 8) or not all(math.isfinite(v) for v in values):
        raise InputError(f"a pose is 7 numbers 'tx ty tz qx qy qz qw' (or 8, a time stamp first), got {len(values)}", field=field, file=file)
    time_s = values[0] if len(values) == 8 else None
    tx, ty, tz, qx, qy, qz, qw = values[-7:]
    norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if not 0.9 <= norm <= 1.1:
        raise InputError(
            f"the quaternion (qx qy qz qw = {qx:g} {qy:g} {qz:g} {qw:g}) has length {norm:.3g}, not 1: are the numbers in "
            "TUM's order 'tx ty tz qx qy qz qw' (metres)?", field=field, file=file,
        )
    x, y, z, w = qx / norm, qy / norm, qz / norm, qw / norm
    rotation = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    return CameraPose(time_s, rotation, np.array([tx, ty, tz]) * 1000.0, frame=frame)


def read_pose(path: str, frame: str) -> CameraPose:
    """One frame's pose file (its numbers, whitespace- or comma-separated)."""
    try:
        values = [float(v) for v in Path(path).read_text().replace(",", " ").split()]
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read a pose ('[time] tx ty tz qx qy qz qw' numbers): {exc}", field="pose", file=path) from None
    return pose_of(values, frame, field="pose", file=path)


def read_trajectory(path: str, *, arriving: bool = False) -> np.ndarray:
    """A TUM trajectory, ``(N, 8)`` rows ``time tx ty tz qx qy qz qw`` in time order (``#`` starts a comment).

    While frames are ``arriving``, a last line without its newline is being
    written: it is left for the next read.
    """
    rows = []
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise InputError(f"cannot read the trajectory: {exc.strerror or exc}", field="trajectory", file=path) from None
    lines = text.splitlines()
    if arriving and lines and not text.endswith("\n"):
        lines.pop()
    for number, line in enumerate(lines, start=1):
        text = line.split("#", 1)[0].replace(",", " ").split()
        if not text:
            continue
        try:
            values = [float(v) for v in text]
        except ValueError:
            values = []
        if len(values) != 8:
            raise InputError(f"line {number}: expected 'time tx ty tz qx qy qz qw', got {line.strip()!r}", field="trajectory", file=path)
        pose_of(values, "", field="trajectory", file=f"{path}, line {number}")  # refused here, not in a frame later
        rows.append(values)
    table = np.array(rows, dtype=np.float64).reshape(-1, 8)
    if np.any(np.diff(table[:, 0]) <= 0):
        raise InputError("the time stamps must increase from line to line", field="trajectory", file=path)
    return table


def trajectory_poses(table: np.ndarray, names: list[str], tolerance_s: float, *, path: str, arriving: bool) -> list[list[float]]:
    """Each frame's pose row, found by the frame's name as its time stamp (the nearest within ``tolerance_s``).

    While frames are ``arriving``, a frame later than the trajectory's last
    pose ends the list (its pose is not written yet); otherwise a frame
    without a pose is an error.
    """
    poses = []
    for name in names:
        try:
            time_s = float(name)
        except ValueError:
            raise InputError(
                f"frame '{name}': a trajectory finds each frame's pose by its time stamp, so frames must be named by it "
                "(1305031102.175304_left.png); give per-frame pose files instead ('pose' with {frame})",
                field="trajectory", file=path,
            ) from None
        nearest = int(np.argmin(np.abs(table[:, 0] - time_s))) if len(table) else -1
        if nearest < 0 or abs(table[nearest, 0] - time_s) > tolerance_s:
            if arriving and (nearest < 0 or time_s > table[-1, 0]):
                break
            raise InputError(
                f"frame '{name}' has no pose within {tolerance_s:g} s in the trajectory"
                + (f" (the nearest is at {table[nearest, 0]:.6f} s)" if nearest >= 0 else " (it is empty)"),
                field="trajectory", file=path,
            )
        poses.append([float(v) for v in table[nearest]])
    return poses
