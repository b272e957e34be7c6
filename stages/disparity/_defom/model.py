"""DEFOM-Stereo: depth-foundation-model stereo matching (inference only).

The network [Jia25]_ couples Depth Anything V2 [Yan24]_ with a RAFT-Stereo
style recurrent refiner [Lip21]_:

1. the pair is padded (replicate, centred) to a multiple of 32 and
   normalised with the ImageNet statistics (scaled to 0..255);
2. the depth branch gives depth features for both CNN encoders and the
   initial disparity :math:`d_0` on the stride-4 grid (see
   :mod:`.encoders`);
3. the context encoder gives GRU states :math:`h = \\tanh(\\cdot)` and
   contexts :math:`c = \\mathrm{ReLU}(\\cdot)`, the latter turned once into
   per-gate biases by ``context_zqr_convs``;
4. the first ``scale_iters`` iterations rescale the disparity,
   :math:`d \\leftarrow \\mathrm{ReLU6}(e^{x/4}) \\, d`, from the scale
   lookup; the others add :math:`\\Delta = \\mathrm{clip}(x, \\pm 2^{L-1} r)`
   from the displacement lookup (:mod:`.corr`);
5. the last disparity is upsampled x4 as a convex combination of its 3x3
   neighbourhood (softmax weights from the mask head) and unpadded.

Disparity is positive with ``left(x) = right(x - d)``.  Module names follow
the released checkpoints so that they load with ``strict=True``.

References
----------
.. [Jia25] J. Jiang et al., "DEFOM-Stereo: Depth Foundation Model
   Based Stereo Matching", arXiv 2501.09466, 2025.
.. [Yan24] L. Yang et al., "Depth Anything V2", NeurIPS 2024.
.. [Lip21] L. Lipson, Z. Teed and J. Deng, "RAFT-Stereo: Multilevel Recurrent
   Field Transforms for Stereo Matching", 3DV 2021.
.. [Lin26] Y. Lin et al., "Progressive Per-Branch Depth Optimization for
   DEFOM-Stereo and SAM3 Joint Analysis in UAV Forestry Applications",
   Section "DEFOM-Stereo Disparity Estimation".
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from numbers import Integral
from typing import Literal

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from stages._validate import check_image

from .corr import CorrelationVolume
from .encoders import ContextEncoder, DefomEncoder, FeatureEncoder
from .update import UpdateBlock

__all__ = ["DefomStereo", "StereoContext", "build_defom", "defom_disparity", "imagenet_buffers"]

Encoder = Literal["vits", "vitb", "vitl"]
Precision = Literal["float32", "float16", "bfloat16"]

# configuration of every released checkpoint
IDEPTH_SCALE = 0.5
HIDDEN_DIM = 128
CORR_LEVELS = 2
CORR_RADIUS = 4
SCALE_LIST = (0.125, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0)
SCALE_CORR_RADIUS = 2
CONTEXT_NORM: Literal["batch", "instance"] = "batch"
DOWNSAMPLE = 4
PAD_MULTIPLE = 32

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)
_PRECISIONS = {"float32": None, "float16": torch.float16, "bfloat16": torch.bfloat16}


def imagenet_buffers() -> dict[str, torch.Tensor]:
    """The ``mean`` and ``std`` buffers: ImageNet statistics x 255, ``(1, 3, 1, 1)``."""
    return {
        "mean": torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1) * 255,
        "std": torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1) * 255,
    }


@dataclass(frozen=True)
class StereoContext:
    """Everything the iterations need, computed once per stereo pair.

    ``init_disp`` is the initial disparity on the stride-4 grid of the
    *padded* input; ``padding`` is ``(left, right, top, bottom)`` in pixels.
    """

    init_disp: torch.Tensor
    net: tuple[torch.Tensor, ...]
    context: tuple[tuple[torch.Tensor, ...], ...]
    volume: CorrelationVolume
    padding: tuple[int, int, int, int]


def _centred_padding(height: int, width: int) -> tuple[int, int, int, int]:
    pad_h, pad_w = -height % PAD_MULTIPLE, -width % PAD_MULTIPLE
    return pad_w // 2, pad_w - pad_w // 2, pad_h // 2, pad_h - pad_h // 2


def _check_schedule(iters: int, scale_iters: int) -> None:
    if not isinstance(iters, Integral) or iters < 1:
        raise ValueError(f"iters must be an integer >= 1, got {iters!r}")
    if not isinstance(scale_iters, Integral) or scale_iters < 0:
        raise ValueError(f"scale_iters must be an integer >= 0, got {scale_iters!r}")


def _convex_upsample(disp: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``(N, 1, H, W)`` -> ``(N, 1, 4H, 4W)``: each fine pixel a softmax mix of 3x3 coarse ones."""
    n, _, h, w = disp.shape
    f = DOWNSAMPLE
    weights = torch.softmax(mask.view(n, 1, 9, f, f, h, w), dim=2)
    patches = F.unfold(f * disp, 3, padding=1).view(n, 1, 9, 1, 1, h, w)
    up = (weights * patches).sum(dim=2)
    return up.permute(0, 1, 4, 2, 5, 3).reshape(n, 1, f * h, f * w)


class DefomStereo(nn.Module):
    """DEFOM-Stereo network in the released configuration.

    Parameters
    ----------
    encoder : {"vits", "vitb", "vitl"}
        DINOv2 backbone of the depth branch.
    """

    def __init__(self, encoder: Encoder) -> None:
        if encoder not in ("vits", "vitb", "vitl"):
            raise ValueError(f"encoder must be 'vits', 'vitb' or 'vitl', got {encoder!r}")
        super().__init__()
        for name, value in imagenet_buffers().items():
            self.register_buffer(name, value)
        self.defomencoder = DefomEncoder(encoder, IDEPTH_SCALE)
        depth_dim = self.defomencoder.out_dim
        self.fnet = FeatureEncoder(depth_dim)
        self.context_zqr_convs = nn.ModuleList(nn.Conv2d(HIDDEN_DIM, 3 * HIDDEN_DIM, 3, padding=1) for _ in range(3))
        self.update_block = UpdateBlock(CORR_LEVELS * (2 * CORR_RADIUS + 1), HIDDEN_DIM, DOWNSAMPLE)
        self.scale_update_block = UpdateBlock(len(SCALE_LIST) * (2 * SCALE_CORR_RADIUS + 1), HIDDEN_DIM, DOWNSAMPLE)
        self.cnet = ContextEncoder(depth_dim, HIDDEN_DIM, CONTEXT_NORM)

    def prepare(self, left: torch.Tensor, right: torch.Tensor) -> StereoContext:
        """Pad, normalise and encode a pair of float images ``(N, 3, H, W)`` in 0..255."""
        if left.ndim != 4 or left.shape[1] != 3 or left.shape != right.shape:
            raise ValueError(f"left and right must both be (N, 3, H, W), got {tuple(left.shape)} and {tuple(right.shape)}")
        padding = _centred_padding(*left.shape[-2:])
        left, right = ((F.pad(x.float(), padding, mode="replicate") - self.mean) / self.std for x in (left, right))  # type: ignore[operator]  # registered buffers are tensors
        grid = (left.shape[2] // DOWNSAMPLE, left.shape[3] // DOWNSAMPLE)
        depth_features, fused, init_disp = self.defomencoder(left, right, grid)
        levels = self.cnet(left, depth_features)
        features = self.fnet(torch.cat([left, right]), fused)
        n = left.shape[0]
        volume = CorrelationVolume(
            features[:n],
            features[n:],
            levels=CORR_LEVELS,
            radius=CORR_RADIUS,
            scales=SCALE_LIST,
            scale_radius=SCALE_CORR_RADIUS,
        )
        net = tuple(torch.tanh(hidden) for hidden, _ in levels)
        context = tuple(tuple(conv(torch.relu(ctx)).chunk(3, dim=1)) for (_, ctx), conv in zip(levels, self.context_zqr_convs))
        return StereoContext(init_disp.float(), net, context, volume, padding)

    def refine(self, ctx: StereoContext, iters: int = 32, scale_iters: int = 8) -> torch.Tensor:
        """Run the iterations from ``ctx`` and return the unpadded disparity ``(N, 1, H, W)``.

        ``ctx`` is not modified, so several schedules can share one encoding.
        The first ``scale_iters`` iterations (all, if more) are scale updates.
        """
        _check_schedule(iters, scale_iters)
        bound = 2 ** (CORR_LEVELS - 1) * CORR_RADIUS
        net, disp = list(ctx.net), ctx.init_disp
        for step in range(iters):
            last = step == iters - 1
            if step < scale_iters:
                corr = ctx.volume.scaled(disp)
                net, out, mask = self.scale_update_block(net, ctx.context, corr, disp, with_mask=last)
                disp = F.relu6(torch.exp(0.25 * out.float())) * disp
            else:
                corr = ctx.volume.displacement(disp)
                net, out, mask = self.update_block(net, ctx.context, corr, disp, with_mask=last)
                disp = disp + out.float().clamp(-bound, bound)
        up = _convex_upsample(disp, mask.float())
        pl, pr, pt, pb = ctx.padding
        return up[..., pt : up.shape[2] - pb, pl : up.shape[3] - pr]

    def forward(self, left: torch.Tensor, right: torch.Tensor, iters: int = 32, scale_iters: int = 8) -> torch.Tensor:
        """Disparity ``(N, 1, H, W)`` of float images ``(N, 3, H, W)`` in 0..255."""
        _check_schedule(iters, scale_iters)
        return self.refine(self.prepare(left, right), iters, scale_iters)


def build_defom(encoder: Encoder, device: str | torch.device = "cpu") -> DefomStereo:
    """DEFOM-Stereo in the released configuration, in eval mode, on ``device``.

    Weights are PyTorch's default initialisation (none on the ``meta``
    device); load a checkpoint with :func:`.weights.load_into`.

    Parameters
    ----------
    encoder : {"vits", "vitb", "vitl"}
        DINOv2 backbone size.
    device : str or torch.device
        Where to allocate the parameters.

    Returns
    -------
    DefomStereo
    """
    with torch.device(device):
        model = DefomStereo(encoder)
    return model.eval()


def _to_tensor(image: np.ndarray, device: torch.device) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].to(device, torch.float32)


def defom_disparity(
    model: DefomStereo,
    left_uint8_hwc: np.ndarray,
    right_uint8_hwc: np.ndarray,
    *,
    iters: int,
    scale_iters: int,
    device: str | torch.device,
    precision: Precision,
    max_size: int | None = None,
) -> np.ndarray:
    """Disparity map of a rectified RGB pair, NaN where it is not positive.

    Parameters
    ----------
    model : DefomStereo
        Network with weights loaded, on ``device``; it is put in eval mode.
    left_uint8_hwc, right_uint8_hwc : (H, W, 3) ndarray of uint8
        Rectified left and right RGB images.
    iters : int
        Refinement iterations (the paper uses 32 [Lin26]_).
    scale_iters : int
        How many of the first iterations are scale updates (paper: 8).
    device : str or torch.device
        Device of the model and the computation.
    precision : {"float32", "float16", "bfloat16"}
        Autocast dtype for the networks; correlation and disparity stay float32.
    max_size : int, optional
        If the longer image side exceeds it, the pair is resized (area
        interpolation) so that it equals ``max_size`` (at least 32); the disparity is
        resized back bilinearly and multiplied by ``W / w``, the width ratio.

    Returns
    -------
    (H, W) ndarray of float32
        Disparity in pixels of the input resolution, ``left(x) = right(x - d)``;
        NaN where the prediction is ``<= 0`` or not finite.
    """
    check_image(left_uint8_hwc, "left_uint8_hwc")
    check_image(right_uint8_hwc, "right_uint8_hwc")
    if left_uint8_hwc.shape != right_uint8_hwc.shape:
        raise ValueError(f"right_uint8_hwc must have the shape of left_uint8_hwc {left_uint8_hwc.shape}, got {right_uint8_hwc.shape}")
    _check_schedule(iters, scale_iters)
    if precision not in _PRECISIONS:
        raise ValueError(f"precision must be one of {sorted(_PRECISIONS)}, got {precision!r}")
    if max_size is not None and (not isinstance(max_size, Integral) or max_size < 32):
        raise ValueError(f"max_size must be None or an integer >= 32, got {max_size!r}")
    device = torch.device(device)
    model_device = next(model.parameters()).device
    if model_device != device and not (device.index is None and model_device.type == device.type):
        raise ValueError(f"device {device} differs from the model's device {model_device}")

    height, width = left_uint8_hwc.shape[:2]
    scale = 1.0 if max_size is None else min(1.0, max_size / max(height, width))
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    pair = [img if scale == 1.0 else cv2.resize(img, size, interpolation=cv2.INTER_AREA) for img in (left_uint8_hwc, right_uint8_hwc)]
    dtype = _PRECISIONS[precision]
    autocast = contextlib.nullcontext() if dtype is None else torch.autocast(device_type=device.type, dtype=dtype)
    model.eval()
    with torch.inference_mode(), autocast:
        disp = model(*(_to_tensor(img, device) for img in pair), iters=iters, scale_iters=scale_iters)
    disp = disp[0, 0].float().cpu().numpy()
    if scale != 1.0:
        disp = cv2.resize(disp, (width, height), interpolation=cv2.INTER_LINEAR) * (width / size[0])
    disp = disp.astype(np.float32, copy=False)
    disp[~(np.isfinite(disp) & (disp > 0))] = np.nan
    return disp
