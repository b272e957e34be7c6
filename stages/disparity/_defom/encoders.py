"""Image encoders of DEFOM-Stereo: depth branch, matching and context CNNs.

* :class:`DefomEncoder` resizes the stereo pair to the Depth Anything V2
  input size, runs the DINOv2 backbone and both DPT heads, and turns the
  relative inverse depth into the initial disparity [Jia25]_

  .. math:: d_0 = \\frac{\\hat z}{\\max \\hat z} \\, s \\, W_4 + 0.01,

  with ``s = idepth_scale`` and :math:`W_4` the width of the 1/4 grid.
* :class:`FeatureEncoder` (instance norm) and :class:`ContextEncoder` (batch
  norm) are the RAFT-Stereo residual CNNs [Lip21]_ at stride 4; each adds
  a conv-norm-ReLU projection of the depth-branch features to its own maps.

Some norm layers exist only so that official checkpoints load strictly: a
:class:`_ConvBlock` owns three norms but applies the first, and a residual
block's ``norm3`` is the same module as ``downsample.1`` (so a checkpoint's
``downsample.1`` entry, loaded last, is the value in effect).

References
----------
.. [Lip21] L. Lipson, Z. Teed and J. Deng, "RAFT-Stereo: Multilevel Recurrent
   Field Transforms for Stereo Matching", 3DV 2021.
.. [Jia25] J. Jiang et al., "DEFOM-Stereo: Depth Foundation Model Based
   Stereo Matching", arXiv 2501.09466, 2025.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from .dinov2 import PATCH, VIT_SPECS, DinoViT
from .dpt import DepthHead, FeatureHead

__all__ = ["ContextEncoder", "DefomEncoder", "FeatureEncoder", "depth_anything_size"]

Norm = Literal["batch", "instance"]

# Depth Anything V2 sees 3.5 x the 1/4 grid (= 14 px per stride-4 cell / 4),
# rounded up to whole patches, and at most this many pixels on a side.
_DA_SCALE = 3.5
_DA_MAX_SIDE = 2688

_DPT_CONFIGS: dict[str, tuple[int, tuple[int, int, int, int]]] = {
    "vits": (64, (48, 96, 192, 384)),
    "vitb": (128, (96, 192, 384, 768)),
    "vitl": (256, (256, 512, 1024, 1024)),
}


def _norm(kind: Norm, channels: int) -> nn.Module:
    return nn.BatchNorm2d(channels) if kind == "batch" else nn.InstanceNorm2d(channels)


class _ConvBlock(nn.Module):
    def __init__(self, in_planes: int, planes: int, norm: Norm) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_planes, planes, 3, padding=1)
        self.norm1 = _norm(norm, planes)
        self.norm2 = _norm(norm, planes)
        if in_planes != planes:
            self.norm3 = _norm(norm, planes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.norm1(self.conv(x)))


class _ResidualBlock(nn.Module):
    def __init__(self, in_planes: int, planes: int, norm: Norm, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_planes, planes, 3, padding=1, stride=stride)
        self.conv2 = nn.Conv2d(planes, planes, 3, padding=1)
        self.norm1 = _norm(norm, planes)
        self.norm2 = _norm(norm, planes)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_planes != planes:
            self.norm3 = _norm(norm, planes)
            self.downsample = nn.Sequential(nn.Conv2d(in_planes, planes, 1, stride=stride), self.norm3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = F.relu(self.norm2(self.conv2(y)))
        if self.downsample is not None:
            x = self.downsample(x)
        return F.relu(x + y)


class _ResNetTrunk(nn.Module):
    """7x7 stem and three residual stages (64, 96, 128 channels) to stride 4."""

    def __init__(self, norm: Norm) -> None:
        super().__init__()
        self.norm1 = _norm(norm, 64)
        self.conv1 = nn.Conv2d(3, 64, 7, padding=3)
        self.layer1 = self._stage(64, 64, norm, 1)
        self.layer2 = self._stage(64, 96, norm, 2)
        self.layer3 = self._stage(96, 128, norm, 2)

    @staticmethod
    def _stage(in_planes: int, planes: int, norm: Norm, stride: int) -> nn.Sequential:
        return nn.Sequential(_ResidualBlock(in_planes, planes, norm, stride), _ResidualBlock(planes, planes, norm))

    def trunk(self, x: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.norm1(self.conv1(x)))
        return self.layer3(self.layer2(self.layer1(x)))


class FeatureEncoder(_ResNetTrunk):
    """256-channel matching features at stride 4 (instance norm)."""

    def __init__(self, depth_dim: int) -> None:
        super().__init__("instance")
        self.convd = _ConvBlock(depth_dim, 128, "instance")
        self.conv2 = nn.Conv2d(128, 256, 1)

    def forward(self, images: torch.Tensor, depth_features: torch.Tensor) -> torch.Tensor:
        return self.conv2(self.trunk(images) + self.convd(depth_features))


class ContextEncoder(_ResNetTrunk):
    """Hidden-state and context maps at strides 4, 8 and 16.

    Returns, per level, ``[hidden, context]`` (each ``hidden_dim`` channels)
    before the tanh/ReLU that the caller applies.
    """

    def __init__(self, depth_dim: int, hidden_dim: int, norm: Norm) -> None:
        super().__init__(norm)
        self.layer4 = self._stage(128, 128, norm, 2)
        self.layer5 = self._stage(128, 128, norm, 2)
        self.conv08 = _ConvBlock(depth_dim, 128, norm)
        self.outputs08 = nn.ModuleList(
            nn.Sequential(_ResidualBlock(128, 128, norm), nn.Conv2d(128, hidden_dim, 3, padding=1)) for _ in range(2)
        )
        self.conv16 = _ConvBlock(depth_dim, 128, norm)
        self.outputs16 = nn.ModuleList(
            nn.Sequential(_ResidualBlock(128, 128, norm), nn.Conv2d(128, hidden_dim, 3, padding=1)) for _ in range(2)
        )
        self.conv32 = _ConvBlock(depth_dim, 128, norm)
        self.outputs32 = nn.ModuleList(nn.Conv2d(128, hidden_dim, 3, padding=1) for _ in range(2))

    def forward(self, image: torch.Tensor, depth_features: Sequence[torch.Tensor]) -> list[list[torch.Tensor]]:
        x4 = self.trunk(image)
        x8 = self.layer4(x4)
        x16 = self.layer5(x8)
        levels = []
        for x, project, heads, d in zip(
            (x4, x8, x16),
            (self.conv08, self.conv16, self.conv32),
            (self.outputs08, self.outputs16, self.outputs32),
            depth_features,
        ):
            fused = x + project(d)
            levels.append([head(fused) for head in heads])
        return levels


def depth_anything_size(height: int, width: int) -> tuple[int, int]:
    """Input size ``(h, w)`` of Depth Anything V2 for a stride-4 grid of ``(height, width)``.

    Each side is ``3.5`` times the grid side rounded up to a multiple of 14;
    if a side exceeds 2688 the image is shrunk so that it fits, keeping the
    aspect ratio (the other side rounded up to a multiple of 14).
    """
    h = math.ceil(_DA_SCALE * height / PATCH) * PATCH
    w = math.ceil(_DA_SCALE * width / PATCH) * PATCH
    cap = _DA_MAX_SIDE // PATCH * PATCH
    if h <= cap and w <= cap:
        return h, w
    shrink_h, shrink_w = cap / h, cap / w
    if shrink_w > shrink_h:
        return cap, math.ceil(shrink_h * w / PATCH) * PATCH
    return math.ceil(shrink_w * h / PATCH) * PATCH, cap


class _DepthAnything(nn.Module):
    def __init__(self, encoder: str) -> None:
        super().__init__()
        features, channels = _DPT_CONFIGS[encoder]
        dim = VIT_SPECS[encoder].dim
        self.pretrained = DinoViT(VIT_SPECS[encoder])
        self.depth_head = DepthHead(dim, features, channels)
        self.depth_feat = FeatureHead(dim, features, channels)


class DefomEncoder(nn.Module):
    """Depth branch: Depth Anything V2 features and the initial disparity.

    Parameters
    ----------
    encoder : {"vits", "vitb", "vitl"}
        DINOv2 backbone size.
    idepth_scale : float
        Initial disparity range as a fraction of the 1/4-grid width.
    """

    def __init__(self, encoder: str, idepth_scale: float) -> None:
        super().__init__()
        self.idepth_scale = idepth_scale
        self.out_dim = _DPT_CONFIGS[encoder][0]
        self.depth_anything = _DepthAnything(encoder)

    def forward(
        self, left: torch.Tensor, right: torch.Tensor, grid: tuple[int, int]
    ) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor]:
        """Context features, fused features of ``cat(left, right)``, initial disparity.

        ``left``/``right`` are normalised ``(N, 3, H, W)``; ``grid`` is the
        stride-4 size ``(H // 4, W // 4)``.  The initial disparity is
        ``(N, 1, *grid)``.
        """
        da = self.depth_anything
        n = left.shape[0]
        size = depth_anything_size(*grid)
        x = F.interpolate(torch.cat([left, right]), size=size, mode="bilinear", align_corners=True)
        gh, gw = size[0] // PATCH, size[1] // PATCH
        tokens = da.pretrained(x)
        context, fused = da.depth_feat(tokens, gh, gw, grid)
        idepth = da.depth_head([t[:n] for t in tokens], gh, gw, grid)
        peak = idepth.reshape(n, -1).amax(dim=1).view(n, 1, 1, 1) + 1e-8
        return context, fused, idepth / peak * self.idepth_scale * grid[1] + 0.01
