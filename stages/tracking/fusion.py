"""Temporal fusion of each track's distance, diameter and axis over the frames of a flight."""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
from pydantic import Field

from dagpipe import Config, stage
from dagpipe.errors import InputError
from stages.tracking._kalman import constant_velocity, smooth_oldest, update
from stages.types import BranchGeometry, BranchTracks, CameraPose, FusedTrack, StereoPair, TrackFusion

log = logging.getLogger(__name__)


class TrackFusionConfig(Config):
    disparity_sigma_px: float = Field(
        0.15, ge=0, description="disparity error that does not average out over a branch (px): sigma_Z = Z^2 sigma_d / (f B)"
    )
    width_sigma_px: float = Field(1.0, ge=0, description="error of a branch's image width (px): sigma_D = Z sigma_w / f")
    acceleration_mm_s2: float = Field(800.0, gt=0, description="without poses: the approach's white acceleration (std)")
    motion_sigma_mm: float = Field(
        8.0, gt=0, description="with poses: the change of a branch's measured distance per frame the camera motion does not explain"
    )
    diameter_drift_mm: float = Field(0.3, ge=0, description="per-frame random walk of a diameter (std)")
    axis_drift_deg: float = Field(1.0, ge=0, description="per-frame random walk of an axis direction (std)")
    axis_point_drift_mm: float = Field(
        3.0, ge=0, description="per-frame random walk of a point of the axis in the world (std): with the direction, the axis line"
    )
    gate: float = Field(3.0, gt=0, description="a measurement whose innovation exceeds this many sigma is rejected")
    smoother_lag: int = Field(
        0,
        ge=0,
        le=30,
        description="frames of fixed-lag smoothing: each frame also gives the distances of the frame this many before, "
        "smoothed with the measurements since (0: off; the fused values stay the filter's)",
    )
    max_rejections: int = Field(3, ge=1, description="after this many rejections in a row the filter restarts from the measurement")
    frame_interval_s: float = Field(0.1, gt=0, description="time between frames when they have no time stamps (no poses)")
    target_track: int | None = Field(
        None, ge=1, description="the target's track; None: the track whose axis passes nearest the image centre, kept while it lives"
    )
    start_speed_mm_s: float = Field(2000.0, gt=0, description="prior std of a new track's closing speed (no poses)")
    max_speed_mm_s: float = Field(
        50000.0,
        gt=0,
        description="a camera faster than this between frames: refused at the first motion (poses in another unit or "
        "convention), later a warning and the filters start again (a relocalisation)",
    )


def _clock(config: TrackFusionConfig, pose: CameraPose | None, previous: TrackFusion | None) -> tuple[float, float]:
    """This frame's time and the time since the frame before: the poses' time stamps, which must increase, or
    ``frame_interval_s`` a frame when there are none (poses without time stamps too)."""
    stamped = pose is not None and pose.time_s is not None
    if previous is not None and stamped != previous.stamped:
        raise InputError(
            "the frames' poses must all have a time stamp or none: the frame before had "
            + ("one" if previous.stamped else "none")
            + " and this one "
            + ("has one" if stamped else "has none"),
            field="pose",
        )
    if not stamped:
        if previous is None and "frame_interval_s" not in config.model_fields_set:
            log.warning(
                "the frames have no time stamps: closing speed and time to contact assume frame_interval_s = %g s; "
                "set it to the camera's frame interval (or give poses with time stamps)",
                config.frame_interval_s,
            )
        time_s = 0.0 if previous is None else (previous.time_s or 0.0) + config.frame_interval_s
        return time_s, config.frame_interval_s
    assert pose is not None and pose.time_s is not None
    if previous is None:
        return pose.time_s, config.frame_interval_s
    dt = pose.time_s - (previous.time_s or 0.0)
    if not dt > 0:
        raise InputError(
            f"the pose's time stamp {pose.time_s:.6f} s is not after the frame before's ({previous.time_s:.6f} s): "
            "the frames of a flight must come in the order they were taken, each with its own time",
            field="pose",
        )
    return pose.time_s, dt


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


@stage("track_fusion", outputs={"fusion": TrackFusion})
def track_fusion(
    config: TrackFusionConfig,
    tracks: BranchTracks,
    geometry: BranchGeometry,
    stereo: StereoPair,
    pose: CameraPose | None = None,
    previous: TrackFusion | None = None,
) -> TrackFusion:
    """Per track, Kalman-filter the distance, diameter and axis over the frames (wire ``previous`` to this node's output).

    Distances (to the surface, ``distance_mm``, and to the axis,
    ``axis_distance_mm``, each its own filter): state ``[d, v]`` (mm,
    mm/s). With ``pose``, the prediction
    moves ``d`` by what the camera's own motion changes it, ``|P - c_k| -
    |P - c_{k-1}|`` for the branch's reference point ``P`` (the fused
    distance along the direction of its axis mid-point, in the world), with
    variance ``motion_sigma_mm^2``; without, a constant-velocity model with
    white acceleration ``acceleration_mm_s2``. Diameter and axis direction
    (world frame) are constants with a small random walk, and so is a
    point of the axis (its mid-point, world frame; ``fused_axis_point_mm``
    in this frame's camera), which with the direction is the fused axis
    line a cut point is judged against. Each measurement
    enters with its variance: the geometry's standard error squared plus the
    stereo error that does not average over a branch's pixels,
    ``(Z^2 sigma_d / (f B))^2`` for the distance and ``(Z sigma_w / f)^2 +
    (D sigma_Z / Z)^2`` for the diameter. An innovation beyond ``gate``
    sigma is rejected (a mismatched mask, a partial view);
    ``max_rejections`` in a row restart the filter at the measurement. A
    track unseen this frame carries its prediction. With ``smoother_lag``
    L > 0 each track also gives ``smoothed_distance_mm`` and
    ``smoothed_axis_distance_mm`` of the frame L before this one, a
    Rauch-Tung-Striebel pass over the last L + 1 frames
    (:func:`stages.tracking._kalman.smooth_oldest`): an estimate of where
    the branch was, L frames late, that uses the measurements after it too;
    the fused values stay the filter's. Time to contact is the target's
    fused distance over its closing speed, when it closes.
    """
    calib = stereo.calibration
    if tracks.posed != (pose is not None):
        raise InputError(
            "the tracks were made "
            + ("with" if tracks.posed else "without")
            + " camera poses and this node gets "
            + ("none" if pose is None else "one")
            + ": wire the same pose (or none) into branch_tracks and track_fusion",
            field="pose",
        )
    time_s, dt = _clock(config, pose, previous)
    rotation = pose.rotation if pose is not None else np.eye(3)
    centre = pose.centre if pose is not None else np.zeros(3)
    before_centre = np.asarray(previous.centre) if previous is not None else centre
    restart = False
    if previous is not None and pose is not None:
        speed = float(np.linalg.norm(centre - before_centre)) / dt
        if speed > config.max_speed_mm_s:
            jump = (
                f"the camera moved {np.linalg.norm(centre - before_centre) / 1000:.3g} m in {dt:.3g} s since the frame before "
                f"({speed / 1000:.3g} m/s, more than max_speed_mm_s = {config.max_speed_mm_s / 1000:g} m/s)"
            )
            if tracks.frame_index == 1:  # the flight's first motion: poses in another unit or convention
                raise InputError(
                    f"{jump}: are the poses in metres, world-from-camera (TUM's convention), and the frames in order?", field="pose"
                )
            log.warning("%s: a jump of the poses (a relocalisation?); the filters start again from this frame's measurements", jump)
            restart = True
    by_track = {int(t): int(b) for b, t in zip(tracks.branch_ids, tracks.track_ids) if t >= 0}
    fused: list[FusedTrack] = []
    for track in tracks.tracks:
        old = previous.track(track.id) if previous is not None and not restart else None
        branch = by_track.get(track.id) if track.last_frame == tracks.frame_index else None
        record = geometry.record(branch) if branch is not None else None
        fused.append(_fuse(config, track.id, branch, record, old, dt, calib, rotation, centre, before_centre, pose is not None))
    target = _target(config, fused, geometry, calib, previous)
    chosen = next((f for f in fused if f.track == target), None)
    ttc = None
    if chosen is not None and chosen.closing_speed_mm_s > 1.0:
        ttc = chosen.fused_distance_mm / chosen.closing_speed_mm_s
    stamped = pose is not None and pose.time_s is not None
    return TrackFusion(tracks.frame_index, time_s, tuple(fused), target, ttc, [float(v) for v in centre], stamped)


def _distance(
    config: TrackFusionConfig, state: dict[str, Any], key: str, raw: float | None, raw_sigma: float | None, dt: float, change: float | None
) -> tuple[np.ndarray, np.ndarray, bool] | None:
    """Filter one distance of a track (``state[key]``: mean ``[d, v]`` and covariance), this frame's ``raw`` measurement
    in; ``change`` is the camera motion's change of it (None: no poses). Returns the mean, covariance and whether
    the measurement was rejected, or None before the first measurement."""
    held = state.get(key)
    if held is None:
        if raw is None or raw_sigma is None:
            return None
        x = np.array([raw, 0.0])
        p = np.diag([raw_sigma**2, 0.0 if change is not None else config.start_speed_mm_s**2])
        state[key] = {"x": x.tolist(), "P": p.tolist(), "rejections": 0}
        if config.smoother_lag:
            state[key]["window"] = [{"x": x.tolist(), "P": p.tolist(), "x_pred": x.tolist(), "P_pred": p.tolist(), "F": np.eye(2).tolist()}]
        return x, p, False
    x, p = np.asarray(held["x"]), np.asarray(held["P"])
    if change is not None:
        # the camera's motion moves the distance; the velocity is what that motion says, not a state
        f = np.array([[1.0, 0.0], [0.0, 0.0]])
        x = np.array([x[0] + change, change / dt])
        p = np.diag([p[0, 0] + config.motion_sigma_mm**2, 0.0])
    else:
        f = np.array([[1.0, dt], [0.0, 1.0]])
        x, p = constant_velocity(x, p, dt, config.acceleration_mm_s2)
    x_pred, p_pred = x, p
    rejected = False
    rejections = held["rejections"]
    window = list(held.get("window", []))
    if raw is not None and raw_sigma is not None:
        x, p, rejected = update(x, p, raw, raw_sigma**2, config.gate)
        rejections = rejections + 1 if rejected else 0
        if rejections >= config.max_rejections:  # the model lost the branch: start again where it is measured
            x, p, rejected, rejections = np.array([raw, x[1]]), np.diag([raw_sigma**2, p[1, 1]]), False, 0
            window = []  # nothing before the restart belongs to the new start
    state[key] = {"x": x.tolist(), "P": p.tolist(), "rejections": rejections}
    if config.smoother_lag:
        step = {"x": x.tolist(), "P": p.tolist(), "x_pred": x_pred.tolist(), "P_pred": p_pred.tolist(), "F": f.tolist()}
        state[key]["window"] = (window + [step])[-(config.smoother_lag + 1) :]
    return x, p, rejected


def _smoothed(config: TrackFusionConfig, state: dict[str, Any], key: str) -> float | None:
    """The distance ``smoother_lag`` frames ago, smoothed with the measurements since (None until the window is full)."""
    window = (state.get(key) or {}).get("window", [])
    if not config.smoother_lag or len(window) <= config.smoother_lag:
        return None
    return float(smooth_oldest(window)[0][0])


def _fuse(config, track_id, branch, record, old, dt, calib, rotation, centre, before_centre, posed) -> FusedTrack:
    state: dict[str, Any] = dict(old.state) if old is not None else {}
    measured = record is not None and record.distance_mm is not None
    raw_d = raw_d_sigma = raw_axis_d = raw_axis_sigma = raw_diameter = raw_diameter_sigma = raw_axis = None
    if measured:
        raw_d = float(record.distance_mm)
        sigma_z = raw_d**2 * config.disparity_sigma_px / (calib.fx * calib.baseline_mm)
        raw_d_sigma = math.hypot(record.distance_uncertainty_mm or 0.0, sigma_z)
        if record.axis_distance_mm is not None:
            raw_axis_d = float(record.axis_distance_mm)
            raw_axis_sigma = math.hypot(record.axis_distance_uncertainty_mm or 0.0, sigma_z)
        if record.diameter_mm is not None:
            raw_diameter = float(record.diameter_mm)
            raw_diameter_sigma = math.sqrt(
                (record.diameter_uncertainty_mm or 0.0) ** 2
                + (raw_d * config.width_sigma_px / calib.fx) ** 2
                + (raw_diameter * sigma_z / raw_d) ** 2
            )
        if record.axis_direction is not None:
            raw_axis = np.asarray(record.axis_direction, np.float64)
    change = None
    if posed and state.get("ref") is not None:
        ref = np.asarray(state["ref"])
        change = float(np.linalg.norm(ref - centre) - np.linalg.norm(ref - before_centre))
    elif posed:
        change = 0.0
    surface = _distance(config, state, "surface", raw_d, raw_d_sigma, dt, change)
    if surface is None:  # a track whose branch has no distance yet: nothing to filter
        return FusedTrack(
            track_id,
            branch,
            0,
            False,
            None,
            None,
            math.nan,
            math.nan,
            0.0,
            None,
            None,
            None,
            None,
            None,
            None,
            None,
            None,
            None,
            None,
            None,
            {},
        )
    x, p, rejected = surface
    axis_distance = _distance(config, state, "axis_distance", raw_axis_d, raw_axis_sigma, dt, change)
    state["updates"] = state.get("updates", 0) + (measured and not rejected)
    diameter, diameter_var = state.get("diameter", (None, None))
    if diameter is not None:
        diameter_var += config.diameter_drift_mm**2
    if raw_diameter is not None and raw_diameter_sigma is not None:
        if diameter is None:
            diameter, diameter_var = raw_diameter, raw_diameter_sigma**2
        else:
            d, dv, _ = update(np.array([diameter]), np.array([[diameter_var]]), raw_diameter, raw_diameter_sigma**2, config.gate)
            diameter, diameter_var = float(d[0]), float(dv[0, 0])
    axis_world, axis_var = state.get("axis", (None, None))
    if axis_world is not None:
        axis_world, axis_var = np.asarray(axis_world), axis_var + config.axis_drift_deg**2
    if raw_axis is not None:
        seen = _unit(rotation @ raw_axis)
        seen_var = max(record.axis_uncertainty_deg or 0.0, 0.5) ** 2
        if axis_world is None:
            axis_world, axis_var = seen, seen_var
        else:
            seen = seen if float(seen @ axis_world) >= 0 else -seen  # an axis has no sign
            weight = axis_var / (axis_var + seen_var)
            axis_world, axis_var = _unit(axis_world + weight * (seen - axis_world)), axis_var * seen_var / (axis_var + seen_var)
    point_world, point_var = state.get("axis_point", (None, None))
    if point_world is not None:
        point_world, point_var = np.asarray(point_world), point_var + config.axis_point_drift_mm**2
    if measured and record.axis_endpoints_mm is not None:
        middle = np.mean(np.asarray(record.axis_endpoints_mm), axis=0)
        state["ref"] = [float(v) for v in centre + x[0] * (rotation @ _unit(middle))]
        # the axis line's point: its mid-point in the world, each coordinate filtered as a constant (the tree
        # stands still; a shift along the axis as more or less of the branch is seen does not move the line)
        seen, seen_var = centre + rotation @ middle, (raw_axis_sigma or raw_d_sigma or 1.0) ** 2
        if point_world is None:
            point_world, point_var = seen, seen_var
        else:
            weight = point_var / (point_var + seen_var)
            point_world, point_var = point_world + weight * (seen - point_world), point_var * seen_var / (point_var + seen_var)
    state["axis_point"] = (None if point_world is None else [float(v) for v in point_world], point_var)
    state.update(diameter=(diameter, diameter_var), axis=(None if axis_world is None else [float(v) for v in axis_world], axis_var))
    return FusedTrack(
        track=track_id,
        branch=branch,
        updates=int(state["updates"]),
        rejected=rejected,
        raw_distance_mm=raw_d,
        raw_distance_sigma_mm=raw_d_sigma,
        fused_distance_mm=float(x[0]),
        fused_distance_sigma_mm=float(math.sqrt(max(p[0, 0], 0.0))),
        closing_speed_mm_s=float(-x[1]),
        raw_axis_distance_mm=raw_axis_d,
        raw_axis_distance_sigma_mm=raw_axis_sigma,
        fused_axis_distance_mm=None if axis_distance is None else float(axis_distance[0][0]),
        fused_axis_distance_sigma_mm=None if axis_distance is None else float(math.sqrt(max(axis_distance[1][0, 0], 0.0))),
        raw_diameter_mm=raw_diameter,
        raw_diameter_sigma_mm=raw_diameter_sigma,
        fused_diameter_mm=diameter,
        fused_diameter_sigma_mm=None if diameter_var is None else math.sqrt(diameter_var),
        raw_axis_direction=None if raw_axis is None else [float(v) for v in raw_axis],
        fused_axis_direction=None if axis_world is None else [float(v) for v in rotation.T @ axis_world],
        fused_axis_sigma_deg=None if axis_var is None else math.sqrt(axis_var),
        state=state,
        fused_axis_point_mm=None if point_world is None else [float(v) for v in rotation.T @ (point_world - centre)],
        smoothed_distance_mm=_smoothed(config, state, "surface"),
        smoothed_axis_distance_mm=_smoothed(config, state, "axis_distance"),
        smoother_lag=config.smoother_lag,
    )


def _target(
    config: TrackFusionConfig, fused: list[FusedTrack], geometry: BranchGeometry, calib, previous: TrackFusion | None
) -> int | None:
    """The target's track: the configured one; else the previous frame's while it lives; else the seen track
    whose axis (its image between the axis end points) passes nearest the image centre."""
    live = {f.track for f in fused if math.isfinite(f.fused_distance_mm)}
    if config.target_track is not None:
        return config.target_track if config.target_track in live else None
    if previous is not None and previous.target_track in live:
        return previous.target_track
    best, nearest = None, math.inf
    for f in fused:
        record = geometry.record(f.branch) if f.branch is not None else None
        if record is None or record.axis_endpoints_mm is None:
            continue
        ends = np.asarray(record.axis_endpoints_mm, np.float64)
        if (ends[:, 2] <= 0).any():
            continue
        # the image of the axis segment (pixels from the principal point); a camera aimed at a branch sees its
        # axis through the centre, wherever the mask's piece of it ends
        a, b = (np.array([calib.fx * e[0] / e[2], calib.fy * e[1] / e[2]]) for e in ends)
        t = float(np.clip(-(a @ (b - a)) / max(float((b - a) @ (b - a)), 1e-12), 0.0, 1.0))
        off = float(np.linalg.norm(a + t * (b - a)))
        if off < nearest:
            best, nearest = f.track, off
    return best
