"""V6's depth filters (the paper's Sec. V6): global MAD, spatial consensus, local MAD, the guidance image, the guided filter and the adaptive bilateral."""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest
from skimage.color import rgb2lab

from stages.depth import _bilateral, _local
from stages.depth._bilateral import adaptive_bilateral, branch_sigma_d
from stages.depth._global import mad_global
from stages.depth._guided import guidance_image, guided_filter
from stages.depth._local import local_mad, spatial_consensus
from tests.stages.depth._support import (
    READINGS,
    _bilateral_reference,
    _bits,
    _flying_cluster,
    _guidance,
    _guided_reference,
    _plane,
    _ramp,
    _row,
    _scene,
    _two_planes,
    _window_values,
    _with_threads,
    needs_two_threads,
)


class TestMadGlobal:
    def test_planted_outliers_replaced_inliers_alone(self):
        rng = np.random.default_rng(1)
        depth = (1000 + rng.uniform(-2, 2, (30, 40))).astype(np.float32)
        mask = np.ones(depth.shape, dtype=bool)
        mask[:, :3] = False
        planted = [(4, 10), (20, 33), (11, 25)]
        for (y, x), offset in zip(planted, (50.0, -40.0, 25.0)):
            depth[y, x] += offset
        median = np.float32(np.median(depth[mask].astype(np.float64)))
        out = mad_global(depth, mask)
        inliers = mask.copy()
        for y, x in planted:
            assert out[y, x] == median
            inliers[y, x] = False
        np.testing.assert_array_equal(_bits(out[inliers]), _bits(depth[inliers]))

    # Round 1: median 7, MAD 4 -> the 100s go, 22 (m = 2.5) stays; round 2:
    # MAD 2 -> 22 (m = 5.1) goes too.
    values = [*range(11), 22, 100, 100, 100]

    def test_one_round(self):
        depth, mask = _row(self.values)
        out = mad_global(depth, mask, max_rounds=1)
        np.testing.assert_array_equal(out[0], [*range(11), 22, 7, 7, 7])

    def test_later_rounds_use_updated_statistics(self):
        depth, mask = _row(self.values)
        out = mad_global(depth, mask)
        np.testing.assert_array_equal(out[0], [*range(11), 7, 7, 7, 7])

    def test_tau(self):
        depth, mask = _row(self.values)
        np.testing.assert_array_equal(mad_global(depth, mask, tau_mad=20.0)[0], self.values)


class TestSpatialConsensus:
    @pytest.mark.parametrize("consensus", READINGS)
    def test_isolated_spike_replaced(self, consensus):
        depth = _plane((30, 40), seed=2, noise=2.0)
        mask = np.ones(depth.shape, dtype=bool)
        depth[15, 20] = 1060.0  # plausible branch-wide, but alone
        out = spatial_consensus(depth, mask, consensus=consensus)
        assert out[15, 20] == np.median(_window_values(depth, mask, 15, 20, 11))

    @pytest.mark.parametrize("consensus", READINGS)
    def test_real_depth_step_kept(self, consensus):
        depth, mask = _two_planes(seed=3)
        out = spatial_consensus(depth, mask, consensus=consensus)
        side = np.where(np.arange(40) < 20, 1000.0, 1500.0)
        assert np.all(np.abs(out - side) < 20), "a pixel moved to the other plane"
        np.testing.assert_array_equal(out[:, 18:22], depth[:, 18:22])

    def test_no_consensus_no_replacement(self):
        depth = _plane((30, 40), seed=2, noise=2.0)
        mask = np.ones(depth.shape, dtype=bool)
        depth[15, 20] = 1060.0
        # some noisy neighbours always fall outside +-2 sigma, so rho < 1
        out = spatial_consensus(depth, mask, min_consensus=1.0)
        assert out[15, 20] == depth[15, 20]

    def test_only_inconsistent_pixels_change(self):
        depth, mask = _scene(seed=4)
        out = spatial_consensus(depth, mask)
        valid = mask & np.isfinite(depth)
        changed = valid & (out != depth)
        assert changed.any()
        for y, x in zip(*np.nonzero(changed)):
            values = _window_values(depth, mask, y, x, 11)
            median = np.median(values)
            sigma = 1.4826 * np.median(np.abs(values - median))
            assert abs(depth[y, x] - median) > 2.0 * sigma
            assert out[y, x] == median

    def test_cluster_removed_that_local_mad_keeps(self):
        depth, mask, cluster = _flying_cluster()
        out = spatial_consensus(depth, mask)
        assert np.all(np.abs(out[cluster] - 1000.0) < 10.0), "a flying pixel of the cluster survived"
        kept = local_mad(depth, mask)[cluster] == depth[cluster]
        assert kept.sum() >= 5, "local MAD (7x7) alone removes a 5x5 cluster: the toy shows nothing"

    def test_density_rho_and_gamma_change_the_output(self):
        depth, mask, _ = _flying_cluster()
        by_rho = [spatial_consensus(depth, mask, min_consensus=r) for r in (0.3, 0.5, 0.7, 0.9)]
        changed = [int((out != depth).sum()) for out in by_rho]
        assert changed == sorted(changed, reverse=True) and len(set(changed)) == 4, changed
        by_gamma = [int((spatial_consensus(depth, mask, gamma=g) != depth).sum()) for g in (1.5, 2.0, 3.0)]
        assert len(set(by_gamma)) == 3, by_gamma

    def test_density_counts_neighbours_against_the_pixel(self):
        # Eq. (consistent) in i's window and farther than gamma*sigma from Z_i, over all neighbours
        depth, mask, _ = _flying_cluster()
        rho = 0.7
        out = spatial_consensus(depth, mask, min_consensus=rho)
        for y, x in [(20, 30), (18, 28), (5, 5), (19, 31)]:
            values = _window_values(depth, mask, y, x, 11)
            median = np.median(values)
            sigma = 1.4826 * np.median(np.abs(values - median))
            others = np.delete(values, np.flatnonzero(values == depth[y, x])[:1])
            agree = (np.abs(others - median) <= 2.0 * sigma) & (np.abs(others - depth[y, x]) > 2.0 * sigma)
            outlier = abs(depth[y, x] - median) > 2.0 * sigma and agree.mean() >= rho
            assert (out[y, x] != depth[y, x]) == outlier, (y, x)

    def test_density_in_bounded_chunks_is_the_same(self, monkeypatch):
        depth, mask = _scene(seed=7)
        whole = spatial_consensus(depth, mask)
        monkeypatch.setattr(_local, "_GATHER_VALUES", 121 * 3)  # three windows at a time
        np.testing.assert_array_equal(spatial_consensus(depth, mask), whole)

    def test_window_reading_is_vacuous(self):
        # the reading the issue found: rho_i >= 0.5 always, so min_consensus up to 0.5 decides nothing
        depth, mask, _ = _flying_cluster()
        outs = [spatial_consensus(depth, mask, min_consensus=r, consensus="window") for r in (0.0, 0.3, 0.5)]
        np.testing.assert_array_equal(outs[0], outs[1])
        np.testing.assert_array_equal(outs[0], outs[2])

    def test_bad_consensus(self):
        depth, mask = _two_planes(seed=3)
        with pytest.raises(ValueError, match="consensus"):
            spatial_consensus(depth, mask, consensus="global")


class TestLocalMad:
    def test_local_spike_replaced_inliers_alone(self):
        rng = np.random.default_rng(6)
        depth = (_ramp() + rng.uniform(-0.5, 0.5, _ramp().shape)).astype(np.float32)
        mask = np.ones(depth.shape, dtype=bool)
        depth[8, 9] += 15.0  # well inside the branch's range, locally off
        out = local_mad(depth, mask)
        expected = depth.copy()
        expected[8, 9] = np.median(_window_values(depth, mask, 8, 9, 7))
        np.testing.assert_array_equal(out, expected)

    def test_tau(self):
        rng = np.random.default_rng(6)
        depth = (_ramp() + rng.uniform(-0.5, 0.5, _ramp().shape)).astype(np.float32)
        depth[8, 9] += 15.0
        out = local_mad(depth, np.ones(depth.shape, dtype=bool), tau_l=100.0)
        np.testing.assert_array_equal(out, depth)


class TestGuidanceImage:
    def test_channels_against_skimage(self):
        rng = np.random.default_rng(7)
        image = rng.integers(0, 256, (9, 11, 3), dtype=np.uint8)
        lab = rgb2lab(image)
        gray = image @ np.array([0.299, 0.587, 0.114]) / 255
        references = [gray, lab[..., 0] / 100, (lab[..., 1] + 128) / 255, (lab[..., 2] + 128) / 255]
        for k, reference in enumerate(references):
            weights = [0.0] * 4
            weights[k] = 1.0
            np.testing.assert_allclose(guidance_image(image, weights=weights), reference, atol=2e-3)

    def test_default_weights(self):
        image = np.array([[[255, 255, 255], [0, 0, 0]]], dtype=np.uint8)
        out = guidance_image(image)
        assert out.dtype == np.float32 and out.shape == (1, 2)
        np.testing.assert_allclose(out, [[0.7 + 0.3 * 128 / 255, 0.3 * 128 / 255]], atol=1e-5)

    def test_weights_are_normalised(self):
        image = np.random.default_rng(8).integers(0, 256, (5, 6, 3), dtype=np.uint8)
        np.testing.assert_allclose(guidance_image(image, weights=(0.8, 0.6, 0.3, 0.3)), guidance_image(image), rtol=1e-6)

    def test_a_crops_guidance_is_the_crop_of_the_images(self):
        """The guided_filter stage computes the guidance on each branch's crop only: a per-pixel map, whatever
        the crop's position and width (OpenCV's vector paths and their scalar tails agree to the bit)."""
        rng = np.random.default_rng(9)
        image = rng.integers(0, 256, (120, 700, 3), dtype=np.uint8)
        whole = guidance_image(image)
        for _ in range(200):
            y0, x0 = rng.integers(0, 119), rng.integers(0, 699)
            y1, x1 = y0 + rng.integers(1, 40), x0 + rng.integers(1, 300)
            assert np.array_equal(guidance_image(image[y0:y1, x0:x1]), whole[y0:y1, x0:x1])

    @pytest.mark.parametrize(
        "weights",
        [(0.5, 0.5, 0.0), (0.4, 0.3, 0.15, -0.15), (0, 0, 0, 0), (0.4, math.nan, 0.1, 0.1), "abcd"],
    )
    def test_bad_weights(self, weights):
        with pytest.raises(ValueError, match="weights"):
            guidance_image(np.zeros((2, 2, 3), np.uint8), weights=weights)

    @pytest.mark.parametrize("image", [np.zeros((2, 2, 3), np.float32), np.zeros((2, 2), np.uint8)])
    def test_bad_image(self, image):
        with pytest.raises(ValueError, match="image"):
            guidance_image(image)


class TestGuidedFilter:
    def test_matches_window_by_window_reference(self):
        depth, mask = _scene(seed=5, shape=(12, 14))
        guidance = _guidance(depth.shape)
        out = guided_filter(depth, mask, guidance, radius=2, eps=0.01)
        valid = mask & np.isfinite(depth)
        reference = _guided_reference(depth, mask, guidance, 2, 0.01)
        np.testing.assert_allclose(out[valid], reference[valid], rtol=0, atol=1e-3)

    def _edge(self):
        depth = _plane((30, 40), seed=4, noise=1.0)
        depth[:, 20:] += 100
        guidance = np.full(depth.shape, 0.2, dtype=np.float32)
        guidance[:, 20:] = 0.8
        return depth, np.ones(depth.shape, dtype=bool), guidance

    def test_keeps_a_depth_edge_on_a_colour_edge(self):
        depth, mask, guidance = self._edge()
        out = guided_filter(depth, mask, guidance)
        side = np.where(np.arange(40) < 20, 1000.0, 1100.0)
        assert np.max(np.abs(out - side)) < 10  # eps blurs a 100 mm step by a few mm

    def test_flat_guidance_blurs_the_same_edge(self):
        depth, mask, _ = self._edge()
        out = guided_filter(depth, mask, np.full(depth.shape, 0.5))
        side = np.where(np.arange(40) < 20, 1000.0, 1100.0)
        assert np.max(np.abs(out - side)) > 30

    def test_smooths_noise_on_a_flat_region(self):
        depth = _plane((40, 40), seed=5, noise=5.0)
        guidance = np.full(depth.shape, 0.5, dtype=np.float32)
        out = guided_filter(depth, np.ones(depth.shape, dtype=bool), guidance)
        assert out[5:-5, 5:-5].std() < 0.3 * depth[5:-5, 5:-5].std()

    def test_zero_eps_flat_guidance_is_a_masked_box_mean(self):
        # flat guidance: a = 0 (not 0/0), so q is the mean of window means
        depth, mask = _scene(seed=6, shape=(10, 12))
        out = guided_filter(depth, mask, np.full(depth.shape, 0.5), radius=1, eps=0.0)
        valid = mask & np.isfinite(depth)
        means = np.full(depth.shape, np.nan)
        for y, x in zip(*np.nonzero(valid)):
            means[y, x] = _window_values(depth, mask, y, x, 3).astype(np.float64).mean()
        for y, x in zip(*np.nonzero(valid)):
            expected = _window_values(means, mask, y, x, 3).mean()
            np.testing.assert_allclose(out[y, x], expected, atol=1e-3)

    def test_bad_guidance(self):
        depth, mask = _scene(shape=(10, 12))
        with pytest.raises(ValueError, match="guidance"):
            guided_filter(depth, mask, np.zeros((10, 13)))
        guidance = np.zeros((10, 12))
        guidance[mask] = np.nan
        with pytest.raises(ValueError, match="guidance"):
            guided_filter(depth, mask, guidance)


class TestAdaptiveBilateral:
    @pytest.mark.parametrize("footprint", ["disc", "square"])
    def test_matches_the_equation(self, footprint):
        depth, mask = _scene(seed=7, shape=(12, 15))
        valid = mask & np.isfinite(depth)
        out = adaptive_bilateral(depth, mask, sigma_s=2.0, radius=3, footprint=footprint)
        sigma_d = branch_sigma_d(depth, mask)
        reference = _bilateral_reference(depth, mask, sigma_d, 2.0, 3, footprint == "disc")
        np.testing.assert_allclose(out[valid], reference[valid], rtol=0, atol=2e-3)

    def test_matches_the_equation_across_row_blocks(self):
        # taller than several of the kernel's row blocks
        depth, mask = _scene(seed=11, shape=(3 * _bilateral._BILATERAL_BLOCK + 5, 14))
        valid = mask & np.isfinite(depth)
        out = adaptive_bilateral(depth, mask, sigma_s=2.0, radius=3)
        reference = _bilateral_reference(depth, mask, branch_sigma_d(depth, mask), 2.0, 3, True)
        np.testing.assert_allclose(out[valid], reference[valid], rtol=0, atol=2e-3)

    def test_float32_exponential_is_accurate(self):
        from stages.depth._kernels import _exp_nonpositive

        @numba.njit
        def exp_all(t, out):
            for i in range(t.size):
                out[i] = _exp_nonpositive(t[i])

        t = -np.concatenate([np.linspace(0, 90, 200_001), [1e3, 1e36]]).astype(np.float32)
        got = np.empty_like(t)
        exp_all(t, got)
        exact = np.exp(t.astype(np.float64))
        normal = t >= -87
        np.testing.assert_allclose(got[normal], exact[normal], rtol=2.5e-7, atol=0)
        assert np.all(got[~normal] == 0) and got[0] == 1

    @needs_two_threads
    def test_thread_count_does_not_change_the_answer(self):
        depth, mask = _scene(seed=12, shape=(120, 90))
        one = _with_threads(1, adaptive_bilateral, depth, mask)
        two = _with_threads(2, adaptive_bilateral, depth, mask)
        np.testing.assert_array_equal(_bits(one), _bits(two))

    def test_default_radius_is_two_sigma(self):
        depth, mask = _scene(seed=8, shape=(30, 30))
        default = adaptive_bilateral(depth, mask, sigma_s=2.5)
        explicit = adaptive_bilateral(depth, mask, sigma_s=2.5, radius=5)
        np.testing.assert_array_equal(default, explicit)
        assert not np.array_equal(default, adaptive_bilateral(depth, mask, sigma_s=2.5, radius=4))

    def test_sigma_d_follows_the_branch_mad(self):
        noise = np.random.default_rng(9).normal(0, 1, (20, 30))
        mask = np.ones(noise.shape, dtype=bool)
        mask[:4] = False
        narrow = (1000 + 3 * noise).astype(np.float32)
        wide = (1000 + 6 * noise).astype(np.float32)
        values = narrow[mask].astype(np.float64)
        mad = np.median(np.abs(values - np.median(values)))
        assert branch_sigma_d(narrow, mask) == pytest.approx(1.5 * 1.4826 * mad, rel=1e-9)
        sigma_d = branch_sigma_d(narrow, mask)
        assert branch_sigma_d(wide, mask) == pytest.approx(2 * sigma_d, rel=1e-4)
        assert branch_sigma_d(narrow, mask, alpha_d=3.0) == pytest.approx(2 * sigma_d)
        assert math.isnan(branch_sigma_d(narrow, np.zeros_like(mask)))

    def test_reduces_noise_on_a_plane(self):
        depth = _plane((40, 50), seed=10, noise=5.0)
        out = adaptive_bilateral(depth, np.ones(depth.shape, dtype=bool))
        assert out.std() < 0.5 * depth.std()
        assert abs(float(out.mean()) - float(depth.mean())) < 0.5
