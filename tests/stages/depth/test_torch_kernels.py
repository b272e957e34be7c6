"""The torch twins of the compiled window statistics give the same values, to the bit, on CPU torch; a stage asked
for a GPU that is not there says so."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dagpipe.errors import InputError
from stages.depth import _kernels, _local, _torch
from stages.depth.denoise import (
    LocalMadConfig,
    MedianSmoothConfig,
    SpatialConsensusConfig,
    local_mad,
    median_smooth,
    spatial_consensus,
)
from stages.types import BranchDepths
from tests.stages.depth._support import _scene

torch.set_num_threads(1)


@pytest.mark.parametrize("window", [1, 3, 7, 11])
def test_window_stats_are_the_compiled_kernels(window):
    rng = np.random.default_rng(window)
    for trial in range(8):
        h, w = int(rng.integers(1, 40)), int(rng.integers(1, 60))
        values = rng.normal(1500, 30, (h, w)).astype(np.float32)
        if trial % 2:
            values = np.round(values / 5) * 5  # ties, and a MAD of 0
        valid = rng.random((h, w)) < rng.uniform(0.0, 1.0) if trial else np.zeros((h, w), bool)
        for with_mad, band in ((False, None), (True, None), (True, 2.9652)):
            compiled = _kernels.window_stats(values, valid, window, with_mad=with_mad, band=band)
            twin = _torch.window_stats(values, valid, window, with_mad=with_mad, band=band, device="cpu")
            for a, b in zip(compiled, twin):
                assert a.dtype == b.dtype and np.array_equal(a, b), (window, trial, with_mad, band)


def test_the_filters_give_the_same_depths_on_torch():
    depth, mask = _scene(3, (70, 90))
    for consensus in ("density", "window", "neighbours"):
        expected = _local.spatial_consensus(depth, mask, consensus=consensus)
        assert np.array_equal(_local.spatial_consensus(depth, mask, consensus=consensus, device="cpu"), expected, equal_nan=True)
    expected = _local.median_smooth(depth, mask)
    assert np.array_equal(_local.median_smooth(depth, mask, device="cpu"), expected, equal_nan=True)
    expected = _local.local_mad(depth, mask)
    assert np.array_equal(_local.local_mad(depth, mask, device="cpu"), expected, equal_nan=True)
    assert not np.array_equal(expected, depth, equal_nan=True)  # the scene's spikes were replaced: the test compares work


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
@pytest.mark.parametrize(
    ("stage", "config"), [(spatial_consensus, SpatialConsensusConfig), (local_mad, LocalMadConfig), (median_smooth, MedianSmoothConfig)]
)
def test_a_gpu_that_is_not_there_is_a_clear_error(stage, config):
    depth, mask = _scene(0)
    branches = BranchDepths(np.array([1], np.int32), np.array([[0, 0, 60, 40]], np.int32), (mask,), (depth,), mask.shape)
    with pytest.raises(InputError, match="device is 'cuda' but torch sees no GPU"):
        stage(config(device="cuda"), branches)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_on_the_gpu_the_depths_are_the_compiled_kernels():
    depth, mask = _scene(3, (300, 400))
    assert np.array_equal(_local.spatial_consensus(depth, mask, device="cuda"), _local.spatial_consensus(depth, mask), equal_nan=True)
    assert np.array_equal(_local.local_mad(depth, mask, device="cuda"), _local.local_mad(depth, mask), equal_nan=True)
    assert np.array_equal(_local.median_smooth(depth, mask, device="cuda"), _local.median_smooth(depth, mask), equal_nan=True)
