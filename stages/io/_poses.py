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


# A camera centre farther than this from the world's origin is not a flight's (a flight spans metres to
# kilometres; 1e308 would overflow every distance computed from it)
_MAX_POSITION_M = 1.0e6


def pose_of(values: list[float], frame: str, *, field: str, file: str | None = None) -> CameraPose:
    """The pose ``[time] tx ty tz qx qy qz qw`` (7 or 8 numbers).

    The quaternion is normalised; one far from unit length (beyond 10 %) is
    refused as numbers in another layout.
    """
    if len(values) not in (7, 8):
        raise InputError(
            f"a pose is 7 numbers 'tx ty tz qx qy qz qw' (or 8, a time stamp first), got {len(values)}", field=field, file=file
        )
    names = (["time"] if len(values) == 8 else []) + ["tx", "ty", "tz", "qx", "qy", "qz", "qw"]
    for name, value in zip(names, values):
        if not math.isfinite(value):
            raise InputError(f"the pose's {name} is {value}: a pose is finite numbers", field=field, file=file)
    time_s = values[0] if len(values) == 8 else None
    tx, ty, tz, qx, qy, qz, qw = values[-7:]
    far = next((n for n, v in zip(("tx", "ty", "tz"), (tx, ty, tz)) if abs(v) > _MAX_POSITION_M), None)
    if far is not None:
        raise InputError(
            f"the pose's {far} is {dict(zip(('tx', 'ty', 'tz'), (tx, ty, tz)))[far]:g} m, more than {_MAX_POSITION_M:g} m "
            "from the world's origin: a pose in metres (TUM's convention), of one flight?",
            field=field,
            file=file,
        )
    norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if not 0.9 <= norm <= 1.1:
        raise InputError(
            f"the quaternion (qx qy qz qw = {qx:g} {qy:g} {qz:g} {qw:g}) has length {norm:.3g}, not 1: are the numbers in "
            "TUM's order 'tx ty tz qx qy qz qw' (metres)?",
            field=field,
            file=file,
        )
    x, y, z, w = qx / norm, qy / norm, qz / norm, qw / norm
    rotation = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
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
    except FileNotFoundError:
        if arriving:  # not written yet: no frame has its pose
            return np.zeros((0, 8))
        raise InputError("the trajectory file is not there", field="trajectory", file=path) from None
    except (OSError, ValueError) as exc:  # ValueError: not text (UnicodeDecodeError)
        raise InputError(
            f"cannot read the trajectory as text: {getattr(exc, 'strerror', None) or exc}", field="trajectory", file=path
        ) from None
    lines = text.splitlines()
    if arriving and lines and not text.endswith("\n"):
        lines.pop()
    for number, line in enumerate(lines, start=1):
        fields = line.split("#", 1)[0].replace(",", " ").split()
        if not fields:
            continue
        try:
            values = [float(v) for v in fields]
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


def _slerp(a: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
    """Unit quaternion a fraction ``w`` of the way from ``a`` to ``b`` along the shorter arc."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    if float(a @ b) < 0:
        b = -b
    angle = math.acos(min(1.0, float(a @ b)))
    if angle < 1e-9:
        return a
    return (math.sin((1 - w) * angle) * a + math.sin(w * angle) * b) / math.sin(angle)


def trajectory_poses(table: np.ndarray, names: list[str], tolerance_s: float, *, path: str, arriving: bool) -> list[list[float]]:
    """Each frame's pose ``[time tx ty tz qx qy qz qw]`` at its name's time stamp.

    The pose is interpolated between the trajectory's poses around that
    time (position linearly, rotation by slerp) when they are at most
    ``2 tolerance_s`` apart, or is the nearest within ``tolerance_s`` at
    the ends; the time is the frame's own. While frames are ``arriving``, a
    frame after the trajectory's last pose ends the list (its pose is not
    final until a later one is written); otherwise a frame without a pose
    is an error.
    """
    poses = []
    times = table[:, 0]
    for name in names:
        try:
            time_s = float(name)
        except ValueError:
            raise InputError(
                f"frame '{name}': a trajectory finds each frame's pose by its time stamp, so frames must be named by it "
                "(1305031102.175304_left.png); give per-frame pose files instead ('pose' with {frame})",
                field="trajectory",
                file=path,
            ) from None
        if arriving and (not len(times) or time_s > times[-1]):
            break
        after = int(np.searchsorted(times, time_s))
        if 0 < after < len(times) and times[after] - times[after - 1] <= 2 * tolerance_s:
            w = (time_s - times[after - 1]) / (times[after] - times[after - 1])
            row = table[after - 1]
            nxt = table[after]
            position = (1 - w) * row[1:4] + w * nxt[1:4]
            quaternion = _slerp(row[4:8], nxt[4:8], w)
            poses.append([time_s, *(float(v) for v in position), *(float(v) for v in quaternion)])
            continue
        nearest = min((i for i in (after - 1, after) if 0 <= i < len(times)), key=lambda i: abs(times[i] - time_s), default=None)
        if nearest is None or abs(times[nearest] - time_s) > tolerance_s:
            raise InputError(
                f"frame '{name}' has no pose within {tolerance_s:g} s in the trajectory"
                + (f" (the nearest is at {times[nearest]:.6f} s)" if nearest is not None else " (it is empty)"),
                field="trajectory",
                file=path,
            )
        poses.append([time_s, *(float(v) for v in table[nearest, 1:])])
    return poses
