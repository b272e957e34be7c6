"""Sources of a rectified stereo pair: your own files, the Middlebury Motorcycle pair, the synthetic scene.

Each source is its own stage with the same outputs (``pair``, ``truth``),
so a graph's ``stereo`` node names exactly one of them: ``stereo_files``,
``motorcycle`` or ``synthetic_scene`` (``--stage stereo=stereo_files`` on
the command line). A source also says which disparities its scene can hold
(:attr:`StereoPair.max_disparity`, from a working depth range), which sizes
the matcher's search.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field, model_validator

from dagpipe import Config, stage
from dagpipe.errors import InputError
from stages._config import FrameFile, InputFile, OddWindow, ReferenceWidth, pixel_scales
from stages.disparity._sgbm import disparity_signs
from stages.io._calibration import (
    CALIBRATION_KEYS,
    check_calibration,
    fit_calibration,
    read_calibration,
    scale_calibration,
)
from stages.io._datasets import dataset_frames
from stages.io._disparity_files import read_disparity_file, read_nonocc
from stages.io._images import (
    MAX_IMAGE_PIXELS,
    check_pair,
    image_header_size,
    read_image,
    resize_image,
    resize_masks,
    scaled_size,
)
from stages.io._poses import pose_of, read_pose, read_trajectory, trajectory_poses
from stages.types import Calibration, CameraPose, GroundTruth, MaskSet, SceneTruth, StereoPair

log = logging.getLogger(__name__)

Scale = Field(1.0, ge=0.05, le=1.0, description="resize the images by this factor (the calibration and truth with them)")
MinDepth = Field(
    None,
    gt=0,
    description="the nearest depth in the scene (mm), which bounds the disparities the matcher searches; "
    "default: the calibration's ndisp (Middlebury), else 800 mm (the paper's flights are at 1-2 m)",
)
_DEFAULT_MIN_DEPTH_MM = 800.0


def _max_disparity(calib: Calibration, min_depth_mm: float) -> float:
    """The disparity of the nearest point, :math:`d = f_x B / Z_{min} - d_\\mathrm{offs}`."""
    return calib.fx * calib.baseline_mm / min_depth_mm - calib.doffs


def _scaled(pair: StereoPair, truth: GroundTruth | None, scale: float) -> tuple[StereoPair, GroundTruth | None]:
    """The pair, its calibration and truth resized by ``scale`` (images by area, truth by nearest pixel)."""
    if scale == 1.0:
        return pair, truth
    shape = scaled_size(pair.shape, scale)
    sy, sx = shape[0] / pair.shape[0], shape[1] / pair.shape[1]
    calib = Calibration(**scale_calibration({k: getattr(pair.calibration, k) for k in CALIBRATION_KEYS}, sx, sy))
    resized = StereoPair(
        resize_image(pair.left, shape),
        resize_image(pair.right, shape),
        calib,
        pair.name,
        None if pair.max_disparity is None else pair.max_disparity * sx,
        pair.shape,
    )
    if truth is None:
        return resized, None
    from stages.depth.conversion import disparity_to_depth  # lazy, for start-up: stages.depth.conversion

    disparity = resize_image(truth.disparity, shape, labels=True) * np.float32(sx)
    fields = dict(
        depth_mm=disparity_to_depth(disparity, calib),
        disparity=disparity,
        instance_masks=resize_masks(truth.instance_masks, shape),
        branches=truth.branches,
        calibration=calib,
        nonocc=None if truth.nonocc is None else resize_image(truth.nonocc, shape, labels=True),
    )
    if isinstance(truth, SceneTruth):
        proposals = truth.proposals.replace(resize_masks(truth.proposals.masks, shape))
        return resized, SceneTruth(
            **fields, proposals=proposals, proposal_instance=truth.proposal_instance, proposal_errors=truth.proposal_errors
        )
    return resized, GroundTruth(**fields)


def _scene_width(scale: float) -> int:
    """The synthetic camera's image width at ``scale`` (:func:`stages.samples._camera._camera`)."""
    return round(1920 * scale)


class SyntheticSceneConfig(Config):
    seed: int = Field(0, ge=0, description="scene seed")
    layout: Literal["pruner", "classic"] = Field(
        "pruner",
        description="pruner: branches of 10-50 mm (a few thicker) before other stems and foliage, cast shadows, needles "
        "covering branches, masks with a segmenter's errors both ways; classic: the scene before it (thick 94-117 mm "
        "branches against the sky, masks grown outward only), to reproduce earlier numbers",
    )
    scale: float = Field(1.0, ge=0.05, le=1.0, description="image size and intrinsics x scale (1 = 1920x1080, fx 1120)")
    reference_width: int | None = ReferenceWidth
    supersample: OddWindow = Field(3, le=7, description="odd sub-pixel rays per axis (anti-aliasing)")
    noise_sigma: float = Field(2.0, ge=0.0, le=50.0, description="sensor noise (8-bit levels)")
    lighting: Literal["sun", "overcast", "low_sun", "backlit"] = Field(
        "sun", description="sun behind the camera; overcast; a low sun from the side; the sun behind the branches (no cast shadows)"
    )
    distance_factor: float = Field(
        1.0,
        ge=0.25,
        le=8.0,
        description="the camera moved back along its axis until the branches' median depth is this factor times the "
        "layout's (1: branches at 1-2 m; 2: twice as deep, about 3-3.6 m), the same branches seen smaller",
    )
    n_thick: int = Field(5, ge=0, le=12, description="thick target branches")
    n_thin: int = Field(2, ge=0, le=12, description="thin target branches (under 30 px wide at full scale)")
    n_foliage: int = Field(4, ge=0, le=40, description="needle clumps touching target branches")
    min_depth_mm: float | None = Field(
        None,
        gt=0,
        description="the nearest depth the matcher searches for (mm); default 800 mm, moved in proportion to the "
        "scene's nearest surface with distance_factor",
    )
    frames: int | None = Field(None, ge=1, le=100_000, description="this many frames, seeds seed, seed+1, ...")

    def unit_scales(self) -> dict[str, float] | None:
        """This frame's pixels per reference pixel (see :mod:`dagpipe.model.units`)."""
        return pixel_scales(_scene_width(self.scale), self.reference_width)

    def dataset_frames(self) -> list[tuple[str, dict[str, object]]] | None:
        """One frame per seed (see :mod:`dagpipe.model.dataset`), or None for one scene."""
        if self.frames is None:
            return None
        return [(f"seed{self.seed + i}", {"frames": None, "seed": self.seed + i}) for i in range(self.frames)]


@stage("synthetic_scene", outputs={"pair": StereoPair, "truth": SceneTruth})
def synthetic_scene(config: SyntheticSceneConfig) -> dict[str, object]:
    """A Radiata-pine-like forestry scene ray-traced for the paper's ZED Mini camera, with exact truth.

    1920x1080, fx = fy = 1120 px, B = 63 mm (times ``scale``),
    deterministic from ``seed``: tapered, curved, textured branches at 1-2 m
    crossing each other, needle clumps, other trees' stems and distant
    trees, sky, anti-aliased silhouettes and sensor noise. ``layout:
    pruner`` (the default) is a pruner's view: branches of the pruning
    range (20-50 mm, one in five 55-90 mm; twigs 10-18 mm), "thin" those
    under 30 px (what V2's erosion deletes), needle clumps that cover parts
    of them, needle masses behind, cast shadows, and segmenter masks with
    errors both ways, each mapped to its truth (a twig missed, two crossing
    branches merged, a tip missing, a branch split, a shadow and a trunk
    patch as confident false positives, beside the outward growth);
    ``classic`` is the scene before it (thick branches 94-117 mm against the
    sky, masks grown outward only), to reproduce earlier numbers. The
    conditions a benchmark varies are fields: ``lighting``,
    ``distance_factor`` (the camera moved back: the distance band), ``n_thick``/``n_thin`` (density
    and thickness mix), ``n_foliage`` and ``noise_sigma``; each has its own
    exact truth, and ``seed`` varies the layout within a condition. The
    ``truth`` holds depth, disparity, instance masks, branch geometry and
    the scene's SAM-like masks (for the ``scene_masks`` stage).
    """
    from stages.samples._scene import render_forest_scene  # lazy, for start-up: stages.samples._scene

    try:
        scene = render_forest_scene(
            seed=config.seed,
            scale=config.scale,
            supersample=config.supersample,
            noise_sigma=config.noise_sigma,
            n_thick=config.n_thick,
            n_thin=config.n_thin,
            n_foliage=config.n_foliage,
            lighting=config.lighting,
            distance_factor=config.distance_factor,
            layout=config.layout,
        )
    except ValueError as exc:
        field = next((f for f in ("supersample", "n_thick", "distance_factor") if f in str(exc)), "scale")
        raise InputError(str(exc), field=field) from None
    min_depth = config.min_depth_mm
    if min_depth is None:
        min_depth = _DEFAULT_MIN_DEPTH_MM
        if config.distance_factor != 1.0:  # every depth moves with the camera: the bound in proportion to the nearest
            from stages.samples._scene import camera_shift_mm, forest_layout, nearest_depth_mm  # lazy, for start-up: stages.samples._scene

            layout = forest_layout(
                config.seed, layout=config.layout, n_thick=config.n_thick, n_thin=config.n_thin, n_foliage=config.n_foliage
            )
            nearest = nearest_depth_mm(layout)
            min_depth *= (nearest + camera_shift_mm(layout, config.distance_factor)) / nearest
    return _scene_outputs(scene, f"synthetic-{config.seed}", min_depth)


def _scene_outputs(scene, name: str, min_depth_mm: float) -> dict[str, object]:
    """A rendered :class:`~stages.samples._scene.ForestScene` as the pipeline's pair and truth."""
    calib = Calibration(**{k: float(scene.calibration[k]) for k in CALIBRATION_KEYS})
    ids = np.arange(1, len(scene.sam_masks) + 1, dtype=np.int32)
    truth = SceneTruth(
        depth_mm=scene.depth_mm,
        disparity=scene.disparity,
        instance_masks=scene.instance_masks,
        branches=scene.branches,
        calibration=calib,
        proposals=MaskSet(scene.sam_masks, scene.sam_scores.astype(np.float32), ids, "tree branch (simulated SAM)"),
        proposal_instance=scene.sam_ids.astype(np.int32),
        proposal_errors=tuple(scene.sam_errors),
    )
    pair = StereoPair(scene.left, scene.right, calib, name, _max_disparity(calib, min_depth_mm))
    return {"pair": pair, "truth": truth}


class ApproachFlightConfig(Config):
    seed: int = Field(0, ge=0, description="scene seed (the same tree in every frame)")
    layout: Literal["pruner", "classic"] = Field(
        "pruner",
        description="as synthetic_scene's; pruner: branches of 10-50 mm (a few thicker) before other stems and foliage, cast shadows, needles "
        "covering branches, masks with a segmenter's errors both ways; classic: the scene before it (thick 94-117 mm "
        "branches against the sky, masks grown outward only), to reproduce earlier numbers",
    )
    scale: float = Field(0.5, ge=0.05, le=1.0, description="image size and intrinsics x scale (1 = 1920x1080, fx 1120)")
    reference_width: int | None = ReferenceWidth
    supersample: OddWindow = Field(3, le=7, description="odd sub-pixel rays per axis (anti-aliasing)")
    noise_sigma: float = Field(2.0, ge=0.0, le=50.0, description="sensor noise (8-bit levels), drawn anew each frame")
    lighting: Literal["sun", "overcast", "low_sun", "backlit"] = Field("sun", description="as synthetic_scene's")
    n_thick: int = Field(5, ge=1, le=12, description="thick target branches")
    n_thin: int = Field(2, ge=0, le=12, description="thin target branches")
    n_foliage: int = Field(4, ge=0, le=40, description="needle clumps touching target branches")
    start_mm: float = Field(3000.0, gt=0, le=20000, description="distance to the target's aim point at the first frame")
    end_mm: float = Field(800.0, gt=200, description="distance at the last frame (or just beyond it)")
    speed_mm_s: float = Field(500.0, gt=0, le=20000, description="approach speed")
    rate_hz: float = Field(10.0, gt=0, le=240, description="camera frame rate")
    jitter_mm: float = Field(15.0, ge=0, le=500, description="RMS position wobble per axis (smooth, 0.3-2.5 Hz)")
    jitter_deg: float = Field(1.0, ge=0, le=20, description="RMS attitude wobble per axis")
    target: int | None = Field(None, ge=0, description="the branch flown toward (truth id); None: the nearest thick one")
    min_depth_mm: float | None = Field(None, gt=0, description="nearest depth the matcher searches for; default 0.6 x end_mm")
    frame: int | None = Field(None, ge=0, description="one frame of the flight; None: the whole flight, a frame each")

    @model_validator(mode="after")
    def _approach(self) -> "ApproachFlightConfig":
        if self.end_mm >= self.start_mm:
            raise ValueError(f"end_mm ({self.end_mm}) must be less than start_mm ({self.start_mm}): the flight approaches")
        return self

    def unit_scales(self) -> dict[str, float] | None:
        """This frame's pixels per reference pixel (see :mod:`dagpipe.model.units`)."""
        return pixel_scales(_scene_width(self.scale), self.reference_width)

    @property
    def plan(self):
        from stages.samples._flight import ApproachPlan  # lazy, for start-up: stages.samples._flight

        return ApproachPlan(
            self.start_mm, self.end_mm, self.speed_mm_s, self.rate_hz, self.jitter_mm, self.jitter_deg, self.target, self.seed
        )

    def dataset_frames(self) -> list[tuple[str, dict[str, object]]] | None:
        """One frame per camera frame of the flight (``t000``, ``t001``, ...), or None for one ``frame``."""
        if self.frame is not None:
            return None
        from stages.samples._flight import frame_count  # lazy, for start-up: stages.samples._flight

        count = frame_count(self.plan)
        width = max(3, len(str(count - 1)))
        return [(f"t{i:0{width}d}", {"frame": i}) for i in range(count)]


@stage("approach_flight", outputs={"pair": StereoPair, "truth": SceneTruth, "pose": CameraPose})
def approach_flight(config: ApproachFlightConfig) -> dict[str, object]:
    """A UAV's approach to a target branch of the synthetic scene, a frame per camera frame, with exact truth and poses.

    The tree is the ``synthetic_scene`` of ``seed`` (the same in every
    frame); the camera flies from ``start_mm`` to ``end_mm`` from the
    target branch's aim point at ``speed_mm_s``, looking at it, at
    ``rate_hz``, with smooth position and attitude jitter
    (:mod:`stages.samples._flight`). Each frame has its own sensor noise and
    SAM-like masks (ids shuffled anew, as a segmenter run per frame gives
    them), exact depth and instance masks in that frame's camera, the
    branches' axes in that camera (``truth.branches[k]["target"]`` marks the
    target), and the camera's pose in the world (the unmoved camera's
    frame of the scene).
    """
    from stages.samples._flight import flight_poses, frame_count  # lazy, for start-up: stages.samples._flight
    from stages.samples._scene import forest_layout, render_forest_scene

    plan = config.plan
    if config.frame is None or config.frame >= frame_count(plan):
        raise InputError(
            f"the flight has {frame_count(plan)} frames (0 to {frame_count(plan) - 1}), got frame {config.frame}", field="frame"
        )
    counts: dict[str, Any] = dict(n_thick=config.n_thick, n_thin=config.n_thin, n_foliage=config.n_foliage, layout=config.layout)
    try:
        target, _, poses = flight_poses(forest_layout(config.seed, **counts), plan)
    except ValueError as exc:
        raise InputError(str(exc), field="target") from None
    pose = poses[config.frame]
    scene = render_forest_scene(
        seed=config.seed,
        scale=config.scale,
        supersample=config.supersample,
        noise_sigma=config.noise_sigma,
        lighting=config.lighting,
        pose=(pose.rotation, pose.centre),
        frame=config.frame,
        **counts,
    )
    for k, branch in enumerate(scene.branches):
        branch["target"] = k == target
    min_depth = config.min_depth_mm if config.min_depth_mm is not None else 0.6 * config.end_mm
    name = f"approach-{config.seed}-{config.frame}"
    return {
        **_scene_outputs(scene, name, min_depth),
        "pose": CameraPose(pose.time_s, pose.rotation, pose.centre, frame=str(config.frame)),
    }


# (H, W) of skimage.data.stereo_motorcycle(), Middlebury's pair downsampled 4x: known before it is read, for
# the units its graph's pixel fields convert to (the stage checks the data still has it)
_MOTORCYCLE_SHAPE = (500, 741)


class MotorcycleConfig(Config):
    scale: float = Scale
    reference_width: int | None = ReferenceWidth

    def unit_scales(self) -> dict[str, float] | None:
        """This frame's pixels per reference pixel (see :mod:`dagpipe.model.units`): 741 px wide at scale 1."""
        return pixel_scales(scaled_size(_MOTORCYCLE_SHAPE, self.scale)[1], self.reference_width)


@stage("motorcycle", outputs={"pair": StereoPair, "truth": SceneTruth})
def motorcycle(config: MotorcycleConfig) -> dict[str, object]:
    """The Middlebury 2014 Motorcycle pair shipped with scikit-image (741x500), with its calibration and truth.

    The truth is the ground-truth disparity (and depth from it) and
    objects derived from it, whose SAM-like masks (grown at their
    boundaries) are what ``scene_masks`` gives. Disparities are bounded by
    the ground truth's largest (rounded up), as Middlebury's ``ndisp``
    bounds them for its scenes.
    """
    from stages.depth.conversion import disparity_to_depth  # lazy, for start-up: scipy

    try:
        from stages.samples._motorcycle import derive_motorcycle_masks, read_motorcycle  # lazy, for start-up: scikit-image
    except ModuleNotFoundError as exc:
        if exc.name is None or exc.name.split(".")[0] != "skimage":
            raise
        raise InputError(
            f"'motorcycle' reads the pair scikit-image ships: pip install 'dagpipe[middlebury]' ({exc})", field="stage"
        ) from None

    sample = read_motorcycle()
    if sample["left"].shape[:2] != _MOTORCYCLE_SHAPE:
        raise InputError(
            f"scikit-image's Motorcycle pair is {sample['left'].shape[1]}x{sample['left'].shape[0]} px, not the "
            f"{_MOTORCYCLE_SHAPE[1]}x{_MOTORCYCLE_SHAPE[0]} px its pixel fields were converted for",
            field="scale",
        )
    calib = Calibration(**sample["calibration"])
    disparity = sample["gt_disparity"]
    masks, scores, truth_masks = derive_motorcycle_masks(disparity, sample["left"])
    ids = np.arange(1, len(masks) + 1, dtype=np.int32)
    truth: GroundTruth | None = SceneTruth(
        depth_mm=disparity_to_depth(disparity, calib),
        disparity=disparity,
        instance_masks=truth_masks,
        branches=[{"id": int(i), "thin": False} for i in ids],
        calibration=calib,
        proposals=MaskSet(masks, scores, ids, "objects derived from ground truth"),
        proposal_instance=np.arange(len(masks), dtype=np.int32),
    )
    pair = StereoPair(sample["left"], sample["right"], calib, "motorcycle", float(math.ceil(np.nanmax(disparity))))
    pair, truth = _scaled(pair, truth, config.scale)
    return {"pair": pair, "truth": truth}


class StereoFilesConfig(Config):
    left: InputFile = Field(None, description="left image file (rectified)")
    right: InputFile = Field(None, description="right image file (rectified)")
    calibration: InputFile = Field(
        None,
        description="calibration file: Middlebury calib.txt, KITTI calib_cam_to_cam.txt, or YAML/JSON with "
        "fx, fy, cx, cy, baseline_mm[, doffs, width, height]",
    )
    fx: float | None = Field(None, gt=0, description="focal length x (px), instead of a calibration file")
    fy: float | None = Field(None, gt=0, description="focal length y (px); default fx")
    cx: float | None = Field(None, description="principal point x (px)")
    cy: float | None = Field(None, description="principal point y (px)")
    baseline_mm: float | None = Field(None, gt=0, description="stereo baseline (mm)")
    doffs: float = Field(0.0, description="principal point x difference right - left (px)")
    scale_calibration: bool = Field(
        False, description="a calibration for other-sized images (its width/height): scale it to these images instead of refusing"
    )
    check_units: bool = Field(
        True,
        description="refuse a baseline under 5 mm or a focal length under a tenth of the image width (metres or mm where mm or px are meant)",
    )
    scale: float = Scale
    reference_width: int | None = ReferenceWidth
    min_depth_mm: float | None = MinDepth
    allow_gray: bool = Field(False, description="accept grayscale images (as three equal channels)")
    check_order: bool = Field(True, description="refuse a pair whose left and right images look swapped")
    truth_disparity: FrameFile = Field(
        None, description="ground-truth disparity of the left image: Middlebury .pfm, KITTI 16-bit .png, float .tif/.tiff or .npy"
    )
    truth_nonocc: FrameFile = Field(
        None, description="its non-occluded pixels: Middlebury mask0nocc.png (255) or a KITTI disp_noc 16-bit .png"
    )
    truth_masks: FrameFile = Field(
        None, description="true instance masks (any masks file), for contamination and recall; in a dataset: a path with {frame}"
    )
    truth_ignore_labels: list[int] | None = Field(
        None, description="label PNG values of truth_masks that are not instances (as masks_from_file's ignore_labels)"
    )
    dataset: InputFile = Field(
        None,
        description="many frames: a Middlebury scene folder (or a folder of them), a KITTI 2015 folder, a folder of "
        "pairs named by left_pattern/right_pattern, or a list file with 'LEFT RIGHT [NAME]' per line",
    )
    left_pattern: str = Field("{frame}_left.png", description="dataset folder: left image path, {frame} is the frame name")
    right_pattern: str = Field("{frame}_right.png", description="dataset folder: right image path of the same frame")
    frame_glob: str = Field("*", description="dataset folder: the frame names to take (a glob)")
    frames: int | None = Field(None, ge=1, le=100_000, description="at most this many frames of the dataset")
    arriving: bool = Field(
        False, description="dataset folder: being written as it is read (--follow): a frame without its right image yet ends the list"
    )
    pose: FrameFile = Field(
        None,
        description="the frame's camera pose: a text file of 'tx ty tz qx qy qz qw' (TUM order: metres, the world-from-camera "
        "rotation as a quaternion), optionally a time stamp (s) first; in a dataset a path with {frame}",
    )
    trajectory: InputFile = Field(
        None,
        description="dataset: the flight's poses in one TUM trajectory file ('time tx ty tz qx qy qz qw' per line), each "
        "frame's found by its name as its time stamp; it may grow as frames arrive",
    )
    trajectory_tolerance_s: float = Field(
        0.02, gt=0, description="a frame's pose is interpolated between poses at most twice this apart, or is the nearest within this"
    )
    pose_values: list[float] | None = Field(
        None, description="the frame's pose as numbers '[time] tx ty tz qx qy qz qw' (a dataset sets it from 'trajectory')"
    )

    def unit_scales(self) -> dict[str, float] | None:
        """This frame's pixels per reference pixel (see :mod:`dagpipe.model.units`), from the left image's header:
        None for a dataset (each frame tells its own) or an image whose size its header does not give."""
        if self.reference_width is None:
            return pixel_scales(None, None)
        if not self.left or self.dataset is not None:
            return None

        size = image_header_size(self.left)
        if size is None or size[0] * size[1] > MAX_IMAGE_PIXELS:
            return None  # the image reader says what is wrong with the file when the stage runs
        return pixel_scales(scaled_size((size[1], size[0]), self.scale)[1], self.reference_width)

    def dataset_follow(self, directory: str) -> dict[str, object]:
        """Read the frames of ``directory`` as a camera writes them (see ``arriving``)."""
        return {"dataset": directory, "arriving": True}

    def dataset_frames(self) -> list[tuple[str, dict[str, object]]] | None:
        """One ``(name, config updates)`` per frame of ``dataset`` (see :mod:`dagpipe.model.dataset`), or None.

        Folder frames are found by globbing ``left_pattern`` with ``{frame}``
        replaced by ``frame_glob`` and taken in natural order of their names
        (frame2 before frame10); every left image needs its right image.
        Middlebury and KITTI folders are recognised when the patterns are
        the defaults; their frames bring their own calibration and truth,
        which the config then must not set as well.
        """
        if self.pose is not None and (self.trajectory is not None or self.pose_values is not None):
            raise InputError("give a frame's pose once: a 'pose' file, a 'trajectory' or 'pose_values'", field="pose")
        if self.dataset is not None and self.pose_values is not None:
            raise InputError(
                "'pose_values' is one frame's pose: a dataset's come from a 'trajectory' or 'pose' files with {frame}", field="pose_values"
            )
        if self.dataset is None:
            if self.frames is not None:
                raise InputError("'frames' caps a 'dataset'; give the dataset", field="frames")
            if self.trajectory is not None:
                raise InputError(
                    "a 'trajectory' holds a dataset's poses; give the dataset (one pair: 'pose' or 'pose_values')", field="trajectory"
                )
            return None

        if self.left or self.right:
            raise InputError("give a 'dataset' or 'left'/'right' images, not both", field="dataset")
        patterns = {"left_pattern", "right_pattern"} & self.model_fields_set
        frames = dataset_frames(
            self.dataset, self.left_pattern, self.right_pattern, self.frame_glob, layouts=not patterns, arriving=self.arriving
        )[: self.frames]
        poses: list[list[float] | None] = [None] * len(frames)
        if self.trajectory is not None:
            # each frame's own pose goes into its config: its key is its pose, not the whole (growing) file
            found = trajectory_poses(
                read_trajectory(self.trajectory, arriving=self.arriving),
                [f.name for f in frames],
                self.trajectory_tolerance_s,
                path=self.trajectory,
                arriving=self.arriving,
            )
            frames, poses = frames[: len(found)], list(found)
        result = []
        for frame, pose in zip(frames, poses):
            updates: dict[str, object] = {
                "dataset": None,
                "frames": None,
                "arriving": False,
                "left": str(frame.left),
                "right": str(frame.right),
                # the per-frame config holds the frame's pose, not how it was found in the file
                "trajectory": None,
                "trajectory_tolerance_s": type(self).model_fields["trajectory_tolerance_s"].default,
                "pose_values": pose,
            }
            for name in ("calibration", "truth_disparity", "truth_nonocc"):
                found = getattr(frame, name)
                if found is None:
                    continue
                if getattr(self, name) is not None:
                    raise InputError(
                        f"the dataset's frames bring their own '{found.name}' (frame '{frame.name}'); remove '{name}'",
                        field=name,
                        file=str(found),
                    )
                updates[name] = str(found)
            result.append((frame.name, updates))
        return result


def _file_calibration(config: StereoFilesConfig, image_size: tuple[int, int]) -> tuple[Calibration, float | None]:
    """The calibration for images of ``image_size`` (W, H), and Middlebury's ndisp when the file has it."""
    if config.calibration:
        values: dict[str, Any] = read_calibration(config.calibration)
        values = fit_calibration(
            values,
            image_size,
            rescale=config.scale_calibration,
            check_units=config.check_units,
            file=config.calibration,
            field="calibration",
        )
    else:
        values = {
            "fx": config.fx,
            "fy": config.fy if config.fy is not None else config.fx,
            "cx": config.cx,
            "cy": config.cy,
            "baseline_mm": config.baseline_mm,
            "doffs": config.doffs,
        }
        for key in CALIBRATION_KEYS:
            if values[key] is None:
                raise InputError(f"give '{key}' (or a 'calibration' file)", field=key)
        check_calibration(values)
        values = fit_calibration(values, image_size, check_units=config.check_units)
    return Calibration(**{k: float(values[k]) for k in CALIBRATION_KEYS}), values.get("ndisp")


def _check_size(what: np.ndarray, shape: tuple[int, int], *, field: str, file: str) -> None:
    if what.shape[-2:] != tuple(shape):
        raise InputError(
            f"the file is {what.shape[-1]}x{what.shape[-2]} px but the images are {shape[1]}x{shape[0]} px; give the truth of these images",
            field=field,
            file=file,
        )


def _file_truth(config: StereoFilesConfig, calib: Calibration, shape: tuple[int, int]) -> GroundTruth | None:
    """The ground truth the config's truth files give, at the images' size (None without any)."""
    from stages.depth.conversion import disparity_to_depth  # lazy, for start-up: pycocotools
    from stages.io._mask_files import read_masks  # lazy, for start-up: pycocotools

    if config.truth_disparity is None:
        if config.truth_nonocc is not None:
            raise InputError("a non-occlusion mask needs the truth disparity it belongs to (truth_disparity)", field="truth_nonocc")
        if config.truth_masks is None:
            return None
        disparity = np.full(shape, np.nan, np.float32)
    else:
        disparity = read_disparity_file(config.truth_disparity, field="truth_disparity")
        _check_size(disparity, shape, field="truth_disparity", file=config.truth_disparity)
        largest = float(np.nanmax(disparity)) if np.isfinite(disparity).any() else 0.0
        if largest >= shape[1]:
            raise InputError(
                f"the truth holds disparities up to {largest:.6g} px, beyond the images' width ({shape[1]} px): "
                "is it a depth map? give the disparity map (px) of the left image",
                field="truth_disparity",
                file=config.truth_disparity,
            )
    nonocc = None
    if config.truth_nonocc is not None:
        nonocc = read_nonocc(config.truth_nonocc, field="truth_nonocc")
        _check_size(nonocc, shape, field="truth_nonocc", file=config.truth_nonocc)
    instances, ids = np.zeros((0, *shape), bool), np.zeros(0, np.int32)
    if config.truth_masks is not None:
        ignore = None if config.truth_ignore_labels is None else tuple(config.truth_ignore_labels)
        instances, _, ids = read_masks(config.truth_masks, image_shape=shape, ignore_labels=ignore, labels_field="truth_ignore_labels")
    return GroundTruth(
        depth_mm=disparity_to_depth(disparity, calib),
        disparity=disparity,
        instance_masks=instances,
        branches=[{"id": int(i), "thin": False} for i in ids],
        calibration=calib,
        nonocc=nonocc,
    )


def _check_order(pair: StereoPair, config: StereoFilesConfig) -> None:
    """Refuse a pair whose disparities come out mostly negative (see :func:`disparity_signs`): swapped images."""
    positive, negative = disparity_signs(pair.left, pair.right, max_disparity=max(16.0, pair.max_disparity or 0.0))
    if negative >= 0.5 and negative > 2.0 * positive:
        raise InputError(
            f"the left and right images look swapped: {negative:.0%} of the matched pixels have negative "
            f"disparities (the right view's point lies to the right), {positive:.0%} positive. Exchange "
            "'left' and 'right' (or set check_order: false if the pair is right as it is)",
            field="left",
            file=config.left,
        )


@stage("stereo_files", outputs={"pair": StereoPair, "truth": GroundTruth | None, "pose": CameraPose | None})
def stereo_files(config: StereoFilesConfig) -> dict[str, object]:
    """A rectified pair from image files, with its calibration and, when given, its ground truth.

    The calibration comes from ``calibration`` or the ``fx, fy, cx, cy,
    baseline_mm, doffs`` fields and is checked against the images' size
    when it states one. ``scale`` resizes the images, the calibration and
    the truth together. The disparities the scene can hold are bounded by
    ``min_depth_mm`` if given, else by a Middlebury calibration's ``ndisp``,
    else by the paper's working range (nothing nearer than 800 mm):
    :math:`d_{max} = f_x B / Z_{min} - d_\\mathrm{offs}`. The pair is
    refused when it looks swapped (``check_order``). ``truth`` is None
    unless truth files are given (``truth_disparity``, ``truth_nonocc``,
    ``truth_masks``). ``pose`` is the camera's pose when a ``pose`` file,
    ``pose_values`` or (in a dataset) a ``trajectory`` give it
    (:mod:`stages.io._poses`), else None.
    """
    if not config.left or not config.right:
        missing = "left" if not config.left else "right"
        raise InputError("give both 'left' and 'right' image files (or a 'dataset')", field=missing)
    left = read_image(config.left, field="left", allow_gray=config.allow_gray)
    right = read_image(config.right, field="right", allow_gray=config.allow_gray)
    check_pair(left, right, left_file=config.left, right_file=config.right)
    shape = left.shape[:2]
    calib, ndisp = _file_calibration(config, (shape[1], shape[0]))
    if config.min_depth_mm is not None or ndisp is None:
        max_disparity = _max_disparity(calib, config.min_depth_mm or _DEFAULT_MIN_DEPTH_MM)
    else:
        max_disparity = float(ndisp)
    pair = StereoPair(left, right, calib, Path(config.left).name, max_disparity)
    truth = _file_truth(config, calib, shape)
    pair, truth = _scaled(pair, truth, config.scale)
    if config.check_order:
        _check_order(pair, config)

    name = Path(config.left).name
    pose = (
        read_pose(config.pose, name)
        if config.pose
        else pose_of(config.pose_values, name, field="pose_values")
        if config.pose_values
        else None
    )
    return {"pair": pair, "truth": truth, "pose": pose}
