"""Judging a version's depth without ground truth: each branch's depth error estimated from the pair itself.

Two stages. ``photometric_depth`` matches each segmenter mask's pixels into the right image with windows
restricted to the mask (:mod:`stages.metrics._matching`), once per frame for every version; where the match
is sure it gives a reference depth, independent of the version's refinement. ``branch_quality`` compares a
version's depth with it, and with the branch's own shape where there is no sure match, and estimates each
branch's mean absolute depth error in mm over every pixel it kept: ``est_mask_mae_mm``, what
``gt_mask_mae_mm`` measures against a truth over the same pixels. How far the estimate agrees with it, and
with ``gt_branch_mae_mm`` (the true branch's pixels only), is measured by ``benchmarks/bench_quality.py``.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from pydantic import Field

from dagpipe import Config, stage
from dagpipe.errors import InputError
from stages._config import Fraction, PixelArea, PixelLength, PixelRadius, PixelWindow
from stages._validate import check_size
from stages.depth.conversion import branch_crops, disparity_to_depth, unmatched_band
from stages.metrics._quality import PixelErrors, axis_profile, estimate_branch, frame_gain, pixel_errors, robust_spread
from stages.types import Box, BranchDepths, BranchQuality, Disparity, MaskSet, PhotometricReference, QualityRecord, StereoPair

__all__ = ["BranchQualityConfig", "PhotometricDepthConfig", "branch_quality", "photometric_depth"]

log = logging.getLogger(__name__)

_AT_PAIR = "; give them at the pair's resolution"


class PhotometricDepthConfig(Config):
    window: PixelWindow = Field(17, description="side of the matching window; only the mask's pixels in it count (px)")
    tile: PixelLength = Field(64.0, ge=8, description="masks are matched in tiles this wide, each over its own search (px)")
    search_margin: PixelLength = Field(
        16.0,
        gt=0,
        description="a tile's search: its pixels' 5th to 95th percentile of the matched disparity, widened by this (px)",
    )
    min_zncc: float = Field(0.95, gt=0, le=1, description="a sure match: its ZNCC at least this ...")
    min_peak_gap: float = Field(0.05, ge=0, le=2, description="... and this far above the best ZNCC away from it")
    peak_exclusion: PixelRadius = Field(4, ge=1, description="'away': more than this many disparities from the best (px)")
    profile_bin: PixelLength = Field(
        20.0, gt=0, description="length of the pieces along a mask its sure matches' profile is a median of (px; at least 1 px is used)"
    )
    max_profile_residual: PixelLength = Field(
        4.0, gt=0, description="a sure match is kept within this of its mask's profile of sure matches (px of disparity)"
    )


def _search(disparity: np.ndarray, upper: int, margin: float) -> tuple[int, int] | None:
    """A tile's search range: its disparities' 5th-95th percentile widened by ``margin``, within 0..upper
    (all of it when fewer than 10 of its pixels have a disparity); None where that holds fewer than the
    3 disparities a peak needs."""
    known = disparity[np.isfinite(disparity)]
    low, high = (0, upper) if known.size < 10 else np.percentile(known, [5, 95])
    low, high = max(int(math.floor(low - margin)), 0), min(int(math.ceil(high + margin)), upper)
    return (low, high) if high - low >= 2 else None


def search_limit(stereo: StereoPair, disparity: Disparity, margin: float) -> int:
    """The largest disparity the reference searches: the larger of the source's bound and the matcher's top,
    its search's (a block matcher's), else its largest match widened by ``margin`` (a network's, which has no
    top). Never below the matcher's: a branch it found nearer than the source expected would otherwise be
    matched against a search cut short, where the best ZNCC is a false match below the true one."""
    if disparity.search is not None:
        top = disparity.search[1]
    else:
        finite = disparity.values[np.isfinite(disparity.values)]
        top = float(finite.max()) + margin if finite.size else 0.0
    return int(math.ceil(max(top, stereo.max_disparity or 0.0)))


@stage("photometric_depth", outputs={"reference": PhotometricReference}, pinned=("masks", "disparity"), measures=True)
def photometric_depth(config: PhotometricDepthConfig, stereo: StereoPair, masks: MaskSet, disparity: Disparity) -> PhotometricReference:
    """Each mask's depth where its pixels match the right image surely, by ZNCC on windows of its own pixels.

    For each pixel p of mask M_k, the ZNCC ρ(p, d) of the grey window W(p) ∩ M_k with the right image
    shifted by d (:func:`stages.metrics._matching.masked_zncc`), for d over the mask's search: the
    5th-95th percentile of the matched ``disparity`` on M_k widened by ``search_margin``, up to the larger
    of the source's largest disparity and the matcher's (the whole range for a mask with almost none). A match is sure where the best ρ is
    at least ``min_zncc``, at least ``min_peak_gap`` above the best ρ more than ``peak_exclusion``
    disparities away (no second candidate) and inside the search; its disparity is refined to a sub-pixel
    by a parabola. A false match can be sure by its peak but stands alone: the sure matches of a mask
    further than ``max_profile_residual`` from their profile along the mask (the median of each
    ``profile_bin``-long piece, :func:`stages.metrics._quality.axis_profile`), or from the 5th-95th
    percentile of them all, are dropped. The rest are
    converted to depth, Z = f·B/(d + d_offs); elsewhere the depth is NaN. Masks are matched in tiles of
    ``tile`` px, each over its own search, so a long diagonal branch costs its pixels, not its box.

    The window keeps the background beside a thin branch out of its match, where the semi-global matcher's
    square window does not; the matched disparity only sets where to search. On the benchmark's scenes the
    sure matches err by a median 0.08 px against the truth (the matcher's 0.13 px on the same pixels).
    It depends on the pair, the segmenter's masks and the matched disparity, none of which a version's
    refinement changes: one result serves every version of a frame (another matcher, another reference).
    """
    from stages.metrics._matching import masked_zncc, peaks  # lazy, for start-up: OpenCV

    for name, shape in (("masks", masks.masks.shape), ("disparity", disparity.values.shape)):
        check_size(shape, stereo.shape, what=f"the {name} are", against="the stereo pair is", field=name, fix=_AT_PAIR)
    grey_left, grey_right = _grey(stereo.left), _grey(stereo.right)
    upper = search_limit(stereo, disparity, config.search_margin)
    half = config.window // 2
    crops = branch_crops(disparity.values, masks)
    side = max(int(round(config.tile)), 1)
    depths = []
    for k, mask in enumerate(crops.masks):
        out = np.full(mask.shape, np.nan, np.float32)
        box = crops.box(k)
        for ty in range(0, mask.shape[0], side):
            for tx in range(0, mask.shape[1], side):
                part = mask[ty : ty + side, tx : tx + side]
                if not part.any():
                    continue
                tile = Box(box.y0 + ty, box.x0 + tx, box.y0 + ty + part.shape[0], box.x0 + tx + part.shape[1])
                search = _search(crops.depths[k][ty : ty + side, tx : tx + side][part], upper, config.search_margin)
                if search is None:
                    continue
                low, high = search
                found = peaks(masked_zncc(grey_left, grey_right, mask, box, tile, half, low, high), low, config.peak_exclusion)
                sure = (found.score >= config.min_zncc) & (found.gap >= config.min_peak_gap) & found.interior
                rows, cols = np.nonzero(part)
                out[ty + rows[sure], tx + cols[sure]] = found.disparity[sure]
        rows, cols = np.nonzero(np.isfinite(out))
        found_d = out[rows, cols]
        if found_d.size:
            out[rows, cols] = np.where(_alone(rows, cols, found_d, config.profile_bin, config.max_profile_residual), np.nan, found_d)
        depths.append(disparity_to_depth(out, stereo.calibration))
    return PhotometricReference(crops.ids, crops.boxes, crops.masks, tuple(depths), crops.shape, stereo.digest())


def _alone(rows: np.ndarray, cols: np.ndarray, disparity: np.ndarray, bin_px: float, tolerance: float) -> np.ndarray:
    """The sure matches of a mask that stand alone: further than ``tolerance`` from the mask's profile of them, or
    from the 5th-95th percentile of them all (a cluster of false matches can fill a piece of the profile)."""
    low, high = np.percentile(disparity, [5, 95])
    off_profile = np.abs(disparity - axis_profile(rows, cols, disparity, bin_px)) > tolerance
    return off_profile | (disparity < low - tolerance) | (disparity > high + tolerance)


def _grey(image: np.ndarray) -> np.ndarray:
    import cv2  # lazy, for start-up: OpenCV

    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    return grey.astype(np.float32) - np.float32(128.0)  # centred on mid-grey, as masked_zncc takes them


class BranchQualityConfig(Config):
    min_pixels: PixelArea = Field(40, ge=1, description="fewer kept pixels with depth than this: no score (px)")
    reach: PixelLength = Field(
        96.0, gt=0, description="an unmatched pixel is compared with the nearest sure match of its branch within this distance (px)"
    )
    axis_bin: PixelLength = Field(
        20.0, gt=0, description="length of the pieces along a branch its depth profile is a median of (px; at least 1 px is used)"
    )
    # the noise fields are this frame's pixels, not converted: a match's sub-pixel precision does not grow
    # with the frame; sample sizes (min_noise_pixels, min_gain_pixels) are this frame's pixels at any scale
    noise_px: float | None = Field(
        None, gt=0, description="the disparity noise s_d (px); null: from the frame, the spread of the matched disparity about sure matches"
    )
    fallback_noise_px: float = Field(
        0.25, gt=0, description="s_d when the frame has fewer than min_noise_pixels sure matches (warned): SGBM's usual precision"
    )
    min_noise_pixels: int = Field(100, ge=10, description="sure matches needed to measure s_d on the frame")
    reference_noise_px: float = Field(
        0.08, gt=0, description="the sure matches' own disparity noise (px; measured against the truth on the benchmark's scenes)"
    )
    min_gain_pixels: int = Field(10, ge=1, description="sure matches a branch needs for its own geometric gain (else the frame's)")
    confirm_px: PixelLength = Field(
        2.0, gt=0, description="est_confirmed_share: a depth whose disparity is this close to the sure match's (px)"
    )
    max_band_share: Fraction = Field(
        0.5, description="a segmenter mask with more than this share in the matcher's unmatched left band: no score"
    )
    max_limit_share: Fraction = Field(
        0.1, description="a mask with more than this share of its disparities within 1 px of the search's largest: no score"
    )


def _untrusted(
    config: BranchQualityConfig, pixels: int, mask: np.ndarray | None, cols: np.ndarray, band: int, raw: np.ndarray, limit: float | None
) -> str | None:
    """Why a branch's score cannot be trusted (None: it can); ``mask`` is its segmenter mask (None: none)."""
    if mask is None:
        return "no segmenter mask with its id in the reference: nothing to judge it by"
    if pixels < config.min_pixels:
        return f"too few pixels ({pixels} kept with depth, min_pixels {config.min_pixels})"
    in_band = float((cols < band).mean()) if mask.any() else 0.0
    if in_band > config.max_band_share:
        return f"in the unmatched band ({100 * in_band:.0f}% of its mask in the left {band} px, where no match exists)"
    known = raw[np.isfinite(raw)]
    at_top = float((known >= limit - 1).mean()) if limit is not None and known.size else 0.0
    if at_top > config.max_limit_share:
        return (
            f"at the search range's limit ({100 * at_top:.0f}% of its disparities within 1 px of the "
            f"largest the matcher can give, {limit:g} px: the branch may be nearer than the matcher looks)"
        )
    return None


@stage("branch_quality", outputs={"quality": BranchQuality}, measures=True)
def branch_quality(
    config: BranchQualityConfig, branch_depths: BranchDepths, reference: PhotometricReference, disparity: Disparity, stereo: StereoPair
) -> BranchQuality:
    """Each branch's depth error over its kept pixels, estimated without truth: ``est_mask_mae_mm``, and its parts.

    ``reference`` is ``photometric_depth`` on the segmenter's masks. Per pixel of a branch's kept depth,
    e is the photometric error where the reference has a sure match, the error against the nearest sure
    match within ``reach`` elsewhere, and beyond reach the geometric error (against the branch's depth
    profile along its axis) scaled by the branch's geometric gain
    (:func:`stages.metrics._quality.pixel_errors`, :func:`stages.metrics._quality.estimate_branch`); the
    score is their mean. The parts:

    - ``est_photometric_mae_mm``, ``est_neighbour_mae_mm`` and ``est_geometric_mae_mm``: the mean of each
      kind of e;
    - ``est_matched_share`` and ``est_neighbour_share``: the shares of the pixels with a sure match, and
      with one within reach; ``est_confirmed_share``: the share of the matched whose disparity the match
      confirms within ``confirm_px`` (the version's disparity and the mask-restricted match agree);
    - ``est_geometric_gain``;
    - ``support``: the kept pixels with depth over the segmenter mask's pixels. The score, like
      ``gt_mask_mae_mm``, is of the kept pixels: a version that keeps only a branch's easiest pixels scores
      well on them, and its support says how few they are.

    The disparity noise s_d of the geometric error is measured on the frame (``noise_px`` null): 1.4826 ·
    MAD of the matched disparity less the sure matches', over every mask, at least ``reference_noise_px``
    (``noise_from``: "frame"; "config" when ``noise_px`` is set; "fallback", warned, with too few sure
    matches). A branch gets no score (null, with ``quality_reason``, and a warning) without a mask of its
    id in the reference, with fewer than ``min_pixels`` kept pixels, with its segmenter
    mask mostly in the matcher's unmatched left band, or with its disparities piled at the top of the
    matcher's search (``Disparity.search``: the branch nearer than the matcher looked; a disparity without
    a search, a network's, has no top to pile at).
    """
    calibration = stereo.calibration
    focal_baseline = calibration.fx * calibration.baseline_mm
    for name, shape in (("branch_depths", branch_depths.shape), ("disparity", disparity.values.shape)):
        check_size(shape, stereo.shape, what=f"the {name} are", against="the stereo pair is", field=name, fix=_AT_PAIR)
    if reference.pair != stereo.digest():
        raise InputError(
            "the reference was matched on another stereo pair than this one (another frame's, or the pair before a "
            "change): a depth judged by it would be judged by another scene; give photometric_depth the same pair",
            field="reference",
        )
    references = {int(i): k for k, i in enumerate(reference.ids)}
    if len(references) < len(reference):
        raise InputError("the reference's masks repeat an id: each branch must be judged by its own mask", field="reference")
    raw = disparity.values
    band = unmatched_band(raw)
    # the top of the matcher's own search, not the source's bound: an explicit num_disparities below the bound
    # clips the nearest branches, and 'auto' rounds the bound up; a network's disparity has no such top
    limit = None if disparity.search is None else disparity.search[1]
    noise_px, noise_from = _noise(config, reference, raw, focal_baseline, calibration.doffs)
    pending: list[tuple[int, PixelErrors | None, float | None, str | None]] = []
    for k in range(len(branch_depths)):
        branch_id = int(branch_depths.ids[k])
        box = branch_depths.box(k)
        z = branch_depths.depths[k]
        kept = branch_depths.masks[k] & np.isfinite(z)
        if (z[kept] <= 0).any():
            raise InputError(
                f"branch {branch_id}'s depth holds values of 0 mm or less (at or behind the camera), which no depth can "
                "be: a pixel without a depth is NaN",
                field="branch_depths",
            )
        rows, cols = np.nonzero(kept)
        r = references.get(branch_id)
        if r is None:
            pending.append((branch_id, None, None, _untrusted(config, int(kept.sum()), None, cols, band, raw, limit)))
            continue
        segment, segment_box = reference.masks[r], reference.box(r)
        support = float(kept.sum() / segment.sum()) if segment.any() else None
        segment_cols = np.nonzero(segment)[1] + segment_box.x0
        reason = _untrusted(config, int(kept.sum()), segment, segment_cols, band, raw[segment_box.slices][segment], limit)
        if reason is not None:
            pending.append((branch_id, None, support, reason))
            continue
        errors = pixel_errors(
            z[rows, cols],
            reference.on_box(r, box)[rows, cols].astype(np.float64),
            rows + box.y0,
            cols + box.x0,
            focal_baseline=focal_baseline,
            noise_px=noise_px,
            reference_noise_px=config.reference_noise_px,
            reach_px=config.reach,
            bin_px=config.axis_bin,
            confirm_px=config.confirm_px,
        )
        pending.append((branch_id, errors, support, None))
    gain = frame_gain([e for _, e, _, _ in pending if e is not None])
    records = [
        QualityRecord(branch_id, None, support=support, quality_reason=reason)
        if found is None
        else estimate_branch(branch_id, found, found.gain(config.min_gain_pixels, gain), support)
        for branch_id, found, support, reason in pending
    ]
    unscored = [r for r in records if r.quality_reason]
    if unscored:
        log.warning(
            "no score for %d of %d branches: %s",
            len(unscored),
            len(records),
            "; ".join(f"mask {r.id}: {r.quality_reason}" for r in unscored),
        )
    blind = [r.id for r in records if r.est_matched_share == 0 and r.est_neighbour_share == 0]
    if blind:
        log.warning(
            "masks %s have no sure photometric match within reach: their scores rest on their depth "
            "profile alone, which does not see a depth that is wrong but smooth",
            ", ".join(str(i) for i in blind),
        )
    return BranchQuality(tuple(records), noise_px, noise_from, branch_depths.digest())


def _noise(config: BranchQualityConfig, reference: BranchDepths, raw: np.ndarray, focal_baseline: float, doffs: float) -> tuple[float, str]:
    """s_d: ``noise_px``, or the spread of the matched disparity about the sure matches (the fallback, warned,
    with fewer than ``min_noise_pixels`` of them)."""
    if config.noise_px is not None:
        return config.noise_px, "config"
    differences = []
    for k in range(len(reference)):
        z = reference.depths[k]
        sure = np.isfinite(z)
        matched = raw[reference.box(k).slices][sure]
        differences.append(matched - (focal_baseline / z[sure] - doffs))
    difference = np.concatenate(differences) if differences else np.zeros(0)
    difference = difference[np.isfinite(difference)]
    if difference.size < config.min_noise_pixels:
        log.warning(
            "only %d sure photometric matches in the frame (min_noise_pixels %d): the disparity noise "
            "is taken as fallback_noise_px = %g px, not measured; the scores' geometric parts rest on it",
            difference.size,
            config.min_noise_pixels,
            config.fallback_noise_px,
        )
        return config.fallback_noise_px, "fallback"
    # the spread holds the sure matches' own noise: below it, a measured s_d of 0 would put no floor under a score
    return max(robust_spread(difference), config.reference_noise_px), "frame"
