"""Branch tracking across the frames of a flight: stable ids for the segmenter's per-frame masks."""

from __future__ import annotations

import logging
import math
from typing import Literal

import numpy as np
from pydantic import Field

from dagpipe import Config, stage
from dagpipe.errors import InputError
from stages._config import Fraction
from stages.tracking._association import assign, axis_gap, even_subset, footprint
from stages.types import Box, BranchGeometry, BranchTracks, CameraPose, MaskSet, PointClouds, StereoPair, Track

log = logging.getLogger(__name__)


class BranchTracksConfig(Config):
    min_overlap: Fraction = Field(0.2, description="warped-footprint IoU that admits a (track, branch) pair on its own")
    gate_mm: float = Field(150.0, gt=0, description="axis mid-point to track axis distance that admits a pair (with gate_deg)")
    gate_deg: float = Field(25.0, gt=0, le=90, description="axis angle that admits a pair (with gate_mm)")
    colour_weight: float = Field(0.1, ge=0, description="weight of the LAB colour distance (per colour_scale) in the cost")
    colour_scale: float = Field(20.0, gt=0, description="LAB distance (Delta E) that costs colour_weight")
    max_missed: int = Field(10, ge=0, description="frames a track may go unseen before it is dropped")
    max_points: int = Field(1500, ge=50, description="3-D points a track keeps of its branch for warping (an even subset)")
    segmenter_ids: Literal["per_frame", "stable"] = Field(
        "per_frame",
        description="per_frame: the segmenter's ids mean nothing across frames, tracks are found by association; stable: they "
        "are already tracks (a video segmenter's object ids), taken as given",
    )


def _lab_mean(left: np.ndarray, mask: np.ndarray, box: Box) -> np.ndarray:
    """Mean CIELAB colour of the mask's pixels (only they are converted)."""
    import cv2  # lazy, for start-up: OpenCV

    pixels = left[box.slices][mask]
    if not pixels.size:
        return np.full(3, np.nan)
    lab = cv2.cvtColor(pixels.reshape(-1, 1, 3).astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB)
    return lab.reshape(-1, 3).mean(axis=0).astype(np.float64)


def _cues(config: BranchTracksConfig, live: list[Track], measured: list, stereo: StereoPair, to_camera) -> tuple[np.ndarray, np.ndarray]:
    """The cost of each (live track, measured branch) pair and whether the pair is admissible at all."""
    calib = stereo.calibration
    cost = np.zeros((len(live), len(measured)))
    admissible = np.zeros(cost.shape, dtype=bool)
    for i, track in enumerate(live):
        # each kept point stands for pixels_per_point mask pixels: discs of that area cover the footprint
        radius = int(np.clip(math.ceil(1.2 * math.sqrt(track.pixels_per_point / math.pi)), 1, 25))
        seen = footprint(to_camera(track.points), calib.fx, calib.fy, calib.cx, calib.cy, radius, stereo.shape)
        for j, (_, crop, box, _, axis, lab, _) in enumerate(measured):
            overlap = 0.0 if seen is None else seen.iou(crop, (box.y0, box.x0, box.y1, box.x1))
            gap, angle = axis_gap(track.axis, axis)
            colour = (
                float(np.linalg.norm(track.lab - lab)) if np.isfinite(lab).all() and np.isfinite(track.lab).all() else config.colour_scale
            )
            cost[i, j] = (
                (1.0 - overlap) + gap / config.gate_mm + angle / config.gate_deg + config.colour_weight * colour / config.colour_scale
            )
            admissible[i, j] = overlap >= config.min_overlap or (gap <= config.gate_mm and angle <= config.gate_deg)
    return cost, admissible


@stage("branch_tracks", outputs={"tracks": BranchTracks})
def branch_tracks(
    config: BranchTracksConfig,
    geometry: BranchGeometry,
    clouds: PointClouds,
    masks: MaskSet,
    stereo: StereoPair,
    pose: CameraPose | None = None,
    previous: BranchTracks | None = None,
) -> BranchTracks:
    """Tie this frame's branches to the tracks of the frames before (wire ``previous`` to this node's own output).

    Each measured branch (one with an axis in ``geometry``) is compared
    with every live track by its warped-footprint overlap, 3-D axis
    proximity and mean LAB colour (:mod:`stages.tracking._association`);
    cost ``(1 - IoU) + gap / gate_mm + angle / gate_deg + colour_weight *
    Delta E / colour_scale``, assigned by the Hungarian method over the
    admissible pairs. A matched track takes the branch's points, axis and
    colour; a branch left over starts a new track; a track unseen for more
    than ``max_missed`` frames is dropped. With ``pose`` (the camera's pose
    in a world frame), tracks live in world coordinates and the previous
    points are warped by the relative pose; without, in the camera's
    coordinates, assuming little motion between frames. Branches too
    small to measure get no track (-1). With ``segmenter_ids: stable``
    (a video segmenter, such as SAM3's video model, whose object ids are
    the same in every frame) the ids are taken as given: a branch is the
    track of its id, and nothing is associated.
    """
    frame_index = 0 if previous is None else previous.frame_index + 1
    posed = pose is not None
    if previous is not None and previous.posed != posed:
        raise InputError(
            "the frames of one flight must all have a camera pose or none: the previous frame "
            f"{'had' if previous.posed else 'had no'} pose and this one {'has' if posed else 'has none'}",
            field="pose",
        )

    def to_world(points: np.ndarray) -> np.ndarray:
        return pose.to_world(points) if pose is not None else np.asarray(points, np.float64)

    def to_camera(points: np.ndarray) -> np.ndarray:
        return pose.to_camera(points) if pose is not None else np.asarray(points, np.float64)

    ids = [int(i) for i in masks.ids]
    measured = []  # (branch id, mask crop, box, world points, world axis, lab, pixels)
    boxes = masks.boxes
    for k, branch_id in enumerate(ids):
        record = geometry.record(branch_id)
        x0, y0, x1, y1 = (int(v) for v in boxes[k])
        if record is None or record.axis_endpoints_mm is None or x0 < 0:
            continue
        box = Box(y0, x0, y1, x1)
        crop = masks.masks[k][box.slices]
        points = clouds.points[clouds.branch == branch_id]
        if points.shape[0] == 0:
            continue
        measured.append(
            (
                branch_id,
                crop,
                box,
                to_world(even_subset(points, config.max_points)),
                to_world(np.asarray(record.axis_endpoints_mm)),
                _lab_mean(stereo.left, crop, box),
                int(crop.sum()),
            )
        )
    live = list(previous.tracks) if previous is not None else []
    cost, admissible = _cues(config, live, measured, stereo, to_camera)
    if config.segmenter_ids == "stable":  # the segmenter tracked them: a branch is the track of its id
        index = {track.id: i for i, track in enumerate(live)}
        pairs = {j: index[m[0]] for j, m in enumerate(measured) if m[0] in index}
        jumped = sorted(measured[j][0] for j, i in pairs.items() if not admissible[i, j])
        if jumped:  # ids a segmenter gives anew in every frame would pass for tracks: say so
            log.warning(
                "segmenter_ids: stable, but branch%s %s moved too far since the frame before to be the same branch (no "
                "footprint overlap, axes beyond gate_mm/gate_deg): if the segmenter's ids are not kept across frames, "
                "use segmenter_ids: per_frame",
                "es" if len(jumped) > 1 else "",
                ", ".join(map(str, jumped)),
            )
    else:
        pairs = {j: i for i, j in assign(cost, admissible)}
    next_id = previous.next_id if previous is not None else 1
    updated: dict[int, Track] = {}
    branch_track: dict[int, tuple[int, str]] = {}
    for j, (branch_id, _, _, points, axis, lab, pixels) in enumerate(measured):
        if j in pairs:
            old = live[pairs[j]]
            track_id, first, hits = old.id, old.first_frame, old.hits + 1
            event = "matched" if old.last_frame == frame_index - 1 else "refound"
        else:
            track_id = branch_id if config.segmenter_ids == "stable" else next_id
            first, hits, event = frame_index, 1, "new"
            next_id = max(next_id, track_id) + 1
        # float64: world coordinates of geo-referenced poses (millions of mm) keep their millimetres
        updated[track_id] = Track(
            track_id, first, frame_index, hits, points.astype(np.float64), axis, lab, pixels / max(points.shape[0], 1)
        )
        branch_track[branch_id] = (track_id, event)
    lost = []
    for track in live:
        if track.id in updated:
            continue
        if frame_index - track.last_frame <= config.max_missed:
            updated[track.id] = track
        else:
            lost.append(track.id)
    return BranchTracks(
        frame_index=frame_index,
        time_s=pose.time_s if pose is not None else None,
        branch_ids=np.asarray(ids, dtype=np.int32),
        track_ids=np.asarray([branch_track.get(b, (-1, ""))[0] for b in ids], dtype=np.int32),
        events=tuple(branch_track.get(b, (-1, "untracked"))[1] for b in ids),
        tracks=tuple(updated[k] for k in sorted(updated)),
        lost=tuple(sorted(lost)),
        next_id=next_id,
        posed=posed,
    )
