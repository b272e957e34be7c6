"""Semi-global block matching (OpenCV's StereoSGBM) and the checks of the disparity it gives.

:func:`sgbm_disparity` is the V1-V6 disparity without a GPU;
:func:`disparity_signs` uses a small, quick match to tell a swapped pair,
and :func:`disparity_warnings` says when a disparity map looks wrong.
"""

from __future__ import annotations

import math
from typing import Literal

import cv2
import numpy as np

from dagpipe.errors import InputError
from stages._validate import check_int
from stages.io._images import _channels, check_pair, resize_image

__all__ = ["SgbmMode", "disparity_signs", "disparity_warnings", "sgbm_disparity"]

SgbmMode = Literal["sgbm", "hh", "sgbm_3way", "hh4"]


_SGBM_MODES = {
    "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
    "hh": cv2.STEREO_SGBM_MODE_HH,
    "sgbm_3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    "hh4": cv2.STEREO_SGBM_MODE_HH4,
}


_DOWNSCALES = (1, 2, 4)


def disparity_signs(left: np.ndarray, right: np.ndarray, *, max_disparity: float, width: int = 320) -> tuple[float, float]:
    """Shares of positive and negative disparities a small, quick SGBM match of ``left`` against ``right`` finds.

    Both images are shrunk to about ``width`` px across and matched over
    ``[-D, D)`` with :math:`D` the shrunk ``max_disparity`` (with the
    left-right check). In a rectified pair given in the right order a
    point's image in the right view lies to the left, :math:`d = x_l - x_r > 0`;
    given swapped, the disparities come out negative. (A rig whose right
    principal point lies to the right, ``doffs`` > 0, sees points beyond
    :math:`f B / d_\\mathrm{offs}` at negative disparities too.)
    """
    height, full_width = left.shape[:2]
    factor = max(1, full_width // width)
    small = (max(1, height // factor), max(1, full_width // factor))
    count = 16 * math.ceil((max_disparity / factor + 2) / 16)
    count = min(count, 16 * max(1, (small[1] // 4) // 16))
    disparity = sgbm_disparity(resize_image(left, small), resize_image(right, small), min_disparity=-count, num_disparities=2 * count)
    matched = disparity[np.isfinite(disparity)]
    if not matched.size:
        return 0.0, 0.0
    return float((matched > 0.5).mean()), float((matched < -0.5).mean())


def _brightness_mismatch(left: np.ndarray, right: np.ndarray, tolerance: float = 0.1) -> str | None:
    """How the two views' brightness differs, when their grey levels' mean or spread differ by more than
    ``tolerance`` (relative); None when they agree. The two views of one scene show nearly the same
    surfaces, so these statistics agree unless the cameras' exposure or gain differ."""
    grey = [np.asarray(v, np.float64).mean(axis=-1) if v.ndim == 3 else np.asarray(v, np.float64) for v in (left, right)]
    means = [float(g.mean()) for g in grey]
    spreads = [float(g.std()) for g in grey]
    if min(means) <= 0 or min(spreads) <= 0:
        return None
    mean_ratio, spread_ratio = means[1] / means[0], spreads[1] / spreads[0]
    if abs(mean_ratio - 1) <= tolerance and abs(spread_ratio - 1) <= tolerance:
        return None
    return f"the right view's mean brightness is {mean_ratio:.2f}x the left's, its contrast {spread_ratio:.2f}x"


def _coherent_share(mask: np.ndarray, min_region: int = 64) -> float:
    """The share of ``mask``'s pixels in 8-connected regions of at least ``min_region`` pixels: a near object
    piles its pixels at the top of the range in regions, mismatches scatter them."""
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    return float(areas[areas >= min_region].sum() / max(int(mask.sum()), 1))


def disparity_warnings(
    disparity: np.ndarray,
    *,
    search: tuple[float, float] | None = None,
    highest: float | None = None,
    at_limit_share: float = 0.02,
    min_density: float = 0.3,
    left: np.ndarray | None = None,
    right: np.ndarray | None = None,
) -> list[str]:
    """What is suspicious in a disparity map, each with its likely fix (empty when nothing is).

    Parameters
    ----------
    disparity : (H, W) ndarray of float
        Disparity in px, NaN where invalid.
    search : (float, float), optional
        The range ``[low, high)`` the matcher searched, when it had one.
    highest : float, optional
        The largest disparity the matcher can give (:func:`highest_disparity`);
        ``high - 1`` by default, a full-resolution search's top candidate.
    at_limit_share : float, optional
        Warn when more than this share of the valid pixels lies within 1 px
        of the top of the range: a scene nearer than the range covers piles
        its nearest pixels there (or leaves them unmatched).
    min_density : float, optional
        Warn when fewer than this share of the pixels (of the columns a
        range leaves searchable) have a disparity.
    left, right : (H, W, 3) ndarray, optional
        The pair, to check what a warning's advice assumes.

    Notes
    -----
    With a search range a block matcher cannot match the left ``high``
    columns at all (their candidates would lie outside the right image):
    a warning says so when that band is over a quarter of the image.

    Pixels at the top of the range are taken for a scene nearer than the
    range (and a wider range advised) when they form regions, as a near
    object does; scattered, they are mismatches, and the advice is to
    equalise the pair when the views' brightness differs
    (:func:`_brightness_mismatch`: a matcher comparing raw intensities then
    mismatches everywhere), else to check the pair.
    """
    height, width = disparity.shape
    messages = []
    valid = np.isfinite(disparity)
    columns = slice(0, width)
    mismatch = _brightness_mismatch(left, right) if left is not None and right is not None else None
    if search is not None:
        low, high = search
        band = int(min(width, max(0, math.ceil(high))))
        if band > width / 4:
            messages.append(
                f"the left {band} px ({band / width:.0%}) of the image get no disparity: the search range "
                f"up to {high:g} px needs that much of the right image; lower num_disparities (or give the "
                "scene's real nearest depth, min_depth_mm) if the scene allows"
            )
        columns = slice(min(band, width - 1), width)
        at_top = valid & (disparity >= (high - 1.0 if highest is None else highest))
        share = float(at_top.sum() / valid.sum()) if valid.any() else 0.0
        if share > at_limit_share:
            head = f"{share:.0%} of the matched pixels sit at the top of the search range ({high:g} px)"
            equalise = "equalise the views' exposure (the same gain and white balance, or match the right image's histogram to the left's)"
            if _coherent_share(at_top) >= 0.5:
                also = f"; {mismatch} as well, which makes a matcher comparing raw intensities mismatch: {equalise}" if mismatch else ""
                messages.append(
                    f"{head}, in regions as a near object's are: the scene is nearer than the range covers, so those pixels "
                    f"are wrong; raise num_disparities (e.g. to {16 * math.ceil(2 * high / 16)}) or lower the source's "
                    f"min_depth_mm{also}"
                )
            elif mismatch is not None:
                messages.append(
                    f"{head}, scattered, and {mismatch}: a matcher comparing raw intensities mismatches such a pair, and a "
                    f"wider range would not help; {equalise} first"
                )
            else:
                messages.append(
                    f"{head}, scattered rather than in regions as a near object's would be: they look like "
                    "mismatches (little texture, repeated patterns, views that do not match), which a wider range "
                    "would not fix; check that the pair is rectified and shows the same scene"
                )
    density = float(valid[:, columns].mean()) if valid.size else 0.0
    if density < min_density:
        cause = f"the views' brightness differs ({mismatch}): equalise their exposure; then check" if mismatch else "check"
        messages.append(
            f"only {density:.0%} of the pixels have a disparity: {cause} that left and right form a rectified "
            "pair given in that order, and that the search range covers the scene"
        )
    return messages


def _matching_range(min_disparity: int, num_disparities: int, scale: int) -> tuple[int, int]:
    """Disparity search range at 1/scale resolution that covers the full one."""
    low = math.floor(min_disparity / scale)
    count = math.ceil((min_disparity + num_disparities) / scale) - low
    return low, 16 * math.ceil(count / 16)


def searched_range(min_disparity: int, num_disparities: int, downscale: int = 1) -> tuple[int, int]:
    """The disparities ``[low, high)`` :func:`sgbm_disparity` searches, in px of the full resolution.

    At full resolution that is :math:`[d_{min}, d_{min} + n_d)`. At 1/s it is the matching range of
    :func:`_matching_range` times s, from :math:`d_{min}` on: OpenCV's candidates come in sixteens, so its end
    lies above :math:`d_{min} + n_d` wherever the 1/s range is not a multiple of 16 wide.
    """
    low, count = _matching_range(min_disparity, num_disparities, downscale)
    return min_disparity, (low + count) * downscale


def highest_disparity(min_disparity: int, num_disparities: int, downscale: int = 1) -> float:
    """The largest disparity :func:`sgbm_disparity` can give: where a scene nearer than its search piles.

    OpenCV gives its top candidate at the matching resolution without a sub-pixel step, so the largest value is
    that candidate times the downscale s: the end of :func:`searched_range` less s (less 1 px at full resolution).
    """
    return float(searched_range(min_disparity, num_disparities, downscale)[1] - downscale)


def sgbm_disparity(
    left: np.ndarray,
    right: np.ndarray,
    *,
    min_disparity: int = 0,
    num_disparities: int = 128,
    block_size: int = 5,
    mode: SgbmMode = "sgbm_3way",
    p1: int | None = None,
    p2: int | None = None,
    disp12_max_diff: int = 1,
    pre_filter_cap: int = 63,
    uniqueness_ratio: int = 10,
    speckle_window_size: int = 100,
    speckle_range: int = 2,
    downscale: int = 1,
) -> np.ndarray:
    """Dense disparity of a rectified pair by semi-global block matching.

    A classical stand-in for DEFOM-Stereo that needs no GPU or weights.

    Parameters
    ----------
    left, right : (H, W, C) or (H, W) ndarray of uint8
        Rectified images, C = 1 or 3, same size (see :func:`check_pair`).
    min_disparity : int, optional
        Smallest disparity searched (px at full resolution).
    num_disparities : int, optional
        Width of the searched range, a positive multiple of 16.
    block_size : int, optional
        Odd matching window side ``b >= 1`` (px at matching resolution).
    mode : {"sgbm", "hh", "sgbm_3way", "hh4"}, optional
        OpenCV variant: 5-direction SGBM, full 8-direction dynamic
        programming, the faster 3-way SGBM, or 4-direction HH.
    p1, p2 : int, optional
        Smoothness penalties for disparity changes of 1 and of more than 1
        between neighbours; ``0 <= p1 < p2``. Default
        :math:`P_1 = 8 c b^2`, :math:`P_2 = 32 c b^2` with c channels.
    disp12_max_diff : int, optional
        Largest left-right consistency error in px; non-positive disables.
    pre_filter_cap : int, optional
        Clip of the prefiltered x-derivative, >= 1.
    uniqueness_ratio : int, optional
        Margin in percent by which the best cost must beat the second, >= 0.
    speckle_window_size : int, optional
        Largest speckle region invalidated, 0 disables, >= 0.
    speckle_range : int, optional
        Largest disparity variation inside a speckle region, >= 0.
    downscale : {1, 2, 4}, optional
        Match at 1/downscale resolution and bring the result back.

    Returns
    -------
    disparity : (H, W) ndarray of float32
        Disparity in px of the full-resolution left image; NaN where there
        is no valid match.

    Raises
    ------
    InputError
        If the images differ in size, or are too narrow for the disparity
        range (no column would have every candidate inside the right image).

    Notes
    -----
    OpenCV [Hir08]_ returns fixed-point ``int16`` values :math:`16 d`; they
    are divided by 16. It marks invalid pixels with :math:`16(d_{min} - 1)`,
    including the left band ``x < d_min + n_d`` (right band ``x >= W +
    d_min`` when :math:`d_{min} < 0`), whose pixels have no candidate in the
    right image; every value below :math:`d_{min}` becomes NaN.

    With ``downscale`` :math:`s > 1` both images are padded by edge
    replication to multiples of :math:`s` and averaged over :math:`s \\times s`
    blocks (``cv2.INTER_AREA``); the search range becomes
    :math:`[\\lfloor d_{min}/s \\rfloor, \\lceil (d_{min}+n_d)/s \\rceil)` widened
    to a multiple of 16 (:func:`searched_range`: what the widening adds
    above :math:`d_{min} + n_d` is searched, and a match there kept, as is the
    wider left band it leaves unmatched). Each low-resolution disparity is multiplied by
    :math:`s` and copied to its :math:`s \\times s` block (nearest-neighbour
    upsampling, which never mixes valid and invalid pixels, so NaN stays
    exactly where matching failed). Block size and penalties keep their
    values at the matching resolution.

    References
    ----------
    .. [Hir08] H. Hirschmuller, "Stereo processing by semiglobal matching and
       mutual information", IEEE TPAMI 30(2), 2008.
    """
    for name, image in (("left", left), ("right", right)):
        if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3)):
            raise ValueError(f"{name} must be an (H, W) or (H, W, 1|3) uint8 array, got {image.dtype} of shape {image.shape}")
    check_pair(left, right)
    min_disparity = check_int(min_disparity, "min_disparity")
    num_disparities = check_int(num_disparities, "num_disparities", minimum=16)
    if num_disparities % 16:
        raise ValueError(f"num_disparities must be a multiple of 16, got {num_disparities}")
    block_size = check_int(block_size, "block_size", minimum=1)
    if block_size % 2 == 0:
        raise ValueError(f"block_size must be odd, got {block_size}")
    if mode not in _SGBM_MODES:
        raise ValueError(f"mode must be one of {sorted(_SGBM_MODES)}, got {mode!r}")
    if downscale not in _DOWNSCALES:
        raise ValueError(f"downscale must be one of {_DOWNSCALES}, got {downscale!r}")
    channels = _channels(left)
    p1 = 8 * channels * block_size**2 if p1 is None else check_int(p1, "p1", minimum=0)
    p2 = 32 * channels * block_size**2 if p2 is None else check_int(p2, "p2", minimum=0)
    if p2 <= p1:
        raise ValueError(f"p2 must be greater than p1, got p1={p1}, p2={p2}")
    disp12_max_diff = check_int(disp12_max_diff, "disp12_max_diff")
    pre_filter_cap = check_int(pre_filter_cap, "pre_filter_cap", minimum=1)
    uniqueness_ratio = check_int(uniqueness_ratio, "uniqueness_ratio", minimum=0)
    speckle_window_size = check_int(speckle_window_size, "speckle_window_size", minimum=0)
    speckle_range = check_int(speckle_range, "speckle_range", minimum=0)

    height, width = left.shape[:2]
    low, count = _matching_range(min_disparity, num_disparities, downscale)
    pad_y, pad_x = -height % downscale, -width % downscale
    small = ((width + pad_x) // downscale, (height + pad_y) // downscale)
    # OpenCV matches only columns with every candidate inside the right image.
    if small[0] + min(low, 0) <= max(low + count, 0):
        raise InputError(
            f"the images are {width} px wide, too narrow to search disparities "
            f"{min_disparity} to {min_disparity + num_disparities} at 1/{downscale} "
            "resolution; lower num_disparities or downscale.",
            field="num_disparities",
        )
    if downscale > 1:
        left, right = (
            cv2.resize(
                cv2.copyMakeBorder(image, 0, pad_y, 0, pad_x, cv2.BORDER_REPLICATE),
                small,
                interpolation=cv2.INTER_AREA,
            )
            for image in (left, right)
        )
    matcher = cv2.StereoSGBM_create(  # type: ignore[attr-defined]  # OpenCV's stubs lack the factory
        minDisparity=low,
        numDisparities=count,
        blockSize=block_size,
        P1=p1,
        P2=p2,
        disp12MaxDiff=disp12_max_diff,
        preFilterCap=pre_filter_cap,
        uniquenessRatio=uniqueness_ratio,
        speckleWindowSize=speckle_window_size,
        speckleRange=speckle_range,
        mode=_SGBM_MODES[mode],
    )
    disparity = matcher.compute(left, right).astype(np.float32) * np.float32(downscale / 16)
    if downscale > 1:
        disparity = np.repeat(np.repeat(disparity, downscale, axis=0), downscale, axis=1)
        disparity = disparity[:height, :width]
    # below d_min: OpenCV's invalid marker, or the 1/s range's start, which lies up to s - 1 px below d_min
    disparity[disparity < min_disparity] = np.nan
    return np.ascontiguousarray(disparity)
