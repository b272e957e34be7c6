"""Multi-level ConvGRU update block of DEFOM-Stereo.

Three ConvGRUs at strides 4, 8 and 16 (RAFT-Stereo's multilevel update
[Lip21]_) are updated coarse-to-fine: the 1/16 GRU sees the 2x-pooled 1/8
state, the 1/8 GRU the pooled 1/4 state and the upsampled 1/16 state, and the
1/4 GRU the motion features (correlation and disparity encodings) and the
upsampled 1/8 state.  A head on the 1/4 state predicts one value per pixel,
and a second head the convex-upsampling weights.

DEFOM-Stereo uses two such blocks [Jia25]_, identical but for the number of
correlation channels: the *scale* block, whose output ``x`` multiplies the
disparity by ``relu6(exp(x / 4))``, and the *delta* block, whose output is
added to it.  The caller applies that interpretation.

References
----------
.. [Lip21] L. Lipson, Z. Teed and J. Deng, "RAFT-Stereo: Multilevel Recurrent
   Field Transforms for Stereo Matching", 3DV 2021.
.. [Jia25] J. Jiang et al., "DEFOM-Stereo: Depth Foundation Model Based
   Stereo Matching", arXiv 2501.09466, 2025.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from .dpt import resize

__all__ = ["UpdateBlock"]


class _ConvGRU(nn.Module):
    def __init__(self, hidden_dim: int, input_dim: int) -> None:
        super().__init__()
        self.convz = nn.Conv2d(hidden_dim + input_dim, hidden_dim, 3, padding=1)
        self.convr = nn.Conv2d(hidden_dim + input_dim, hidden_dim, 3, padding=1)
        self.convq = nn.Conv2d(hidden_dim + input_dim, hidden_dim, 3, padding=1)

    def forward(self, h: torch.Tensor, context: Sequence[torch.Tensor], *inputs: torch.Tensor) -> torch.Tensor:
        """One GRU step; ``context`` holds the precomputed (z, r, q) biases."""
        cz, cr, cq = context
        x = torch.cat(inputs, dim=1)
        hx = torch.cat([h, x], dim=1)
        z = torch.sigmoid(self.convz(hx) + cz)
        r = torch.sigmoid(self.convr(hx) + cr)
        q = torch.tanh(self.convq(torch.cat([r * h, x], dim=1)) + cq)
        return (1 - z) * h + z * q


class _MotionEncoder(nn.Module):
    """Correlation and disparity encodings, 127 channels plus the disparity."""

    def __init__(self, corr_planes: int) -> None:
        super().__init__()
        self.convc1 = nn.Conv2d(corr_planes, 64, 1)
        self.convc2 = nn.Conv2d(64, 64, 3, padding=1)
        self.convd1 = nn.Conv2d(1, 64, 7, padding=3)
        self.convd2 = nn.Conv2d(64, 64, 3, padding=1)
        self.conv = nn.Conv2d(128, 127, 3, padding=1)

    def forward(self, disp: torch.Tensor, corr: torch.Tensor) -> torch.Tensor:
        c = F.relu(self.convc2(F.relu(self.convc1(corr))))
        d = F.relu(self.convd2(F.relu(self.convd1(disp))))
        return torch.cat([F.relu(self.conv(torch.cat([c, d], dim=1))), disp], dim=1)


class _DispHead(nn.Module):
    def __init__(self, hidden_dim: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(hidden_dim, 256, 3, padding=1)
        self.conv2 = nn.Conv2d(256, 1, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv2(F.relu(self.conv1(x)))


def _pool2x(x: torch.Tensor) -> torch.Tensor:
    return F.avg_pool2d(x, 3, stride=2, padding=1)


class UpdateBlock(nn.Module):
    """Multilevel GRU update.

    Parameters
    ----------
    corr_planes : int
        Channels of the correlation lookup it consumes.
    hidden_dim : int
        Channels of every GRU state and context map.
    upsample : int
        Convex-upsampling factor (the mask head predicts ``9 * upsample**2``
        weights per pixel).
    """

    def __init__(self, corr_planes: int, hidden_dim: int, upsample: int) -> None:
        super().__init__()
        self.encoder = _MotionEncoder(corr_planes)
        self.gru08 = _ConvGRU(hidden_dim, 128 + hidden_dim)
        self.gru16 = _ConvGRU(hidden_dim, 2 * hidden_dim)
        self.gru32 = _ConvGRU(hidden_dim, hidden_dim)
        self.disp_head = _DispHead(hidden_dim)
        self.mask = nn.Sequential(
            nn.Conv2d(hidden_dim, 256, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(256, 9 * upsample**2, 1),
        )

    def forward(
        self,
        net: Sequence[torch.Tensor],
        context: Sequence[Sequence[torch.Tensor]],
        corr: torch.Tensor,
        disp: torch.Tensor,
        *,
        with_mask: bool,
    ) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor | None]:
        """New states ``[h4, h8, h16]``, the head output and (if asked) the mask logits."""
        h4, h8, h16 = net
        h16 = self.gru32(h16, context[2], _pool2x(h8))
        h8 = self.gru16(h8, context[1], _pool2x(h4), resize(h16, h8.shape[2:]))
        h4 = self.gru08(h4, context[0], self.encoder(disp, corr), resize(h8, h4.shape[2:]))
        # the 0.25 factor is part of the trained model (it balanced gradients)
        mask = 0.25 * self.mask(h4) if with_mask else None
        return [h4, h8, h16], self.disp_head(h4), mask
