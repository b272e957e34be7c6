"""1-D all-pairs correlation volume and its two lookups (DEFOM-Stereo).

For left features :math:`f_1` and right features :math:`f_2` (``C``
channels, stride 4) the volume holds, for every row ``y``,

.. math:: V(y, x_1, x_2) = \\frac{\\langle f_1(y, x_1), f_2(y, x_2)\\rangle}{\\sqrt{C}},

pooled along :math:`x_2` by 2 for each further pyramid level [Lip21]_.  At a
pixel ``x`` with disparity ``d`` the volume is read by linear interpolation
along :math:`x_2`, zero outside the row:

* *displacement lookup*: ``V_l((x - d) / 2^l + k)`` for every level ``l`` and
  ``k = -r..r``;
* *scale lookup* [Jia25]_: ``V_0(x - s d + k)`` for every ``s`` of the scale
  list and ``k = -r_s..r_s``, which lets the scale block test whether the
  whole disparity should be stretched or shrunk.

Channels are ordered level- (or scale-) major, offset-minor.

References
----------
.. [Lip21] L. Lipson, Z. Teed and J. Deng, "RAFT-Stereo: Multilevel Recurrent
   Field Transforms for Stereo Matching", 3DV 2021.
.. [Jia25] J. Jiang et al., "DEFOM-Stereo: Depth Foundation Model Based
   Stereo Matching", arXiv 2501.09466, 2025.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence

import torch
import torch.nn.functional as F

__all__ = ["CorrelationVolume"]


def _without_autocast(device: torch.device) -> contextlib.AbstractContextManager:
    # the volume is matched at sub-pixel precision, so it stays float32 even
    # when the networks run under autocast; meta tensors (shape checks) have
    # no autocast state to switch off
    if device.type == "meta":
        return contextlib.nullcontext()
    return torch.autocast(device.type, enabled=False)


def _sample_rows(volume: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Linear interpolation of each row of ``volume`` ``(R, W)`` at ``x`` ``(R, K)``.

    Taps outside ``[0, W - 1]`` contribute zero, as with zero-padded
    ``grid_sample``.
    """
    width = volume.shape[1]
    x0 = torch.floor(x)
    w1 = x - x0
    i0 = x0.long()
    taps = torch.stack([i0, i0 + 1], dim=-1).flatten(1)
    inside = (taps >= 0) & (taps < width)
    values = volume.gather(1, taps.clamp(0, width - 1)) * inside
    v0, v1 = values.view(*x.shape, 2).unbind(-1)
    return v0 * (1 - w1) + v1 * w1


class CorrelationVolume:
    """Correlation pyramid of one stereo pair with both lookups.

    Parameters
    ----------
    left, right : Tensor
        Matching features ``(N, C, H, W)``; computed in float32.
    levels : int
        Pyramid levels of the displacement lookup.
    radius : int
        Half-width of the displacement lookup window.
    scales : sequence of float
        Disparity scale factors of the scale lookup.
    scale_radius : int
        Half-width of the scale lookup window.
    """

    def __init__(
        self,
        left: torch.Tensor,
        right: torch.Tensor,
        *,
        levels: int,
        radius: int,
        scales: Sequence[float],
        scale_radius: int,
    ) -> None:
        n, c, h, w = left.shape
        with _without_autocast(left.device):
            volume = torch.matmul(left.float().permute(0, 2, 3, 1), right.float().permute(0, 2, 1, 3)) / c**0.5
        self._shape = (n, h, w)
        self._pyramid = [volume.reshape(n * h * w, right.shape[3])]
        for _ in range(1, levels):
            self._pyramid.append(F.avg_pool1d(self._pyramid[-1][:, None], 2, stride=2)[:, 0])
        self._columns = torch.arange(w, dtype=torch.float32, device=left.device).repeat(n * h)[:, None]
        self._offsets = torch.arange(-radius, radius + 1, dtype=torch.float32, device=left.device)
        self._scale_offsets = torch.arange(-scale_radius, scale_radius + 1, dtype=torch.float32, device=left.device)
        self._scales = torch.tensor(list(scales), dtype=torch.float32, device=left.device)

    def _to_map(self, samples: torch.Tensor) -> torch.Tensor:
        n, h, w = self._shape
        return samples.view(n, h, w, -1).permute(0, 3, 1, 2).contiguous()

    def displacement(self, disp: torch.Tensor) -> torch.Tensor:
        """Windows around ``x - d`` on every level, ``(N, levels (2r+1), H, W)``."""
        target = self._columns - disp.reshape(-1, 1).float()
        samples = [_sample_rows(volume, self._offsets + target / 2**level) for level, volume in enumerate(self._pyramid)]
        return self._to_map(torch.cat(samples, dim=1))

    def scaled(self, disp: torch.Tensor) -> torch.Tensor:
        """Windows around ``x - s d`` for every scale ``s``, ``(N, S (2r_s+1), H, W)``."""
        d = disp.reshape(-1, 1, 1).float()
        x = (self._scale_offsets + self._columns[:, :, None]) - self._scales[:, None] * d
        return self._to_map(_sample_rows(self._pyramid[0], x.flatten(1)))
