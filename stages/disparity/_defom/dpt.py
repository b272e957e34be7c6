"""DPT heads of Depth Anything V2 as used by DEFOM-Stereo.

Both heads share one trunk [Ran21]_: the four tapped ViT token maps are
projected (1 x 1 conv), brought to strides 4, 8, 16 and 32 of the patch grid
(x4 and x2 transposed convs, identity, a stride-2 conv), mapped to
``features`` channels (``layerN_rn``) and fused coarse-to-fine by
RefineNet-style blocks, each of which upsamples bilinearly (align corners)
to the next finer map.

* The **depth head** runs on the left image only.  After the finest fusion
  it halves the channels, resizes to the 1/4-resolution disparity grid and
  ends in conv-ReLU-conv-ReLU, giving a non-negative relative inverse depth.
* The **feature head** runs on both images.  It first resizes the four maps
  to exactly 1/4, 1/8, 1/16 and 1/32 of the padded stereo input; the first
  three maps of the left image become the context encoder's depth features,
  and the finest fused map of each image joins the matching encoder.

References
----------
.. [Ran21] R. Ranftl, A. Bochkovskiy and V. Koltun, "Vision Transformers for
   Dense Prediction", ICCV 2021.
.. [Yan24] L. Yang et al., "Depth Anything V2", NeurIPS 2024.
.. [Jia25] J. Jiang et al., "DEFOM-Stereo: Depth Foundation Model Based
   Stereo Matching", arXiv 2501.09466, 2025.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["DepthHead", "FeatureHead", "resize"]


def resize(x: torch.Tensor, size: Sequence[int]) -> torch.Tensor:
    """Bilinear resize with aligned corners, the mode used throughout DEFOM."""
    return F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=True)


class _ResidualConvUnit(nn.Module):
    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class _FusionBlock(nn.Module):
    def __init__(self, features: int) -> None:
        super().__init__()
        self.out_conv = nn.Conv2d(features, features, 1)
        self.resConfUnit1 = _ResidualConvUnit(features)
        self.resConfUnit2 = _ResidualConvUnit(features)

    def forward(self, coarse: torch.Tensor, lateral: torch.Tensor | None, size: Sequence[int] | None) -> torch.Tensor:
        x = coarse if lateral is None else coarse + self.resConfUnit1(lateral)
        x = self.resConfUnit2(x)
        if size is not None:
            x = resize(x, size)
        return self.out_conv(x)


class _DPTTrunk(nn.Module):
    """Reassembly and fusion layers common to both heads."""

    def __init__(self, embed_dim: int, features: int, channels: Sequence[int]) -> None:
        super().__init__()
        self.projects = nn.ModuleList(nn.Conv2d(embed_dim, c, 1) for c in channels)
        self.resize_layers = nn.ModuleList(
            [
                nn.ConvTranspose2d(channels[0], channels[0], kernel_size=4, stride=4),
                nn.ConvTranspose2d(channels[1], channels[1], kernel_size=2, stride=2),
                nn.Identity(),
                nn.Conv2d(channels[3], channels[3], kernel_size=3, stride=2, padding=1),
            ]
        )
        self.scratch = nn.Module()
        for level, c in enumerate(channels, start=1):
            setattr(self.scratch, f"layer{level}_rn", nn.Conv2d(c, features, 3, padding=1, bias=False))
        for level in range(1, 5):
            setattr(self.scratch, f"refinenet{level}", _FusionBlock(features))

    def reassemble(self, tokens: Sequence[torch.Tensor], gh: int, gw: int) -> list[torch.Tensor]:
        """Four ``features``-channel maps at 4x, 2x, 1x and 1/2x the patch grid."""
        maps = []
        for level, x in enumerate(tokens):
            x = x.transpose(1, 2).reshape(x.shape[0], x.shape[2], gh, gw)
            x = self.resize_layers[level](self.projects[level](x))
            maps.append(getattr(self.scratch, f"layer{level + 1}_rn")(x))
        return maps

    def fuse(self, maps: Sequence[torch.Tensor]) -> torch.Tensor:
        """Coarse-to-fine fusion; the result has the size of ``maps[0]``."""
        s: Any = self.scratch  # its refinenets are added as attributes
        x = s.refinenet4(maps[3], None, maps[2].shape[2:])
        x = s.refinenet3(x, maps[2], maps[1].shape[2:])
        x = s.refinenet2(x, maps[1], maps[0].shape[2:])
        return s.refinenet1(x, maps[0], None)


class DepthHead(_DPTTrunk):
    """Relative inverse depth ``(N, 1, oh, ow)`` of the left image, ``>= 0``."""

    def __init__(self, embed_dim: int, features: int, channels: Sequence[int]) -> None:
        super().__init__(embed_dim, features, channels)
        self.scratch.output_conv1 = nn.Conv2d(features, features // 2, 3, padding=1)
        self.scratch.output_conv2 = nn.Sequential(
            nn.Conv2d(features // 2, 32, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(32, 1, 1),
            nn.ReLU(),
        )

    def forward(self, tokens: Sequence[torch.Tensor], gh: int, gw: int, out_size: Sequence[int]) -> torch.Tensor:
        x = self.fuse(self.reassemble(tokens, gh, gw))
        x = resize(self.scratch.output_conv1(x), out_size)  # type: ignore[operator]  # submodules added on scratch are modules
        return self.scratch.output_conv2(x)  # type: ignore[operator]  # submodules added on scratch are modules


class FeatureHead(_DPTTrunk):
    """Depth-foundation features for the context and matching encoders."""

    def forward(self, tokens: Sequence[torch.Tensor], gh: int, gw: int, out_size: Sequence[int]) -> tuple[list[torch.Tensor], torch.Tensor]:
        """Context features and the fused stride-4 map of every image.

        ``tokens`` holds the left images' tokens followed by the right ones'
        (batch ``2N``).  Returns the left images' maps at 1/4, 1/8 and 1/16
        (``out_size`` being the 1/4 size), and the fused 1/4 map of all
        ``2N`` images.
        """
        oh, ow = out_size
        maps = [resize(x, (oh // 2**level, ow // 2**level)) for level, x in enumerate(self.reassemble(tokens, gh, gw))]
        n = tokens[0].shape[0] // 2
        return [x[:n] for x in maps[:3]], self.fuse(maps)
