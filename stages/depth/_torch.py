"""The window statistics of :mod:`stages.depth._statistics` in torch, for a GPU that DEFOM and SAM3 already use.

The same maths as the compiled kernel (:func:`stages.depth._kernels.window_stats`), to the bit: order
statistics and float32 arithmetic in the same order, so that a graph gives the same depths on either
(tested on CPU torch against the kernel). The windows of a bounded number of pixels are gathered at a
time, sorted along the window (invalid entries as +inf, last), and the median, the MAD and the band
count read off the sorted rows.
"""

from __future__ import annotations

import numpy as np
import torch

from stages.depth._windows import padded_for_windows

__all__ = ["window_stats"]

# window entries gathered at once: 16 M float32 (64 MB), a few times that while sorting
_GATHER_VALUES = 1 << 24


def _middle(ordered: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """Per row of the sorted ``ordered``, half the sum of its entries ``low`` and ``high`` (numpy's median of an
    even count; the entry itself for an odd one), in float32."""
    return 0.5 * (ordered.gather(1, low[:, None])[:, 0] + ordered.gather(1, high[:, None])[:, 0])


def window_stats(
    values: np.ndarray,
    valid: np.ndarray,
    window: int,
    *,
    with_mad: bool,
    band: float | None,
    device: str,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`stages.depth._kernels.window_stats` on torch ``device``: the same outputs, to the bit."""
    image = torch.from_numpy(padded_for_windows(values, valid, window // 2)).to(device)
    rows, cols = (torch.from_numpy(a).to(device) for a in np.nonzero(valid))
    offsets = torch.arange(window, device=device)
    dy, dx = (a.reshape(-1) for a in torch.meshgrid(offsets, offsets, indexing="ij"))
    limit = torch.tensor(-1.0 if band is None else band, dtype=torch.float32, device=device)
    medians, mads, counts, in_bands = [], [], [], []
    step = max(1, _GATHER_VALUES // (window * window))
    for start in range(0, rows.numel(), step):
        gathered = image[rows[start : start + step, None] + dy, cols[start : start + step, None] + dx]
        ordered = torch.sort(gathered, dim=1).values
        count = torch.isfinite(ordered).sum(dim=1)
        low, high = (count - 1) // 2, count // 2
        median = _middle(ordered, low, high)
        medians.append(median)
        counts.append(count)
        if not with_mad:
            continue
        deviation = ordered - median[:, None]
        mad = _middle(torch.sort(deviation.abs(), dim=1).values, low, high)
        mads.append(mad)
        if band is not None:
            spread = limit * mad
            in_bands.append(((deviation <= spread[:, None]) & (-deviation <= spread[:, None])).sum(dim=1))

    def joined(parts: list[torch.Tensor], dtype: type) -> np.ndarray:
        return torch.cat(parts).cpu().numpy().astype(dtype, copy=False) if parts else np.empty(0, dtype=dtype)

    return (
        joined(medians, np.float32),
        joined(mads, np.float32),
        joined(counts, np.intp),
        joined(in_bands, np.intp),
    )
