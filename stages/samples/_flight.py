"""An approach flight through the synthetic scene: camera poses toward a target branch, and the scene seen from each.

The UAV flies from ``start_mm`` to ``end_mm`` (distance from the camera
centre to a point on the target branch's axis) at a constant speed, looking
at that point, sampled at the camera's frame rate. On top of that line it
jitters as a small multirotor holding position does: each of the six
degrees of freedom (three translations in the camera's axes, three small
rotations) is a sum of three sinusoids of 0.3-2.5 Hz with random phases,
scaled to the given RMS, so that consecutive frames move smoothly and the
motion between two frames is small but not a pure translation.

Coordinates: the *world* is the unmoved left camera's frame of the scene
(mm, X right, Y down, Z ahead); a pose is ``(rotation, centre)`` with
``rotation`` turning camera coordinates into world ones and ``centre`` the
camera centre in the world: ``X_world = rotation @ X_camera + centre``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.samples._layout import _Geometry, _Layout
from stages.samples._raycast import Lighting

__all__ = ["ApproachPlan", "Pose", "approach_target", "flight_poses", "seen_from", "frame_count"]

# Primitives reaching nearer than this to the camera plane are left out: the renderer's image bounds
# assume every primitive in front of the camera (see `_raycast._rectangles`).
_NEAR_MM = 60.0


@dataclass(frozen=True)
class Pose:
    """Where the left camera is at time ``time_s``: ``X_world = rotation @ X_camera + centre`` (mm)."""

    time_s: float
    rotation: np.ndarray
    centre: np.ndarray


@dataclass(frozen=True)
class ApproachPlan:
    start_mm: float = 3000.0
    end_mm: float = 800.0
    speed_mm_s: float = 500.0
    rate_hz: float = 10.0
    jitter_mm: float = 15.0
    jitter_deg: float = 1.0
    target: int | None = None
    seed: int = 0


def frame_count(plan: ApproachPlan) -> int:
    """Frames from the start to the end distance, both ends included when the rate lands on them."""
    return int(np.floor((plan.start_mm - plan.end_mm) / plan.speed_mm_s * plan.rate_hz + 1e-9)) + 1


def approach_target(layout: _Layout, target: int | None = None) -> tuple[int, np.ndarray]:
    """The target branch and the point of its axis the flight heads for.

    By default the branch that is not thin (the layout's ``thin`` flag) whose
    middle joint is nearest to the unmoved camera: nothing of the tree stands
    between it and a camera that approaches it. The point is that middle joint.
    """
    if target is None:
        thick = [k for k, (_, _, thin) in enumerate(layout.tubes) if not thin] or list(range(len(layout.tubes)))
        target = min(thick, key=lambda k: layout.tubes[k][0][len(layout.tubes[k][0]) // 2, 2])
    if not 0 <= target < len(layout.tubes):
        raise ValueError(f"target must be a branch of the scene, 0 to {len(layout.tubes) - 1}, got {target}")
    points = layout.tubes[target][0]
    return target, points[len(points) // 2].astype(np.float64)


def _rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    """Rotation by small angles (radians) about X, then Y, then Z."""
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return z @ y @ x


def _jitter(rng: np.random.Generator, times: np.ndarray, rms: float) -> np.ndarray:
    """(len(times), 3) smooth zero-mean wobble with the given RMS per axis."""
    freq = rng.uniform(0.3, 2.5, (3, 3))
    phase = rng.uniform(0.0, 2 * np.pi, (3, 3))
    waves = np.sin(2 * np.pi * freq[None] * times[:, None, None] + phase[None]).sum(axis=2)
    # a sum of three unit sinusoids has RMS sqrt(3/2)
    return waves * (rms / np.sqrt(1.5))


def flight_poses(layout: _Layout, plan: ApproachPlan) -> tuple[int, np.ndarray, list[Pose]]:
    """The target branch, its aim point and one pose per frame of ``plan``."""
    target, aim = approach_target(layout, plan.target)
    view = aim / np.linalg.norm(aim)  # the line from the unmoved camera through the aim point
    x = np.cross([0.0, 1.0, 0.0], view)
    x /= np.linalg.norm(x)
    base = np.column_stack([x, np.cross(view, x), view])
    times = np.arange(frame_count(plan)) / plan.rate_hz
    rng = np.random.default_rng(np.random.SeedSequence([plan.seed, 0xF11]))
    shift = _jitter(rng, times, plan.jitter_mm)
    turn = np.radians(_jitter(rng, times, plan.jitter_deg))
    poses = []
    for i, t in enumerate(times):
        distance = plan.start_mm - plan.speed_mm_s * t
        centre = aim - distance * view + base @ shift[i]
        poses.append(Pose(float(t), base @ _rotation(*turn[i]), centre))
    return target, aim, poses


def seen_from(layout: _Layout, lighting: Lighting, rotation: np.ndarray, centre: np.ndarray) -> tuple[_Geometry, Lighting, list]:
    """The scene's primitives, light and branch axes in the coordinates of a camera at this pose.

    Points map as ``(X - centre) @ rotation`` (that is ``rotation^T (X - centre)``),
    directions as ``d @ rotation`` (:meth:`_Geometry.moved`). Primitives
    with a point nearer than 60 mm to the camera plane are left out (the
    camera never flies that close to a branch it sees; what it would clip
    is beside or behind it).
    """
    rotation = np.asarray(rotation, np.float64)
    moved = layout.geometry.moved(rotation, centre, near_mm=_NEAR_MM)
    light = Lighting((lighting.towards.astype(np.float64) @ rotation).astype(np.float32), lighting.ambient, lighting.diffuse)
    tubes = [((pts - centre) @ rotation, radii, thin) for pts, radii, thin in layout.tubes]
    return moved, light, tubes
