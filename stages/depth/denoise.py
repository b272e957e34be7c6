"""Per-branch depth denoising stages of V5 and V6 (wrappers over the maths of :mod:`stages.depth`: global, local, guided, bilateral).

Each stage applies one operation to every branch's bounding-box crop; the
operations change only valid in-mask pixels and never spread NaN. Windows,
radii and sigma_s are reference pixels (``reference_width`` of the source,
the paper's 1920-px frames): at half size the 7x7 window is 3x3 (3.5 to
the nearest odd side), the 11x11 one 5x5, r = 4 is 2 px and sigma_s = 7
is 3.5 px.
"""

from __future__ import annotations

import logging
from typing import Annotated, Callable, Literal

import numpy as np
from pydantic import Field, field_validator

from dagpipe import Config, stage
from dagpipe.errors import InputError
from stages._config import PX_RADIUS, Fraction, KernelDevice, PixelLength, PixelRadius, PixelWindow, kernel_device
from stages.depth import _bilateral, _global, _guided, _local
from stages.types import BranchDepths, StereoPair

log = logging.getLogger(__name__)


def map_branches(branches: BranchDepths, fn: Callable[[np.ndarray, np.ndarray, int], np.ndarray]) -> BranchDepths:
    """Apply ``fn(depth_crop, mask_crop, k)`` to every non-empty branch."""
    depths = [fn(depth, mask, k) if mask.any() else depth for k, (depth, mask) in enumerate(zip(branches.depths, branches.masks))]
    return branches.with_depths([np.asarray(d, dtype=np.float32) for d in depths])


class ReplacingConfig(Config):
    """A stage that replaces outliers: it says when it replaced more of a branch than outliers can be."""

    warn_replaced: Fraction = Field(
        0.3,
        description="warn when the stage replaces more than this share of a branch's depth pixels: they are not "
        "outliers then, the branch's depths hold two surfaces",
    )


def replace_outliers(
    config: ReplacingConfig, branches: BranchDepths, fn: Callable[[np.ndarray, np.ndarray, int], np.ndarray], *, stage: str, fix: str
) -> BranchDepths:
    """:func:`map_branches` for an outlier-replacing stage, warning of every branch it replaced more than
    ``warn_replaced`` of: the paper's rule is kept, but the branch's numbers then describe the replacement
    values, not its depth (a mask over two surfaces makes robust statistics replace one of them, round after
    round; a disparity wrong on much of the branch does the same)."""
    result = map_branches(branches, fn)
    for k, (before, after, mask) in enumerate(zip(branches.depths, result.depths, branches.masks)):
        valid = mask & np.isfinite(before)
        count = int(valid.sum())
        if not count:
            continue
        changed = int((after[valid] != before[valid]).sum())
        if changed > config.warn_replaced * count:
            log.warning(
                "%s replaced %.0f%% of branch %d's depth pixels (%d of %d), more than warn_replaced = %.0f%%: a share "
                "that large is not a few outliers of one surface, and the branch's numbers now describe the replacement "
                "values; either its depths hold two surfaces (a mask over another object too: V4's colour validation "
                "removes what is another colour) or the disparity is wrong on much of the branch; check the mask and "
                "the disparity, or %s",
                stage,
                100 * changed / count,
                int(branches.ids[k]),
                changed,
                count,
                100 * config.warn_replaced,
                fix,
            )
    return result


# --- V5 ---------------------------------------------------------------------------


class IqrConfig(ReplacingConfig):
    alpha: float = Field(1.5, gt=0.0, description="alpha: outlier outside [Q1 - alpha*IQR, Q3 + alpha*IQR]")
    max_rounds: int = Field(3, ge=1, le=100, description="T: rounds until no outlier is found")


@stage("iqr_outliers", outputs={"branch_depths": BranchDepths})
def iqr_outliers(config: IqrConfig, branch_depths: BranchDepths) -> BranchDepths:
    """V5 phase 1: multi-round IQR outliers replaced by the branch median."""
    return replace_outliers(
        config,
        branch_depths,
        lambda z, m, k: _global.iqr_outliers(z, m, alpha=config.alpha, max_rounds=config.max_rounds),
        stage="iqr_outliers",
        fix="raise alpha or lower max_rounds",
    )


class ZscoreConfig(ReplacingConfig):
    threshold: float = Field(2.0, gt=0.0, description="outlier if |Z - mean| / sigma is above this")
    replace: Literal["median", "mean"] = Field("median", description="value an outlier is replaced with")


@stage("zscore_outliers", outputs={"branch_depths": BranchDepths})
def zscore_outliers(config: ZscoreConfig, branch_depths: BranchDepths) -> BranchDepths:
    """V5 phase 2: z = |Z - mean|/sigma > 2 outliers replaced (median by default)."""
    return replace_outliers(
        config,
        branch_depths,
        lambda z, m, k: _global.zscore_outliers(z, m, threshold=config.threshold, replace=config.replace),
        stage="zscore_outliers",
        fix="raise threshold",
    )


class LocalOutlierConfig(ReplacingConfig):
    window: PixelWindow = Field(7, description="side of the sliding window (px)")
    beta: float = Field(2.0, gt=0.0, description="beta: outlier if |Z - local median| > beta * local sigma")


@stage("local_outliers", outputs={"branch_depths": BranchDepths})
def local_outliers(config: LocalOutlierConfig, branch_depths: BranchDepths) -> BranchDepths:
    """V5 phase 3: local spatial outliers (7x7) replaced by the local median."""
    return replace_outliers(
        config,
        branch_depths,
        lambda z, m, k: _local.local_outliers(z, m, window=config.window, beta=config.beta),
        stage="local_outliers",
        fix="raise beta",
    )


class MedianSmoothConfig(Config):
    window: PixelWindow = Field(5, description="side of the median window (px)")
    device: KernelDevice = "cpu"


@stage("median_smooth", outputs={"branch_depths": BranchDepths})
def median_smooth(config: MedianSmoothConfig, branch_depths: BranchDepths) -> BranchDepths:
    """V5 phase 4: 5x5 median inside the mask."""
    device = kernel_device(config.device)
    return map_branches(branch_depths, lambda z, m, k: _local.median_smooth(z, m, window=config.window, device=device))


# --- V6 ---------------------------------------------------------------------------


class MadGlobalConfig(ReplacingConfig):
    tau_mad: float = Field(3.5, gt=0.0, description="tau_MAD: outlier if 0.6745|Z - median|/MAD is above this")
    max_rounds: int = Field(3, ge=1, le=100, description="T: rounds until no outlier is found")


@stage("mad_global", outputs={"branch_depths": BranchDepths})
def mad_global(config: MadGlobalConfig, branch_depths: BranchDepths) -> BranchDepths:
    """V6 stage 1: modified z-score > tau_MAD replaced by the branch median, up to T rounds."""
    return replace_outliers(
        config,
        branch_depths,
        lambda z, m, k: _global.mad_global(z, m, tau_mad=config.tau_mad, max_rounds=config.max_rounds),
        stage="mad_global",
        fix="raise tau_mad or lower max_rounds (each round's smaller MAD flags more)",
    )


class SpatialConsensusConfig(ReplacingConfig):
    window: PixelWindow = Field(11, description="side of the consensus window (px)")
    gamma: float = Field(2.0, gt=0.0, description="gamma: consistent if |Z - local median| <= gamma * 1.4826 * local MAD")
    min_consensus: Fraction = Field(0.3, description="rho: isolated if inconsistent while this fraction of neighbours agree")
    consensus: Literal["density", "window", "neighbours"] = Field(
        "density",
        description="which neighbours make rho: consistent with the window and against the centre's depth ('density'), "
        "consistent with the window alone ('window', then rho >= 0.5 always), or with their own windows ('neighbours')",
    )
    device: KernelDevice = "cpu"


@stage("spatial_consensus", outputs={"branch_depths": BranchDepths})
def spatial_consensus(config: SpatialConsensusConfig, branch_depths: BranchDepths) -> BranchDepths:
    """V6 stage 2: isolated pixels in a consistent 11x11 neighbourhood get the local median.

    rho is read as the density of neighbours that agree with the window and
    not with the pixel (``consensus: density``); the other readings of the
    paper's sentence are switches (see ``stages.depth._local.spatial_consensus``).
    """
    device = kernel_device(config.device)
    return replace_outliers(
        config,
        branch_depths,
        lambda z, m, k: _local.spatial_consensus(
            z, m, window=config.window, gamma=config.gamma, min_consensus=config.min_consensus, consensus=config.consensus, device=device
        ),
        stage="spatial_consensus",
        fix="raise gamma",
    )


class LocalMadConfig(ReplacingConfig):
    window: PixelWindow = Field(7, description="side of the window (px)")
    tau_l: float = Field(3.0, gt=0.0, description="tau_L: outlier if |Z - local median| > tau_L * 1.4826 * local MAD")
    device: KernelDevice = "cpu"


@stage("local_mad", outputs={"branch_depths": BranchDepths})
def local_mad(config: LocalMadConfig, branch_depths: BranchDepths) -> BranchDepths:
    """V6 stage 3: local (7x7) MAD outliers replaced by the local median."""
    device = kernel_device(config.device)
    return replace_outliers(
        config,
        branch_depths,
        lambda z, m, k: _local.local_mad(z, m, window=config.window, tau_l=config.tau_l, device=device),
        stage="local_mad",
        fix="raise tau_l",
    )


class GuidedFilterConfig(Config):
    radius: PixelRadius = Field(4, ge=1, le=50, description="r: window radius (px)")
    eps: float = Field(0.01, gt=0.0, description="epsilon: regularisation of the linear coefficients")
    weights: tuple[float, float, float, float] = Field(
        (0.4, 0.3, 0.15, 0.15), description="guidance weights of gray, L, a, b (each scaled to [0, 1]); non-negative, not all 0"
    )

    @field_validator("weights")
    @classmethod
    def _weights(cls, weights: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        if any(w < 0 for w in weights) or not sum(weights) > 0:
            raise ValueError(f"the weights must be non-negative with a positive sum, got {list(weights)}")
        return weights


@stage("guided_filter", outputs={"branch_depths": BranchDepths})
def guided_filter(config: GuidedFilterConfig, branch_depths: BranchDepths, stereo: StereoPair) -> BranchDepths:
    """V6 stage 4: RGB-guided filter (He et al. 2013) with multi-channel guidance.

    The guidance is computed on each branch's crop of the image only (it is a per-pixel map, so the crop's
    values are the whole image's; the whole 1080p image's took most of the stage's time).
    """

    def apply(z: np.ndarray, m: np.ndarray, k: int) -> np.ndarray:
        guidance = _guided.guidance_image(stereo.left[branch_depths.box(k).slices], weights=config.weights)
        return _guided.guided_filter(z, m, guidance, radius=config.radius, eps=config.eps)

    return map_branches(branch_depths, apply)


class AdaptiveBilateralConfig(Config):
    alpha_d: float = Field(1.5, gt=0.0, description="alpha_d: sigma_d = alpha_d * 1.4826 * MAD_k")
    sigma_s: PixelLength = Field(7.0, gt=0.0, le=50.0, description="sigma_s: spatial bandwidth (px)")
    radius: Annotated[int | None, PX_RADIUS] = Field(None, ge=1, le=100, description="window radius (px); default ceil(2 * sigma_s)")
    footprint: Literal["disc", "square"] = Field("disc", description="neighbourhood shape within the radius")
    sigma_d_from: Literal["entering", "input"] = Field(
        "entering",
        description="whose MAD_k sets sigma_d: the 'entering' input (the branch depth entering V6, Eq. mad) or the depth "
        "this stage filters ('input', after stages 1-4)",
    )
    sigma_d_mm: float | None = Field(
        None,
        gt=0.0,
        description="one fixed sigma_d (mm) for every branch instead of the adaptive one, for ablation; "
        "sigma_d_from and alpha_d are then unused",
    )


@stage("adaptive_bilateral", outputs={"branch_depths": BranchDepths})
def adaptive_bilateral(config: AdaptiveBilateralConfig, branch_depths: BranchDepths, entering: BranchDepths | None = None) -> BranchDepths:
    """V6 stage 5: bilateral filter with sigma_d tuned per branch from its MAD.

    sigma_d = alpha_d * 1.4826 * MAD_k, MAD_k of Eq. (mad): the MAD of the
    branch's depth as it entered V6 (the ``entering`` input, wired to
    ``branch_depth``), which the paper names the branch's own MAD. After
    stages 1-4 the spread is smaller (outliers replaced, guided smoothing),
    so ``sigma_d_from: input`` gives a narrower range kernel. ``sigma_d_mm``
    fixes one sigma_d for all branches, the non-adaptive filter the paper's
    claim ("matches smoothing to each branch") is measured against.
    """
    sigmas: dict[int, float] = {}
    if config.sigma_d_mm is not None:
        sigmas = dict.fromkeys(range(len(branch_depths)), config.sigma_d_mm)
    elif config.sigma_d_from == "entering":
        if entering is None:
            raise InputError(
                "sigma_d_from is 'entering' but no 'entering' input is connected: wire the depth entering V6 "
                "(inputs: {entering: branch_depth}) or set sigma_d_from: input",
                field="sigma_d_from",
            )
        if not np.array_equal(entering.ids, branch_depths.ids):
            raise InputError("the 'entering' branches are not the branches filtered here (their ids differ)", field="sigma_d_from")
        if not np.array_equal(entering.boxes, branch_depths.boxes) or any(
            not np.array_equal(a, b) for a, b in zip(entering.masks, branch_depths.masks)
        ):
            # the same ids on other masks would give each branch the spread of other pixels
            raise InputError(
                "the 'entering' branches have other masks than the branches filtered here: wire the per-branch depth "
                "these were denoised from (inputs: {entering: branch_depth})",
                field="sigma_d_from",
            )
        sigmas = {
            k: _bilateral.branch_sigma_d(z, m, alpha_d=config.alpha_d)
            for k, (z, m) in enumerate(zip(entering.depths, entering.masks))
            if m.any()
        }
    return map_branches(
        branch_depths,
        lambda z, m, k: _bilateral.adaptive_bilateral(
            z,
            m,
            alpha_d=config.alpha_d,
            sigma_s=config.sigma_s,
            radius=config.radius,
            footprint=config.footprint,
            sigma_d=sigmas.get(k),
        ),
    )
