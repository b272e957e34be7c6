"""The score without truth: its matching is the ZNCC it defines, it sees the errors it claims to, and it
says when it cannot be trusted."""

from __future__ import annotations

import json
import logging
import math

import numpy as np
import pytest

from stages.metrics._matching import UNMATCHED, masked_zncc, peaks
from stages.metrics._quality import axis_profile
from stages.metrics.quality import BranchQualityConfig, PhotometricDepthConfig, branch_quality, photometric_depth
from stages.types import Box, BranchDepths, Calibration, Disparity, MaskSet, StereoPair

FB = 1000.0 * 60.0  # fx 1000 px, baseline 60 mm


def _zncc_by_definition(left, right, mask, box, half, low, high):
    """Each mask pixel's ZNCC, summed window by window over the mask's pixels."""
    rows, cols = np.nonzero(mask)
    out = np.full((rows.size, high - low + 1), UNMATCHED, np.float32)
    for i, (r, c) in enumerate(zip(rows + box.y0, cols + box.x0)):
        for j, d in enumerate(range(low, high + 1)):
            if c - half - d < 0:
                continue
            a, b = [], []
            for y in range(r - half, r + half + 1):
                for x in range(c - half, c + half + 1):
                    inside = box.y0 <= y < box.y1 and box.x0 <= x < box.x1
                    if inside and mask[y - box.y0, x - box.x0]:
                        a.append(left[y, x])
                        b.append(right[y, x - d])
            a, b = np.array(a, np.float64), np.array(b, np.float64)
            if a.size < half + 1 or a.var() <= 0.25 or b.var() <= 0.25:
                continue
            out[i, j] = np.mean((a - a.mean()) * (b - b.mean())) / np.sqrt(a.var() * b.var())
    return out


def test_the_masked_zncc_is_its_definition():
    rng = np.random.default_rng(0)
    left = rng.uniform(-128, 127, (30, 60)).astype(np.float32)
    right = rng.uniform(-128, 127, (30, 60)).astype(np.float32)
    box = Box(4, 6, 26, 50)  # near the frame's left edge: the larger disparities leave the right image
    mask = rng.random(box.shape) < 0.6
    mask[:, :3] = False
    for tile in (box, Box(10, 30, 20, 41)):
        got = masked_zncc(left, right, mask, box, tile, 2, 3, 14)
        want = _zncc_by_definition(left, right, mask, box, 2, 3, 14)
        keep = np.zeros(box.shape, bool)
        keep[tile.y0 - box.y0 : tile.y1 - box.y0, tile.x0 - box.x0 : tile.x1 - box.x0] = True
        np.testing.assert_allclose(got, want[keep[np.nonzero(mask)]], atol=2e-4)


def test_a_peak_is_refined_between_pixels_and_a_second_candidate_is_seen():
    d = np.arange(20)
    single = 1.0 - 0.02 * (d - 7.3) ** 2
    double = np.maximum(single, 0.99 - 0.02 * (d - 15) ** 2)
    at_edge = -0.1 * d
    found = peaks(np.stack([single, double, at_edge]).astype(np.float32), 10, 2)
    assert found.disparity[0] == pytest.approx(17.3, abs=1e-3)
    assert found.gap[0] == pytest.approx(0.02 * (2.7**2 - 0.3**2), abs=1e-4) and found.gap[1] < 0.05  # best 7 against 10
    assert found.interior[:2].all() and not found.interior[2]
    # a best beside disparities that could not be scored (its window left the right image) is no sure peak
    cut = peaks(np.array([[0.1, 0.5, 0.9, 0.97, UNMATCHED, UNMATCHED]], np.float32), 10, 2)
    assert not cut.interior[0]
    lone = peaks(np.array([[UNMATCHED, 0.5, 0.97, 0.5, UNMATCHED, UNMATCHED]], np.float32), 0, 2)
    assert lone.interior[0] and lone.gap[0] == 0.0  # nothing scored away from it: nothing says it is alone


def test_the_axis_profile_follows_a_ramp_through_a_minority_of_outliers():
    rng = np.random.default_rng(1)
    t = rng.uniform(0, 300, 3000)
    rows, cols = (0.5 * t + rng.uniform(-3, 3, t.size)).astype(int), (t + rng.uniform(-3, 3, t.size)).astype(int)
    z = 1500.0 + 0.8 * t
    wrong = rng.random(t.size) < 0.25
    seen = np.where(wrong, 4000.0, z)
    fitted = axis_profile(rows, cols, seen, 20.0)
    assert np.median(np.abs(fitted - z)) < 5.0


def _textured_pair(shape=(120, 240), branch_d=30.0, background_d=12.0, seed=0):
    """A rectified pair of a thin horizontal band (rows 50-55) at ``branch_d`` before a background at
    ``background_d``, both with their own random texture: right(x) = left(x + d)."""
    rng = np.random.default_rng(seed)
    height, width = shape
    background = rng.uniform(0, 255, (height, width + 80)).astype(np.float32)
    band = rng.uniform(0, 255, (height, width + 80)).astype(np.float32)
    xs = np.arange(width)
    left = background[:, xs + 40].copy()
    right = background[:, np.round(xs + 40 - background_d).astype(int)].copy()
    mask = np.zeros(shape, bool)
    mask[50:56, 60:220] = True
    left[mask] = band[:, xs + 40][mask]
    # the band seen from the right camera: shifted left by its disparity, in front of the background
    shifted = np.zeros(shape, bool)
    shifted[50:56, 60 - int(branch_d) : 220 - int(branch_d)] = True
    right[shifted] = band[:, np.round(xs + 40 + branch_d).astype(int)][shifted]
    calibration = Calibration(fx=1000.0, fy=1000.0, cx=width / 2, cy=height / 2, baseline_mm=60.0)
    grey = np.stack([left] * 3, axis=-1).clip(0, 255).astype(np.uint8), np.stack([right] * 3, axis=-1).clip(0, 255).astype(np.uint8)
    pair = StereoPair(grey[0], grey[1], calibration, max_disparity=48.0)
    masks = MaskSet(mask[None], np.ones(1, np.float32), np.array([1], np.int32))
    return pair, masks


def _matched(pair, masks, d, search=None):
    return Disparity(np.where(masks.masks[0], d, 12.0).astype(np.float32), search)


def test_a_thin_branch_is_matched_on_its_own_pixels_not_the_background_beside_it():
    pair, masks = _textured_pair()
    # the matched disparity is the background's on the branch too: the search still reaches the branch's
    reference = photometric_depth(PhotometricDepthConfig(window=9, search_margin=24.0), pair, masks, _matched(pair, masks, 14.0))
    z = reference.depths[0][reference.masks[0]]
    sure = np.isfinite(z)
    assert sure.mean() > 0.8
    assert np.median(np.abs(FB / z[sure] - 30.0)) < 0.05


def _branch_depths(masks: MaskSet, depth: np.ndarray) -> BranchDepths:
    from stages.depth.conversion import branch_crops

    return branch_crops(depth.astype(np.float32), masks)


def _quality(pair, masks, depth_on_mask, config=None, matched_d=30.0, search=None):
    disparity = _matched(pair, masks, matched_d, search)
    reference = photometric_depth(PhotometricDepthConfig(window=9), pair, masks, disparity)
    depth = np.where(masks.masks[0], depth_on_mask, np.nan)
    return branch_quality(
        config or BranchQualityConfig(min_pixels=50, axis_bin=10.0), _branch_depths(masks, depth), reference, disparity, pair
    )


def test_the_score_sees_a_whole_branch_wrong_by_a_disparity_and_its_outliers():
    pair, masks = _textured_pair()
    right_depth = FB / 30.0
    good = _quality(pair, masks, np.full(masks.masks[0].shape, right_depth)).branches[0]
    # every pixel 1 px of disparity off: smooth, so only the photometric match can tell
    biased = _quality(pair, masks, np.full(masks.masks[0].shape, FB / 31.0)).branches[0]
    per_px = right_depth**2 / FB  # mm of depth per px of disparity
    assert good.est_mask_mae_mm < 0.1 * per_px and good.est_confirmed_share == 1.0  # the reference_noise_px floor, 0.08 px
    assert biased.est_mask_mae_mm == pytest.approx(right_depth - FB / 31.0, rel=0.2)
    assert biased.est_confirmed_share == 1.0  # within confirm_px (2 px): confirmed, and still scored by its error
    # a fifth of the pixels far off, where no sure match is (the reference removed): the geometric part sees them
    rng = np.random.default_rng(3)
    wrong = np.where(rng.random(masks.masks[0].shape) < 0.2, 4000.0, right_depth)
    config = BranchQualityConfig(min_pixels=50, axis_bin=10.0, noise_px=0.1)
    disparity = _matched(pair, masks, 30.0)
    reference = photometric_depth(PhotometricDepthConfig(window=9), pair, masks, disparity)
    blind = reference.with_depths([np.full_like(reference.depths[0], np.nan)])
    record = branch_quality(config, _branch_depths(masks, np.where(masks.masks[0], wrong, np.nan)), blind, disparity, pair).branches[0]
    outliers = (wrong[masks.masks[0]] > 3000).mean()
    assert record.est_matched_share == 0.0 and record.est_mask_mae_mm == pytest.approx(outliers * (4000.0 - right_depth), rel=0.1)


def test_a_branch_without_enough_pixels_has_no_score_and_says_why(caplog):
    pair, masks = _textured_pair()
    with caplog.at_level(logging.WARNING):
        quality = _quality(pair, masks, np.full(masks.masks[0].shape, FB / 30.0), BranchQualityConfig(min_pixels=5000))
    record = quality.branches[0]
    assert record.est_mask_mae_mm is None and "too few pixels" in record.quality_reason
    assert "no score for 1 of 1 branches: mask 1: too few pixels" in caplog.text


def test_a_branch_at_the_top_of_the_matchers_search_has_no_score(caplog):
    pair, masks = _textured_pair()
    depth = np.full(masks.masks[0].shape, FB / 30.0)
    # the matcher gives at most 31 px, below the source's bound of 48 px: the band's 30 px are at its top
    with caplog.at_level(logging.WARNING):
        quality = _quality(pair, masks, depth, search=(0.0, 31.0))
    assert "at the search range's limit" in quality.branches[0].quality_reason
    assert "largest the matcher can give, 31 px" in quality.branches[0].quality_reason
    assert "search range's limit" in caplog.text
    # the same disparities from a search that reaches beyond them are trusted
    assert _quality(pair, masks, depth, search=(0.0, 63.0)).branches[0].quality_reason is None


def test_the_real_matchers_search_is_the_one_checked():
    from stages.disparity.matchers import SgbmConfig, sgbm

    pair, masks = _textured_pair()
    config = BranchQualityConfig(min_pixels=50, axis_bin=10.0)
    depth = _branch_depths(masks, np.where(masks.masks[0], FB / 30.0, np.nan))
    reasons = {}
    for width in (32, 64):
        disparity = sgbm(SgbmConfig(num_disparities=width), pair)
        assert disparity.search == (0.0, width - 1.0)
        reference = photometric_depth(PhotometricDepthConfig(window=9), pair, masks, disparity)
        reasons[width] = branch_quality(config, depth, reference, disparity, pair).branches[0].quality_reason
    assert "at the search range's limit" in reasons[32] and reasons[64] is None


def test_a_disparity_without_a_search_has_no_top_to_pile_at():
    # a network's disparity (DEFOM's): the branch is the frame's nearest, at the source's bound of 48 px
    pair, masks = _textured_pair()
    quality = _quality(pair, masks, np.full(masks.masks[0].shape, FB / 48.0), matched_d=48.0)
    assert quality.branches[0].quality_reason is None and quality.branches[0].est_mask_mae_mm is not None


def test_the_reference_searches_as_far_as_the_matcher_did_beyond_the_sources_bound():
    """A branch nearer than the source expects (its bound 20 px; the band is at 30) that the matcher found: the
    reference's search reaches the matcher's top, not the bound, where the best ZNCC would be a false match."""
    from dataclasses import replace

    pair, masks = _textured_pair()
    near = replace(pair, max_disparity=20.0)
    for disparity in (_matched(pair, masks, 30.0, search=(0.0, 47.0)), _matched(pair, masks, 30.0)):  # SGBM's; a network's
        reference = photometric_depth(PhotometricDepthConfig(window=9), near, masks, disparity)
        z = reference.depths[0][reference.masks[0]]
        assert np.isfinite(z).mean() > 0.8 and np.median(np.abs(FB / z[np.isfinite(z)] - 30.0)) < 0.05


def test_a_depth_at_or_behind_the_camera_is_refused_and_a_bin_below_a_pixel_is_one():
    from dagpipe.errors import InputError
    from stages.metrics._quality import axis_profile

    pair, masks = _textured_pair()
    depth = np.full(masks.masks[0].shape, FB / 30.0)
    depth[52, 100] = 0.0
    with pytest.raises(InputError, match="branch 1's depth holds values of 0 mm or less"):
        _quality(pair, masks, depth)
    # a bin of 1e-12 px would be an array of 1e15 pieces: it is 1 px
    rows, cols = np.nonzero(masks.masks[0])
    z = np.random.default_rng(0).normal(2000.0, 5.0, rows.size)
    np.testing.assert_array_equal(axis_profile(rows, cols, z, 1e-12), axis_profile(rows, cols, z, 1.0))


def test_a_reference_matched_on_another_pair_is_refused():
    """The reference of another frame's pair (a miswired graph) would judge this frame by another scene."""
    from dagpipe.errors import InputError

    pair, masks = _textured_pair()
    other, _ = _textured_pair(seed=1)
    disparity = _matched(pair, masks, 30.0)
    reference = photometric_depth(PhotometricDepthConfig(window=9), other, masks, disparity)
    depths = _branch_depths(masks, np.where(masks.masks[0], FB / 30.0, np.nan))
    with pytest.raises(InputError, match="the reference was matched on another stereo pair"):
        branch_quality(BranchQualityConfig(min_pixels=50), depths, reference, disparity, pair)


def test_a_branch_in_the_unmatched_band_has_no_score():
    pair, masks = _textured_pair()
    disparity = _matched(pair, masks, 30.0)
    disparity.values[:, :200] = np.nan  # the matcher found nothing left of column 200: most of the mask
    reference = photometric_depth(PhotometricDepthConfig(window=9), pair, masks, disparity)
    depth = np.where(masks.masks[0], FB / 30.0, np.nan)
    record = branch_quality(BranchQualityConfig(min_pixels=50), _branch_depths(masks, depth), reference, disparity, pair).branches[0]
    assert record.est_mask_mae_mm is None and "unmatched band" in record.quality_reason


def test_without_sure_matches_the_noise_is_the_fallback_and_that_is_said(caplog):
    pair, masks = _textured_pair()
    flat = StereoPair(np.full_like(pair.left, 90), np.full_like(pair.right, 90), pair.calibration, max_disparity=48.0)
    with caplog.at_level(logging.WARNING):
        quality = _quality(flat, masks, np.full(masks.masks[0].shape, FB / 30.0))
    assert quality.noise_from == "fallback" and quality.noise_px == 0.25
    assert "not measured" in caplog.text
    assert quality.branches[0].est_matched_share == 0.0


def test_inputs_at_another_resolution_or_a_mask_missing_from_the_reference_are_refused_or_unscored(caplog):
    from dagpipe.errors import InputError

    pair, masks = _textured_pair()
    half = Disparity(np.full((60, 120), 30.0, np.float32))
    with pytest.raises(InputError, match="the disparity are 120x60 px but the stereo pair is 240x120 px"):
        photometric_depth(PhotometricDepthConfig(window=9), pair, masks, half)
    disparity = _matched(pair, masks, 30.0)
    reference = photometric_depth(PhotometricDepthConfig(window=9), pair, masks, disparity)
    other = MaskSet(masks.masks, masks.scores, np.array([7], np.int32))  # a mask the reference has no id for
    depths = _branch_depths(other, np.where(masks.masks[0], FB / 30.0, np.nan))
    with caplog.at_level(logging.WARNING):
        record = branch_quality(BranchQualityConfig(min_pixels=50), depths, reference, disparity, pair).branches[0]
    assert record.est_mask_mae_mm is None and record.support is None and "no segmenter mask" in record.quality_reason


def test_the_metrics_carry_the_score_and_leave_unscored_branches_out_of_the_averages():
    from stages.metrics.scores import MetricsConfig, metrics
    from stages.types import BranchQuality, QualityRecord

    pair, masks = _textured_pair()
    depths = _branch_depths(masks, np.where(masks.masks[0], FB / 30.0, np.nan))
    two = BranchDepths(np.array([1, 2], np.int32), np.repeat(depths.boxes, 2, axis=0), depths.masks * 2, depths.depths * 2, depths.shape)
    records = (QualityRecord(1, 12.0, support=0.5), QualityRecord(2, None, support=0.01, quality_reason="too few"))
    quality = BranchQuality(records, 0.2, "frame", two.digest())
    values = metrics(MetricsConfig(), two, quality=quality).values
    assert values["avg_est_mask_mae_mm"] == 12.0 and values["avg_support"] == pytest.approx(0.255)
    assert values["unscored_branches"] == 1 and values["est_noise_px"] == 0.2
    assert values["branches"][1]["quality_reason"] == "too few" and values["branches"][1]["est_mask_mae_mm"] is None


@pytest.mark.slow
def test_versions_are_judged_drawn_and_tuned_on_a_frame_without_truth(tmp_path, capsys):
    """A user's own frame (the Motorcycle pair as files, no truth): the score is an ablation's column and
    chart, and the objective a tuning minimises."""
    from dagpipe.cli import main
    from tests.conftest import ROOT, write
    from tests.stages.io.motorcycle_files import write_motorcycle_files

    moto = write_motorcycle_files(tmp_path / "Motorcycle")
    write(
        tmp_path / "mine.yaml",
        f"extends: {ROOT / 'graphs' / 'examples' / 'own_data.yaml'}\n"
        "nodes:\n"
        f"  stereo: {{config: {{left: {moto['im0.png']}, right: {moto['im1.png']}, calibration: {moto['calib.txt']}}}}}\n"
        f"  segment: {{config: {{path: {moto['masks.json']}}}}}\n",
    )
    scenes = "scenes: {node: stereo, seeds: null, conditions: {motorcycle: {}}}\n"
    write(
        tmp_path / "ablate.yaml",
        "name: own\nbase: mine.yaml\nskip: [figures]\nvariants:\n  - {name: no_guided_filter, drop: [guided_filter]}\n" + scenes,
    )
    assert main(["ablate", str(tmp_path / "ablate.yaml"), "--cache", str(tmp_path / "c"), "--out", str(tmp_path / "ab"), "-q"]) == 0
    for run in ("base+motorcycle", "no_guided_filter+motorcycle"):
        values = json.loads((tmp_path / "ab" / run / "metrics.json").read_text())
        assert values["avg_est_mask_mae_mm"] > 0 and "avg_gt_branch_mae_mm" not in values
    assert main(["report", str(tmp_path / "ab")]) == 0
    assert 'alt="avg_est_mask_mae_mm"' in (tmp_path / "ab" / "report.html").read_text()
    write(
        tmp_path / "tune.yaml",
        "name: own\nbase: mine.yaml\nskip: [figures]\nspace: {adaptive_bilateral.alpha_d: {low: 0.5, high: 3.0}}\n"
        "objective: {minimize: avg_est_mask_mae_mm}\ntrials: 3\nslices: 0\n" + scenes,
    )
    capsys.readouterr()
    assert main(["tune", str(tmp_path / "tune.yaml"), "--cache", str(tmp_path / "c"), "--out", str(tmp_path / "tu"), "-q"]) == 0
    tuning = json.loads((tmp_path / "tu" / "tuning.json").read_text())
    assert tuning["trials"] == 3 and tuning["train"]["tuned"] == pytest.approx(tuning["best_value"])
    assert math.isfinite(tuning["train"]["base"])  # the paper's alpha_d, scored on the same frame


def test_a_reference_without_noise_is_refused():
    """With no noise under the sure matches, a measured spread of 0 would leave a score no floor and its gain
    infinite."""
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="reference_noise_px"):
        BranchQualityConfig(reference_noise_px=0)


def test_a_score_of_other_branch_depths_is_refused_by_the_metrics():
    """metrics' branches and the quality's must be the same depth: else each branch carries another's score."""
    from dagpipe.errors import InputError
    from stages.metrics.scores import MetricsConfig, metrics

    pair, masks = _textured_pair()
    before = _branch_depths(masks, np.where(masks.masks[0], FB / 30.0, np.nan))
    after = before.with_depths([d + 5.0 for d in before.depths])  # a smoothing later in the chain
    quality = _quality(pair, masks, np.where(masks.masks[0], FB / 30.0, np.nan))
    assert metrics(MetricsConfig(), before, quality=quality).values["avg_est_mask_mae_mm"] > 0
    with pytest.raises(InputError, match="scored other branch depths"):
        metrics(MetricsConfig(), after, quality=quality)
