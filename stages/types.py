"""The data that flows between the pipeline's stages.

Each type is a frozen dataclass on :class:`dagpipe.Data`, so dagpipe can
hash it, store it in zarr and read it back. Conventions: images are RGB
``uint8`` ``(H, W, 3)``; invalid disparity and depth are NaN; depth is in
millimetres along the optical axis; a branch keeps the id the segmenter
(or the masks file) gave it through every refinement and into every output,
so versions can be compared branch by branch.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from dagpipe import Data


@dataclass(frozen=True, slots=True)
class Box:
    """A rectangle of the frame, end-exclusive: rows ``y0 .. y1-1``, columns ``x0 .. x1-1``.

    The one way a box is passed around: ``image[box.slices]`` cuts it out
    (a Box is no tuple, so it can never be taken for fancy indexing).
    """

    y0: int
    x0: int
    y1: int
    x1: int

    @classmethod
    def of_slices(cls, rows: slice, cols: slice) -> "Box":
        return cls(int(rows.start), int(cols.start), int(rows.stop), int(cols.stop))

    @property
    def slices(self) -> tuple[slice, slice]:
        return slice(self.y0, self.y1), slice(self.x0, self.x1)

    @property
    def shape(self) -> tuple[int, int]:
        return self.y1 - self.y0, self.x1 - self.x0


__all__ = [
    "Box",
    "JsonRecord",
    "BranchRecord",
    "Calibration",
    "StereoPair",
    "Disparity",
    "Depth",
    "MaskSet",
    "BranchDepths",
    "PhotometricReference",
    "PointClouds",
    "Metrics",
    "GroundTruth",
    "SceneTruth",
    "BranchGeometry",
    "QualityRecord",
    "BranchQuality",
    "CameraPose",
    "Track",
    "BranchTracks",
    "FusedTrack",
    "TrackFusion",
    "RerunLog",
]


@dataclass(frozen=True, eq=False)
class Calibration(Data):
    """Pinhole intrinsics of the rectified left camera and the stereo baseline.

    ``doffs`` is the x-difference of the principal points (Middlebury's
    convention): Z = fx·B / (d + doffs).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    baseline_mm: float
    doffs: float = 0.0


def _digest(*arrays: np.ndarray) -> str:
    """A digest of the arrays' bytes, in order."""
    h = hashlib.blake2b(digest_size=16)
    for part in arrays:
        h.update(np.ascontiguousarray(part).tobytes())
    return h.hexdigest()


@dataclass(frozen=True, eq=False)
class StereoPair(Data):
    """A rectified pair and its calibration, as the pipeline sees them.

    ``max_disparity`` is the largest disparity (px) the source expects in
    the scene, from its working depth range; a matcher can size its search
    by it. ``source_shape`` is the (H, W) of the files before the source
    resized them (None: not resized), so that inputs made for the files,
    such as masks, can be brought to this size.
    """

    left: np.ndarray
    right: np.ndarray
    calibration: Calibration
    name: str = ""
    max_disparity: float | None = None
    source_shape: tuple[int, int] | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return self.left.shape[:2]

    def digest(self) -> str:
        """A digest of the two views and the calibration: two stages can tell they were given the same pair."""
        calibration = np.array([float(getattr(self.calibration, f.name)) for f in fields(self.calibration)])
        return _digest(self.left, self.right, calibration)


@dataclass(frozen=True, eq=False)
class Disparity(Data):
    """Left-view disparity in pixels, NaN where invalid.

    ``search`` is the lowest and the highest disparity the matcher can give,
    where its search has such ends (a block matcher's; None for a network's,
    whose disparity has no bound but the image's width). A scene nearer than
    the search piles at the highest: telling such a pile from a near branch
    needs it. A stage that matches in a bounded range sets it.

    Exported as ``<name>.pfm`` (float32, Middlebury's format: invalid is
    +inf, rows bottom to top as PFM stores them) and ``<name>.png`` (KITTI's
    16-bit format: d x 256, 0 invalid or beyond 255.99 px).
    """

    values: np.ndarray
    search: tuple[float, float] | None = None
    array_field = "values"

    def export(self, directory: Path, name: str) -> list[Path]:
        from stages.io._disparity_files import write_kitti_png, write_pfm  # lazy, for start-up: OpenCV

        return [write_pfm(directory / f"{name}.pfm", self.values), write_kitti_png(directory / f"{name}.png", self.values)]


@dataclass(frozen=True, eq=False)
class Depth(Data):
    """Left-view depth Z in millimetres, NaN where invalid.

    Exported as ``<name>.npy`` (float32 mm, NaN invalid), ``<name>.tiff``
    (the same as a float32 TIFF) and ``<name>.png`` (16-bit, whole mm
    rounded, 0 invalid or beyond 65535 mm).
    """

    values: np.ndarray
    array_field = "values"

    def export(self, directory: Path, name: str) -> list[Path]:
        from stages.io._disparity_files import (  # lazy, for start-up: OpenCV
            write_depth_png,
            write_float_tiff,
            write_npy,
        )

        return [
            write_npy(directory / f"{name}.npy", self.values),
            write_float_tiff(directory / f"{name}.tiff", self.values),
            write_depth_png(directory / f"{name}.png", self.values),
        ]


def mask_boxes(masks: np.ndarray) -> np.ndarray:
    """The bounding boxes (x0, y0, x1, y1; end-exclusive, -1 for an empty mask) of (K, H, W) ``masks``, read-only."""
    boxes = np.full((masks.shape[0], 4), -1, dtype=np.int32)
    for k, mask in enumerate(masks):
        rows = np.flatnonzero(mask.any(axis=1))
        if rows.size:  # its columns on its rows only
            cols = np.flatnonzero(mask[rows[0] : rows[-1] + 1].any(axis=0))
            boxes[k] = (cols[0], rows[0], cols[-1] + 1, rows[-1] + 1)
    boxes.flags.writeable = False
    return boxes


def _box_of(row: np.ndarray) -> Box | None:
    x0, y0, x1, y1 = (int(v) for v in row)
    return None if x0 < 0 else Box(y0, x0, y1, x1)


@dataclass(frozen=True, eq=False)
class MaskSet(Data):
    """K branch masks at full image resolution, with scores and stable ids.

    ``boxes`` are derived (x0, y0, x1, y1), end-exclusive, -1 for an empty mask.
    """

    masks: np.ndarray  # (K, H, W) bool
    scores: np.ndarray  # (K,) float32
    ids: np.ndarray  # (K,) int32
    prompt: str = ""

    def __len__(self) -> int:
        return int(self.masks.shape[0])

    @functools.cached_property
    def boxes(self) -> np.ndarray:
        # found once per mask set: the stages ask for a branch's box per branch
        return mask_boxes(self.masks)

    def box(self, k: int) -> Box | None:
        """Mask k's bounding box (None for an empty mask)."""
        return _box_of(self.boxes[k])

    def replace(self, masks: np.ndarray) -> "MaskSet":
        return MaskSet(masks, self.scores, self.ids, self.prompt)

    def export(self, directory: Path, name: str) -> list[Path]:
        """``<name>.json`` (COCO RLE with ids and scores) and ``<name>.png`` (label = id; overlaps: the higher id)."""
        from stages.io._mask_files import write_coco_rle, write_label_png  # lazy, for start-up: OpenCV, pycocotools

        written = [write_coco_rle(directory / f"{name}.json", self.masks, self.scores, self.ids)]
        if self.ids.size == 0 or (self.ids.min() >= 1 and self.ids.max() <= 65535):
            written.append(write_label_png(directory / f"{name}.png", self.masks, ids=self.ids))
        return written


@dataclass(frozen=True, eq=False)
class BranchDepths(Data):
    """Per-branch depth Z_k = Z ⊙ M_k, each on its mask's bounding-box crop.

    ``boxes[k] = (y0, x0, y1, x1)`` (end-exclusive) locates crop k in the
    frame; ``masks[k]`` is the branch's mask on the crop; ``depths[k]`` its
    depth, NaN outside the mask and where depth is invalid. An empty branch
    has a 0x0 crop.
    """

    ids: np.ndarray  # (K,) int32
    boxes: np.ndarray  # (K, 4) int32
    masks: tuple[np.ndarray, ...]
    depths: tuple[np.ndarray, ...]
    shape: tuple[int, int]

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def with_depths(self, depths: list[np.ndarray]) -> "BranchDepths":
        return dataclasses.replace(self, depths=tuple(depths))  # a subclass's own fields kept

    def digest(self) -> str:
        """A digest of the ids, boxes, masks and depths: two stages can tell they were given the same branches."""
        return _digest(self.ids, self.boxes, *self.masks, *self.depths)

    def box(self, k: int) -> Box:
        """Where crop k lies in the frame."""
        return Box(*(int(v) for v in self.boxes[k]))

    def full(self, k: int) -> np.ndarray:
        """Branch k's depth on the whole frame (NaN elsewhere)."""
        return self.on_box(k, Box(0, 0, *self.shape))

    def export(self, directory: Path, name: str) -> list[Path]:
        """``<name>.npz``: ``ids`` (K,), ``depth`` (K, H, W) float32 mm on the whole frame (NaN off the branch)
        and ``mask`` (K, H, W) bool, branch k's refined mask."""
        from stages._files import write_npz  # lazy, for start-up: stages._files

        depth = np.stack([self.full(k) for k in range(len(self))]) if len(self) else np.zeros((0, *self.shape), np.float32)
        mask = np.zeros((len(self), *self.shape), dtype=bool)
        for k in range(len(self)):
            mask[k][self.box(k).slices] = self.masks[k]
        return [write_npz(directory / f"{name}.npz", {"ids": self.ids, "depth": depth, "mask": mask})]

    def on_box(self, k: int, box: Box) -> np.ndarray:
        """Branch k's depth on another box of the frame (NaN where it has none)."""
        out = np.full(box.shape, np.nan, dtype=np.float32)
        own = self.box(k)
        r0, c0, r1, c1 = max(own.y0, box.y0), max(own.x0, box.x0), min(own.y1, box.y1), min(own.x1, box.x1)
        if r0 < r1 and c0 < c1:
            out[r0 - box.y0 : r1 - box.y0, c0 - box.x0 : c1 - box.x0] = self.depths[k][r0 - own.y0 : r1 - own.y0, c0 - own.x0 : c1 - own.x0]
        return out


@dataclass(frozen=True, eq=False)
class PhotometricReference(BranchDepths):
    """:class:`BranchDepths` of a reference measured on a pair, and ``pair``, that pair's
    :meth:`StereoPair.digest`: a stage that judges a depth by it can tell it is of the same frame."""

    pair: str = ""


@dataclass(frozen=True, eq=False)
class PointClouds(Data):
    """Back-projected branch points (mm, left-camera frame) with RGB colours.

    ``branch[i]`` is the id of the branch point i belongs to.
    """

    points: np.ndarray  # (N, 3) float32
    colors: np.ndarray  # (N, 3) uint8
    branch: np.ndarray  # (N,) int32
    ids: np.ndarray  # (K,) int32

    def export(self, directory: Path, name: str) -> list[Path]:
        from stages.io._ply import write_ply  # lazy, for start-up: stages.io._ply

        written = [write_ply(directory / f"{name}.ply", self.points, self.colors)]
        for branch_id in self.ids:
            keep = self.branch == branch_id
            written.append(write_ply(directory / f"{name}_branch{int(branch_id)}.ply", self.points[keep], self.colors[keep]))
        return written


@dataclass(frozen=True, eq=False)
class Metrics(Data):
    """JSON metrics (the paper's Table II quantities per branch and averaged)."""

    values: dict[str, Any]

    def summary(self) -> dict[str, Any]:
        return self.values

    def export(self, directory: Path, name: str) -> list[Path]:
        path = directory / f"{name}.json"
        path.write_text(json.dumps(self.values, indent=1, allow_nan=True))
        return [path]


@dataclass(frozen=True, eq=False)
class GroundTruth(Data):
    """What a benchmark or a synthetic scene knows to be true (NaN = unknown).

    ``depth_mm`` and ``disparity`` of the left view; ``nonocc`` the pixels
    visible in both views (None: not known); ``instance_masks[i]`` the true
    pixels of instance i in the left view ((0, H, W) when none are known)
    and ``branches[i]`` its geometry where known (``thin``, ``radius_mm``,
    ``axis_points_mm``...); ``calibration`` the camera the truth was
    rendered or measured for.
    """

    depth_mm: np.ndarray
    disparity: np.ndarray
    instance_masks: np.ndarray  # (N, H, W) bool
    branches: list[dict[str, Any]]
    calibration: Calibration | None = None
    nonocc: np.ndarray | None = None

    @functools.cached_property
    def instance_boxes(self) -> np.ndarray:
        return mask_boxes(self.instance_masks)

    def instance_box(self, i: int) -> Box | None:
        """Instance i's bounding box (None: it shows no pixel)."""
        return _box_of(self.instance_boxes[i])


@dataclass(frozen=True, eq=False, kw_only=True)
class SceneTruth(GroundTruth):
    """The truth of a bundled scene, with the scene's imitation of a segmenter.

    ``proposals`` are imperfect masks with scores (what the ``scene_masks``
    stage gives); ``proposal_instance[k]`` is the instance that proposal k
    imitates (-1: none, a spurious mask; a merged mask: the instance holding
    the most of it); ``proposal_errors[k]`` names the segmenter's errors it
    carries (``+``-joined, see :class:`stages.samples._scene.ForestScene`;
    empty where the source does not say).
    """

    proposals: MaskSet
    proposal_instance: np.ndarray  # (M,) int32
    proposal_errors: tuple[str, ...] = ()


class JsonRecord:
    """A frozen dataclass whose JSON form is its fields, in the order they are declared."""

    def as_json(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}  # type: ignore[arg-type]


@dataclass(frozen=True, eq=False)
class BranchRecord(JsonRecord, Data):
    """One branch's pruning geometry (mm, left camera frame; see ``branch_geometry``).

    Each estimate comes with its ``*_uncertainty_*``; a field is None where
    it could not be made: ``reason`` says why for a branch too small to
    measure, ``width_reason`` and ``fit_reason`` for one diameter estimate.
    ``width_occluded_share`` is the share of the silhouette's path where a
    nearer surface or the frame hides an edge; ``width_occluded`` says the
    width estimate had to use those (a lower bound, uncertainty half of it).
    """

    id: int
    points: int
    reason: str | None = None
    distance_mm: float | None = None
    distance_uncertainty_mm: float | None = None
    axis_distance_mm: float | None = None
    axis_distance_uncertainty_mm: float | None = None
    diameter_mm: float | None = None
    diameter_uncertainty_mm: float | None = None
    diameter_fit_mm: float | None = None
    diameter_fit_uncertainty_mm: float | None = None
    diameter_width_mm: float | None = None
    diameter_width_uncertainty_mm: float | None = None
    length_mm: float | None = None
    length_uncertainty_mm: float | None = None
    axis_direction: list[float] | None = None
    axis_uncertainty_deg: float | None = None
    axis_endpoints_mm: list[list[float]] | None = None
    width_px: float | None = None
    width_occluded_share: float | None = None
    width_occluded: bool | None = None
    width_reason: str | None = None
    fit_reason: str | None = None

    MEASURES: ClassVar[tuple[str, ...]] = (
        "distance_mm",
        "distance_uncertainty_mm",
        "axis_distance_mm",
        "axis_distance_uncertainty_mm",
        "diameter_mm",
        "diameter_uncertainty_mm",
        "diameter_fit_mm",
        "diameter_fit_uncertainty_mm",
        "diameter_width_mm",
        "diameter_width_uncertainty_mm",
        "length_mm",
        "length_uncertainty_mm",
        "axis_direction",
        "axis_uncertainty_deg",
        "axis_endpoints_mm",
        "width_occluded_share",
        "width_occluded",
    )
    """The measurements, as ``metrics`` carries them into each branch's record."""


@dataclass(frozen=True, eq=False)
class BranchGeometry(Data):
    """Per-branch geometry for pruning, one :class:`BranchRecord` per branch."""

    branches: tuple[BranchRecord, ...]

    def summary(self) -> list[dict[str, Any]]:
        return [b.as_json() for b in self.branches]

    def record(self, branch_id: int) -> BranchRecord | None:
        return next((b for b in self.branches if b.id == branch_id), None)

    def export(self, directory: Path, name: str) -> list[Path]:
        """``<name>.json``: the records, as ``{"type": "BranchGeometry", "fields": {"branches": {"value": [...]}}}``."""
        from stages._files import write_atomic  # lazy, for start-up: stages._files

        document = {"type": self.type_name, "fields": {"branches": {"value": self.summary()}}}
        return [write_atomic(directory / f"{name}.json", json.dumps(document, indent=1, allow_nan=True).encode("utf-8"))]


@dataclass(frozen=True, eq=False)
class QualityRecord(JsonRecord, Data):
    """One branch's depth error estimated without truth, and its parts (see ``branch_quality``).

    The estimates are None where the branch has no score; ``quality_reason`` says why.
    """

    id: int
    est_mask_mae_mm: float | None
    est_photometric_mae_mm: float | None = None
    est_neighbour_mae_mm: float | None = None
    est_geometric_mae_mm: float | None = None
    est_matched_share: float | None = None
    est_neighbour_share: float | None = None
    est_confirmed_share: float | None = None
    est_geometric_gain: float | None = None
    support: float | None = None
    quality_reason: str | None = None


@dataclass(frozen=True, eq=False)
class BranchQuality(Data):
    """Every branch's :class:`QualityRecord`, and the frame's disparity noise ``noise_px`` (px) with where it
    came from, ``noise_from``: "frame" (measured), "config" (given) or "fallback" (too few matches to measure);
    ``depths_digest`` is :meth:`BranchDepths.digest` of the branches scored."""

    branches: tuple[QualityRecord, ...]
    noise_px: float
    noise_from: str
    depths_digest: str = ""

    def summary(self) -> dict[str, Any]:
        return {"noise_px": self.noise_px, "noise_from": self.noise_from, "branches": [b.as_json() for b in self.branches]}

    def record(self, branch_id: int) -> QualityRecord | None:
        return next((b for b in self.branches if b.id == branch_id), None)


@dataclass(frozen=True, eq=False)
class CameraPose(Data):
    """Where the left camera was when a frame was taken: ``X_world = rotation @ X_camera + centre``.

    ``rotation`` (3, 3) turns left-camera coordinates (mm, X right, Y down,
    Z ahead) into the world's; ``centre`` (3,) is the camera centre in the
    world (mm); ``time_s`` the frame's time stamp (s; None: not known).
    Exported as ``<name>.json``.
    """

    time_s: float | None
    rotation: np.ndarray
    centre: np.ndarray
    frame: str = ""

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) in this camera's coordinates."""
        return (np.asarray(points, np.float64) - self.centre) @ self.rotation

    def to_world(self, points: np.ndarray) -> np.ndarray:
        """This camera's points (N, 3) in world coordinates."""
        return np.asarray(points, np.float64) @ self.rotation.T + self.centre

    def summary(self) -> dict[str, Any]:
        return {"frame": self.frame, "time_s": self.time_s, "rotation": self.rotation.tolist(), "centre_mm": self.centre.tolist()}

    def export(self, directory: Path, name: str) -> list[Path]:
        from stages._files import write_atomic  # lazy, for start-up: stages._files

        return [write_atomic(directory / f"{name}.json", json.dumps(self.summary(), indent=1).encode("utf-8"))]


@dataclass(frozen=True, eq=False)
class Track(Data):
    """One branch track's memory (see ``branch_tracks``): where and what the branch was when last seen.

    ``points`` (N, 3) and ``axis`` (2, 3, the axis end points) are in the
    world frame of the poses (the camera's own frame when the frames have
    no poses); ``lab`` the branch's mean CIELAB colour; ``pixels_per_point``
    the mask pixels each kept point stands for (they are an even subset).
    """

    id: int
    first_frame: int
    last_frame: int
    hits: int
    points: np.ndarray
    axis: np.ndarray
    lab: np.ndarray
    pixels_per_point: float


@dataclass(frozen=True, eq=False)
class BranchTracks(Data):
    """Branch ids of one frame tied to tracks that live across frames.

    ``branch_ids[k]`` (this frame's segmenter id) belongs to track
    ``track_ids[k]`` (-1: not tracked, too small to measure) with
    ``events[k]`` one of ``new``, ``matched``, ``refound`` (matched after
    frames unseen); ``tracks`` are the live tracks after this frame,
    ``lost`` the ids dropped at it; ``frame_index`` counts the frames from
    the first (0).
    """

    frame_index: int
    time_s: float | None
    branch_ids: np.ndarray
    track_ids: np.ndarray
    events: tuple[str, ...]
    tracks: tuple[Track, ...]
    lost: tuple[int, ...]
    next_id: int
    posed: bool

    def track_of(self, branch_id: int) -> int | None:
        hit = np.flatnonzero(self.branch_ids == branch_id)
        return None if hit.size == 0 or self.track_ids[hit[0]] < 0 else int(self.track_ids[hit[0]])

    def summary(self) -> dict[str, Any]:
        return {
            "frame_index": self.frame_index,
            "time_s": self.time_s,
            "branches": [
                {"branch": int(b), "track": int(t) if t >= 0 else None, "event": e}
                for b, t, e in zip(self.branch_ids, self.track_ids, self.events)
            ],
            "live_tracks": [t.id for t in self.tracks],
            "lost": list(self.lost),
        }

    def export(self, directory: Path, name: str) -> list[Path]:
        """``<name>.json`` (the summary) and ``<name>_track<id>.ply`` per track seen in this frame: the points
        it keeps of its branch (an even subset), in the world frame of the poses, so that a track's files of
        all frames line up."""
        from stages._files import write_atomic
        from stages.io._ply import write_ply
        from stages.metrics._colours import track_rgb  # lazy, for start-up: OpenCV

        written = [write_atomic(directory / f"{name}.json", json.dumps(self.summary(), indent=1).encode("utf-8"))]
        for track in self.tracks:
            if track.last_frame == self.frame_index:  # coloured as the figures colour the track
                colours = np.tile(track_rgb(track.id), (len(track.points), 1))
                written.append(write_ply(directory / f"{name}_track{track.id}.ply", track.points, colours))
        return written


@dataclass(frozen=True, eq=False)
class FusedTrack(JsonRecord, Data):
    """One track's raw and filtered measurements at one frame (mm, this frame's camera; see ``track_fusion``).

    ``*_sigma_*`` are standard deviations: of the measurement as the
    filter weighs it (``raw_*``) and of the filtered estimate (``fused_*``).
    ``branch`` is this frame's branch id (None: the track was not seen, its
    fused values are the prediction); ``rejected`` marks a measurement the
    filter's innovation gate turned away. ``state`` holds the filters'
    means and covariances for the next frame. ``smoothed_*`` are the
    distances of the frame ``smoother_lag`` before this one, smoothed with
    the measurements since (None: no smoother, or too few frames yet).
    """

    track: int
    branch: int | None
    updates: int
    rejected: bool
    raw_distance_mm: float | None
    raw_distance_sigma_mm: float | None
    fused_distance_mm: float
    fused_distance_sigma_mm: float
    closing_speed_mm_s: float
    raw_axis_distance_mm: float | None
    raw_axis_distance_sigma_mm: float | None
    fused_axis_distance_mm: float | None
    fused_axis_distance_sigma_mm: float | None
    raw_diameter_mm: float | None
    raw_diameter_sigma_mm: float | None
    fused_diameter_mm: float | None
    fused_diameter_sigma_mm: float | None
    raw_axis_direction: list[float] | None
    fused_axis_direction: list[float] | None
    fused_axis_sigma_deg: float | None
    state: dict[str, Any]
    fused_axis_point_mm: list[float] | None = None
    smoothed_distance_mm: float | None = None
    smoothed_axis_distance_mm: float | None = None
    smoother_lag: int = 0

    def as_json(self) -> dict[str, Any]:
        return {k: v for k, v in super().as_json().items() if k != "state"}


@dataclass(frozen=True, eq=False)
class TrackFusion(Data):
    """Every live track's fused measurements at one frame, and the target branch's time to contact."""

    frame_index: int
    time_s: float | None
    tracks: tuple[FusedTrack, ...]
    target_track: int | None
    time_to_contact_s: float | None
    centre: list[float]  # the camera centre of this frame (mm, world): the next frame's motion is measured from it
    stamped: bool = False  # the time comes from the poses' time stamps (else from the frame interval)

    def track(self, track_id: int | None) -> FusedTrack | None:
        return next((t for t in self.tracks if t.track == track_id), None)

    def summary(self) -> dict[str, Any]:
        return {
            "frame_index": self.frame_index,
            "time_s": self.time_s,
            "target_track": self.target_track,
            "time_to_contact_s": self.time_to_contact_s,
            "tracks": [t.as_json() for t in self.tracks],
        }

    def headline(self) -> str:
        """One line for a live run: the target's fused distance."""
        target = self.track(self.target_track)
        if target is None:
            return "no target track yet"
        raw = f"raw {target.raw_distance_mm:.0f} mm" if target.raw_distance_mm is not None else "not seen"
        ttc = f", time to contact {self.time_to_contact_s:.1f} s" if self.time_to_contact_s is not None else ""
        return f"target track {target.track}: {target.fused_distance_mm:.0f} ± {target.fused_distance_sigma_mm:.0f} mm ({raw}){ttc}"

    def export(self, directory: Path, name: str) -> list[Path]:
        from stages._files import write_atomic  # lazy, for start-up: stages._files

        return [write_atomic(directory / f"{name}.json", json.dumps(self.summary(), indent=1, allow_nan=True).encode("utf-8"))]


@dataclass(frozen=True, eq=False)
class RerunLog(Data):
    """One frame's part of a Rerun recording (``.rrd`` bytes; see ``flight_recording``).

    Every frame of a flight logs into the same recording id, so the
    viewer merges the frames' files into one recording:
    ``rerun out/<graph>/*/<name>.rrd``.
    """

    rrd: np.ndarray  # (n,) uint8
    recording_id: str
    array_field = "rrd"

    def export(self, directory: Path, name: str) -> list[Path]:
        from stages._files import write_atomic  # lazy, for start-up: stages._files

        return [write_atomic(directory / f"{name}.rrd", self.rrd.tobytes())]
