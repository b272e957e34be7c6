"""numba, set up once for the compiled kernels of every stage package.

The kernels (``_kernels`` beside the maths of :mod:`stages.depth`,
:mod:`stages.masks` and :mod:`stages.samples`) import this module, and they
are imported only inside the functions that need them, so importing the
stage modules (and starting the CLI) never pays for numba. Every kernel is
exact: it computes the same quantity as the equation its caller documents,
in the caller's arithmetic (float32 where the caller works in float32), and
is compiled once into numba's on-disk cache. Kernels take plain arrays and
fill preallocated outputs; validation and documentation of the maths live
with the callers.
"""

from __future__ import annotations

import os

import numba

__all__ = ["jit", "jit_parallel"]

# open3d (the point-cloud stage) loads a TBB older than numba accepts, and
# numba, which tries TBB first, would warn about it before settling on
# OpenMP; trying TBB last picks the same layer without the warning.
if "NUMBA_THREADING_LAYER_PRIORITY" not in os.environ:
    numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]  # type: ignore[attr-defined]  # numba.config sets its attributes at run time

jit = numba.njit(cache=True, nogil=True)
jit_parallel = numba.njit(cache=True, nogil=True, parallel=True)
