"""The data that flows between the pipeline's stages.

Each type is a frozen dataclass on :class:`dagpipe.Data`, so dagpipe can
hash it, store it in zarr and read it back. Conventions: images are RGB
``uint8`` ``(H, W, 3)``; invalid disparity and depth are NaN; depth is in
millimetres along the optical axis; a branch keeps the id the segmenter
(or the masks file) gave it through every refinement and into every output,
so versions can be compared branch by branch.
"""

from __future__ import annotations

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
    "PointClouds",
    "Metrics",
    "GroundTruth",
    "SceneTruth",
    "BranchGeometry",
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


@dataclass(frozen=True, eq=False)
class Disparity(Data):
    """Left-view disparity in pixels, NaN where invalid.

    Exported as ``<name>.pfm`` (float32, Middlebury's format: invalid is
    +inf, rows bottom to top as PFM stores them) and ``<name>.png`` (KITTI's
    16-bit format: d x 256, 0 invalid or beyond 255.99 px).
    """

    values: np.ndarray
    array_field = "values"

    def export(self, directory: Path, name: str) -> list[Path]:
        from stages.io._disparity_files import write_kitti_png, write_pfm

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
        from stages.io._disparity_files import (
            write_depth_png,
            write_float_tiff,
            write_npy,
        )

        return [
            write_npy(directory / f"{name}.npy", self.values),
            write_float_tiff(directory / f"{name}.tiff", self.values),
            write_depth_png(directory / f"{name}.png", self.values),
        ]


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

    @property
    def boxes(self) -> np.ndarray:
        boxes = np.full((len(self), 4), -1, dtype=np.int32)
        for k, mask in enumerate(self.masks):
            rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
            if rows.size:
                boxes[k] = (cols[0], rows[0], cols[-1] + 1, rows[-1] + 1)
        return boxes

    def box(self, k: int) -> Box | None:
        """Mask k's bounding box (None for an empty mask)."""
        x0, y0, x1, y1 = (int(v) for v in self.boxes[k])
        return None if x0 < 0 else Box(y0, x0, y1, x1)

    def replace(self, masks: np.ndarray) -> "MaskSet":
        return MaskSet(masks, self.scores, self.ids, self.prompt)

    def export(self, directory: Path, name: str) -> list[Path]:
        """``<name>.json`` (COCO RLE with ids and scores) and ``<name>.png`` (label = id; overlaps: the higher id)."""
        from stages.io._mask_files import write_coco_rle, write_label_png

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
        return BranchDepths(self.ids, self.boxes, self.masks, tuple(depths), self.shape)

    def box(self, k: int) -> Box:
        """Where crop k lies in the frame."""
        return Box(*(int(v) for v in self.boxes[k]))

    def full(self, k: int) -> np.ndarray:
        """Branch k's depth on the whole frame (NaN elsewhere)."""
        return self.on_box(k, Box(0, 0, *self.shape))

    def export(self, directory: Path, name: str) -> list[Path]:
        """``<name>.npz``: ``ids`` (K,), ``depth`` (K, H, W) float32 mm on the whole frame (NaN off the branch)
        and ``mask`` (K, H, W) bool, branch k's refined mask."""
        from stages._files import write_npz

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
class PointClouds(Data):
    """Back-projected branch points (mm, left-camera frame) with RGB colours.

    ``branch[i]`` is the id of the branch point i belongs to.
    """

    points: np.ndarray  # (N, 3) float32
    colors: np.ndarray  # (N, 3) uint8
    branch: np.ndarray  # (N,) int32
    ids: np.ndarray  # (K,) int32

    def export(self, directory: Path, name: str) -> list[Path]:
        from stages.io._ply import write_ply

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


@dataclass(frozen=True, eq=False, kw_only=True)
class SceneTruth(GroundTruth):
    """The truth of a bundled scene, with the scene's imitation of a segmenter.

    ``proposals`` are imperfect masks with scores (what the ``scene_masks``
    stage gives); ``proposal_instance[k]`` is the instance that proposal k
    imitates (-1: none, a spurious mask).
    """

    proposals: MaskSet
    proposal_instance: np.ndarray  # (M,) int32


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
    width_reason: str | None = None
    fit_reason: str | None = None

    MEASURES: ClassVar[tuple[str, ...]] = (
        "distance_mm", "distance_uncertainty_mm", "axis_distance_mm", "axis_distance_uncertainty_mm",
        "diameter_mm", "diameter_uncertainty_mm", "diameter_fit_mm", "diameter_fit_uncertainty_mm",
        "diameter_width_mm", "diameter_width_uncertainty_mm", "length_mm", "length_uncertainty_mm",
        "axis_direction", "axis_uncertainty_deg", "axis_endpoints_mm",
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
        from stages._files import write_atomic

        document = {"type": self.type_name, "fields": {"branches": {"value": self.summary()}}}
        return [write_atomic(directory / f"{name}.json", json.dumps(document, indent=1, allow_nan=True).encode("utf-8"))]
