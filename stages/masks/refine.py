"""Mask refinement stages of V2-V4 (thin wrappers over the maths of :mod:`stages.masks`: erosion, colour, components, overlap).

Every stage keeps the mask count and ids: a mask that refinement empties
stays as an empty mask, so versions can be compared branch by branch.
"""

from __future__ import annotations

import logging
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field

from dagpipe import Config, stage
from dagpipe.errors import InputError
from stages._config import PX_RADIUS, Fraction, PixelArea, PixelRadius
from stages._validate import check_size
from stages.masks import _colour, _components, _crops, _erosion, _overlap
from stages.types import MaskSet, StereoPair

log = logging.getLogger(__name__)

# The paper does not say what lies beyond the image; its tools (OpenCV's erosion, scipy's distance
# transform) take a mask that touches the edge to go on beyond it. "background" strips an r_e band
# off every branch that leaves the picture.
FrameEdge = Annotated[
    Literal["open", "background"],
    Field(
        description="beyond the image: 'open' (the branch goes on, as OpenCV and scipy assume) or 'background' "
        "(a branch leaving the picture is eroded from the frame edge too)"
    ),
]


def _check_frame(masks: MaskSet, stereo: StereoPair) -> None:
    check_size(masks.masks.shape, stereo.shape, what="the masks are", against="the images are", field="masks")


_LAB_MEMO: dict[str, np.ndarray] = {}


def _lab(image: np.ndarray) -> np.ndarray:
    """CIELAB of the left image, read-only. Both V4 colour stages of a run convert the same
    image; the conversion (tens of ms at 1080p) is remembered by a digest of the image's
    bytes (about 1 ms), so the memo holds whatever array object carries that content."""
    import xxhash  # lazy, for start-up: xxhash

    data = np.ascontiguousarray(image)
    key = f"{data.shape}|{data.dtype.str}|{xxhash.xxh3_128_hexdigest(data.data)}"
    if key not in _LAB_MEMO:
        lab = _colour.rgb_to_lab(data)
        lab.flags.writeable = False
        _LAB_MEMO.clear()  # one image at a time: a run goes frame by frame
        _LAB_MEMO[key] = lab
    return _LAB_MEMO[key]


def _per_mask(masks: MaskSet, fn) -> MaskSet:
    refined = np.zeros_like(masks.masks)
    for k, mask in enumerate(masks.masks):
        refined[k] = fn(mask)
    return masks.replace(refined)


class ErodeConfig(Config):
    radius: PixelRadius = Field(15, ge=1, le=200, description="r_e: radius of the elliptical structuring element (px)")
    fallback: Annotated[list[int] | None, PX_RADIUS] = Field(
        None, description="radii tried when erosion empties a mask (px); default r_e/2, r_e/4, 3, 1 of the frame's r_e"
    )
    frame_edge: FrameEdge = "open"


@stage("erode", outputs={"masks": MaskSet})
def erode(config: ErodeConfig, masks: MaskSet) -> MaskSet:
    """V2: M ⊖ E_{r_e}, falling back to smaller radii when the mask would vanish.

    Pixel fields are reference pixels (see ``reference_width`` of the
    source), rounded to whole pixels, halves up: r_e = 15 erodes 8 px of a
    half-size frame. The default fallback is computed from that converted
    r_e, with the paper's floors 3 and 1 as they are (a radius under 1 px
    erodes nothing).
    """
    return _per_mask(masks, lambda m: _erosion.erode(m, radius=config.radius, fallback=config.fallback, frame_edge=config.frame_edge)[0])


class SkeletonErodeConfig(Config):
    radius: PixelRadius = Field(15, ge=0, le=200, description="r_e: keep pixels with distance transform D >= r_e (px)")
    skeleton_radius: Annotated[int | None, PX_RADIUS] = Field(
        None, ge=1, le=100, description="r_s: radius of the skeleton's elliptical dilation (px); default max(min_skeleton_radius, r_e/4)"
    )
    min_skeleton_radius: PixelRadius = Field(3, ge=1, le=100, description="the paper's 3 px in r_s = max(3, r_e/4) (px)")
    frame_edge: FrameEdge = "open"


@stage("skeleton_erode", outputs={"masks": MaskSet})
def skeleton_erode(config: SkeletonErodeConfig, masks: MaskSet) -> MaskSet:
    """V3 / V4 stage 1: (M_dist ∪ dilate(skeleton_Lee(M), r_s)) ∩ M.

    Pixel fields are reference pixels (see ``reference_width`` of the
    source), rounded to whole pixels, halves up: at half size r_e = 15 is
    8 px and the paper's floor of r_s = max(3, r_e/4) is 2 px (1.5), so r_s
    is 2 px and the widened skeleton keeps its width relative to the
    branch. The floor is a field of its own, converted as a pixel field:
    with r_e pinned in the frame's pixels (``radius: 8px``), r_s follows it.
    """
    return _per_mask(
        masks,
        lambda m: _erosion.skeleton_erode(
            m,
            radius=config.radius,
            skeleton_radius=config.skeleton_radius,
            min_skeleton_radius=config.min_skeleton_radius,
            frame_edge=config.frame_edge,
        ),
    )


class ColorModelConfig(Config):
    core_radius: PixelRadius = Field(25, ge=0, le=500, description="r_c: core = pixels with distance transform D >= r_c (px)")
    min_core_pixels: PixelArea = Field(
        100, ge=1, description="r_c shrinks until the core has this many pixels (an area: x scale^2 at another size)"
    )
    eps: float = Field(1e-3, ge=0.0, description="epsilon: regularisation added to the colour covariance")
    frame_edge: FrameEdge = "open"


class ColorValidateConfig(ColorModelConfig):
    tau_m: float = Field(3.5, gt=0.0, description="tau_M: reject pixels with Mahalanobis distance above this")
    core_from: Literal["original", "input"] = Field(
        "original",
        description="mask whose core D >= r_c builds the colour model: the 'original' input (the segmenter's M_k, "
        "the paper's reading) or the mask being validated ('input', the skeleton-eroded one in V4)",
    )
    warn_rejected: Fraction = Field(
        0.5,
        description="warn when colour validation rejects more than this fraction of a mask: its core has likely modelled another object",
    )


@stage("color_validate", outputs={"masks": MaskSet}, pinned=("original",))
def color_validate(config: ColorValidateConfig, masks: MaskSet, stereo: StereoPair, original: MaskSet | None = None) -> MaskSet:
    """V4 stage 2: LAB Mahalanobis colour validation, d_M > tau_M rejected.

    The colour model (mean and covariance + εI of CIELAB over the core
    D >= r_c) comes by default from the ``original`` input's mask of the
    same id: the paper computes "the distance transform of M_k", and M_k is
    its name for the segmenter's mask (Eqs. dist_erosion-skel_union erode
    M_k into M_k^skel). ``core_from: input`` takes the core from the mask
    being validated instead; after a 15 px erosion its core lies about
    40 px inside the real edge, so the model sees only the centre of the
    branch and rejects more of a shaded one.
    """
    _check_frame(masks, stereo)
    lab = _lab(stereo.left)
    sources = {}
    if config.core_from == "original":
        if original is None:
            raise InputError(
                "core_from is 'original' but no 'original' input is connected: wire the segmenter's masks "
                "(inputs: {original: score_filter}) or set core_from: input",
                field="core_from",
            )
        check_size(
            original.masks.shape, masks.masks.shape, what="the 'original' masks are", against="the masks validated are", field="core_from"
        )
        sources = {int(i): m for i, m in zip(original.ids, original.masks)}
        missing = sorted(set(masks.ids.tolist()) - set(sources))
        if missing:
            raise InputError(
                f"the 'original' masks have no mask with id {', '.join(map(str, missing))}: wire the masks these were refined from",
                field="core_from",
            )
        # refinement only removes pixels: a mask reaching outside its 'original' was not refined from it, and its
        # colour model would come from another object
        outside = [int(i) for i, m in zip(masks.ids, masks.masks) if (m & ~sources[int(i)]).any()]
        if outside:
            raise InputError(
                f"mask {', '.join(map(str, outside))} has pixels outside the 'original' mask of its id: wire the masks "
                "these were refined from (inputs: {original: score_filter}), or set core_from: input",
                field="core_from",
            )
    kwargs: dict[str, Any] = dict(
        core_radius=config.core_radius,
        min_core_pixels=config.min_core_pixels,
        tau_m=config.tau_m,
        eps=config.eps,
        frame_edge=config.frame_edge,
    )
    refined = np.zeros_like(masks.masks)
    for k, (branch_id, mask) in enumerate(zip(masks.ids, masks.masks)):
        refined[k] = _colour.color_validate(mask, lab, core_source=sources.get(int(branch_id)), **kwargs)[0]
        before, after = np.count_nonzero(mask), np.count_nonzero(refined[k])
        if before and 1 - after / before > config.warn_rejected:
            # A mask that is mostly another object (leaves, sky) gives that object's colours to the core,
            # and the branch itself is what gets rejected: the numbers that follow describe the wrong thing.
            log.warning(
                "colour validation rejected %.0f%% of mask %d (%d of %d px): its core (from the '%s' mask) may model "
                "another object than the branch; check the mask, or try core_from: %s",
                100 * (1 - after / before),
                int(branch_id),
                before - after,
                before,
                config.core_from,
                "input" if config.core_from == "original" else "original",
            )
    return masks.replace(refined)


class ComponentCleanConfig(Config):
    min_fraction: Fraction = Field(0.01, description="drop components smaller than this fraction of the largest")
    connectivity: Literal[4, 8] = 8


@stage("component_clean", outputs={"masks": MaskSet})
def component_clean(config: ComponentCleanConfig, masks: MaskSet) -> MaskSet:
    """V4 stage 3: keep connected components with |R_j| >= 1% of the largest."""
    return _per_mask(masks, lambda m: _components.component_clean(m, min_fraction=config.min_fraction, connectivity=config.connectivity))


@stage("overlap_resolve", outputs={"masks": MaskSet})
def overlap_resolve(config: ColorModelConfig, masks: MaskSet, stereo: StereoPair) -> MaskSet:
    """V4 stage 4: a pixel claimed by several masks goes to the smallest d_M.

    Each branch's colour model is fitted on the core of its mask as it
    arrives here (after cleaning), with the same core and ε rules as
    ``color_validate``.
    """
    _check_frame(masks, stereo)
    if len(masks) < 2:
        return masks
    lab = _lab(stereo.left)
    models: list[_colour.ColorModel | None] = []
    for mask in masks.masks:
        box = _crops.mask_bbox(mask)
        if box is None:
            models.append(None)
            continue
        core = _colour.core_region(mask, core_radius=config.core_radius, min_pixels=config.min_core_pixels, frame_edge=config.frame_edge)[
            0
        ][box]
        models.append(_colour.fit_color_model(lab[box], core, eps=config.eps))
    return masks.replace(_overlap.overlap_resolve(masks.masks, lab, models))
