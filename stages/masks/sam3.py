"""The ``segment`` node's SAM3 backend: text-prompted masks from a local model directory."""

from __future__ import annotations

import json
import logging
import os

import numpy as np
from pydantic import Field, field_validator

from dagpipe import Config, stage
from dagpipe.errors import InputError
from stages._config import Fraction, InputFile, TorchDevice, path_from_env, torch_device
from stages.types import MaskSet, StereoPair

log = logging.getLogger(__name__)

# Sam3ImageProcessor's defaults, used when the directory has no preprocessor config.
_DEFAULT_MEAN: tuple[float, ...] = (0.5, 0.5, 0.5)
_DEFAULT_STD: tuple[float, ...] = (0.5, 0.5, 0.5)
# Sam3Processor pads every prompt to this many tokens.
_TEXT_LENGTH = 32
SAM3_MODEL_ENV = "DAGPIPE_SAM3_MODEL"
# Sam3Model also loads the detector part of a video checkpoint.
_MODEL_TYPES = ("sam3", "sam3_video")


class Sam3SegmentConfig(Config):
    model_path: InputFile = Field(
        default_factory=path_from_env(SAM3_MODEL_ENV),
        description="local directory of a transformers SAM3 model (config.json, weights, tokenizer files); "
        f"never downloaded; default: ${SAM3_MODEL_ENV}",
    )
    prompt: str | list[str] = Field("tree branch", description="text prompt, or several whose masks are merged into one set")
    score_threshold: Fraction = Field(
        0.7,
        description="keep masks with s_k above this; at 0.7 the score_filter node keeps them all, at 0 filtering is left to score_filter",
    )
    mask_threshold: Fraction = Field(0.5, description="binarise the mask probability sigmoid(logit) above this")
    device: TorchDevice = "auto"

    @field_validator("prompt")
    @classmethod
    def _non_empty(cls, value: str | list[str]) -> str | list[str]:
        prompts = [value] if isinstance(value, str) else value
        if not prompts or any(not p.strip() for p in prompts):
            raise ValueError(f"prompt must be one or more non-empty strings, got {value!r}")
        return value


_MODELS: dict[tuple, tuple] = {}


def _weights_ident(path: str) -> tuple:
    """Identify a model directory by its files' sizes and mtimes, to reuse a loaded model."""
    entries = []
    for name in sorted(os.listdir(path)):
        stat = os.stat(os.path.join(path, name))
        entries.append((name, stat.st_size, stat.st_mtime_ns))
    return (os.path.realpath(path), tuple(entries))


def _preprocessing(path: str, model_config) -> tuple[tuple[int, int], tuple[float, ...], tuple[float, ...]]:
    """Input size (H, W), mean and std from ``preprocessor_config.json``, else the model's defaults."""
    side = model_config.vision_config.backbone_config.image_size
    size, mean, std = (side, side) if isinstance(side, int) else tuple(side), _DEFAULT_MEAN, _DEFAULT_STD
    file = os.path.join(path, "preprocessor_config.json")
    if os.path.isfile(file):
        try:
            with open(file, encoding="utf-8") as stream:
                pre = json.load(stream)
            if "size" in pre:
                size = (int(pre["size"]["height"]), int(pre["size"]["width"]))
            mean = tuple(float(v) for v in pre.get("image_mean", mean))
            std = tuple(float(v) for v in pre.get("image_std", std))
        except (ValueError, KeyError, TypeError) as exc:
            raise InputError(f"unreadable preprocessor config: {exc}", field="model_path", file=file) from None
    return size, mean, std


def _sam3_model(path: str, device: str):
    """Load model, tokenizer and preprocessing once per model directory and device in this process."""
    from transformers import AutoConfig, AutoTokenizer, Sam3Model  # lazy, for start-up: transformers

    if not os.path.isdir(path):
        raise InputError("not a directory: give the local directory of a SAM3 model", field="model_path", file=path)
    ident = (_weights_ident(path), device)
    if ident not in _MODELS:
        try:
            config = AutoConfig.from_pretrained(path, local_files_only=True)
        except (OSError, ValueError) as exc:
            raise InputError(f"not a transformers model directory: {exc}", field="model_path", file=path) from None
        if config.model_type not in _MODEL_TYPES:
            raise InputError(
                f"not a SAM3 model: its config.json has model_type '{config.model_type}', expected one of {', '.join(_MODEL_TYPES)}",
                field="model_path",
                file=path,
            )
        try:
            tokenizer = AutoTokenizer.from_pretrained(path, local_files_only=True)
            model = Sam3Model.from_pretrained(path, config=config, local_files_only=True)
        except (OSError, ValueError) as exc:
            raise InputError(f"cannot load the SAM3 model or its tokenizer: {exc}", field="model_path", file=path) from None
        _MODELS.clear()  # one large model at a time
        # A video checkpoint carries the image detector's config inside it.
        detector_config = getattr(config, "detector_config", None) or config
        _MODELS[ident] = (model.to(device).eval(), tokenizer, _preprocessing(path, detector_config))
    return _MODELS[ident]


def _pixel_values(image: np.ndarray, size: tuple[int, int], mean, std, device: str):
    """RGB uint8 (H, W, 3) to the normalised (1, 3, h, w) float tensor SAM3 reads.

    Bilinear resize to the model's square input (no aspect-preserving pad,
    like Sam3ImageProcessor), scaled to [0, 1], then (x - mean) / std.
    """
    import torch  # lazy, for start-up: torch
    import torch.nn.functional as F

    tensor = torch.from_numpy(np.ascontiguousarray(image)).to(device).permute(2, 0, 1)[None].float() / 255.0
    tensor = F.interpolate(tensor, size=size, mode="bilinear", align_corners=False, antialias=True)
    mean_t = torch.tensor(mean, device=device).view(1, 3, 1, 1)
    std_t = torch.tensor(std, device=device).view(1, 3, 1, 1)
    return (tensor - mean_t) / std_t


@stage("sam3", outputs={"masks": MaskSet})
def sam3(config: Sam3SegmentConfig, stereo: StereoPair) -> MaskSet:
    """SAM3 (Carion et al. 2025) promptable concept segmentation of the left image.

    For each query k the score is s_k = sigmoid(l_k) · sigmoid(p), with l_k
    the query's text-matching logit and p the image-level presence logit
    (as transformers' SAM3 post-processing computes it); masks with
    s_k > ``score_threshold`` are kept. Mask logits, predicted at a fraction
    of the model's input size, become probabilities, are resized bilinearly
    to the full image and thresholded at ``mask_threshold``. The masks of
    all prompts are concatenated; ids are 1..K. K = 0 is a normal result.
    torch and transformers are imported only when this stage runs.
    """
    if not config.model_path:
        raise InputError(
            "SAM3 needs a local model directory in 'model_path' (a transformers SAM3 checkpoint with its "
            f"tokenizer), or export {SAM3_MODEL_ENV}=DIR for every graph; graphs that run without one use "
            "the 'masks_from_file' stage",
            field="model_path",
        )
    import torch  # lazy, for start-up: torch
    import torch.nn.functional as F

    device = torch_device(config.device)
    model, tokenizer, (size, mean, std) = _sam3_model(str(config.model_path), device)
    prompts = [config.prompt] if isinstance(config.prompt, str) else list(config.prompt)
    height, width = stereo.shape
    masks, scores = [], []
    with torch.inference_mode():
        vision = model.get_vision_features(pixel_values=_pixel_values(stereo.left, size, mean, std, device))
        for prompt in prompts:
            text = tokenizer([prompt], padding="max_length", truncation=True, max_length=_TEXT_LENGTH, return_tensors="pt")
            out = model(
                vision_embeds=vision,
                input_ids=text["input_ids"].to(device),
                attention_mask=text["attention_mask"].to(device),
            )
            score = out.pred_logits[0].sigmoid() * out.presence_logits[0].sigmoid()
            keep = score > config.score_threshold
            if not bool(keep.any()):
                continue
            probability = F.interpolate(
                out.pred_masks[0][keep][None].sigmoid(), size=(height, width), mode="bilinear", align_corners=False
            )[0]
            masks.append((probability > config.mask_threshold).cpu().numpy())
            scores.append(score[keep].float().cpu().numpy())
    if not masks:
        log.warning("SAM3 found no mask with score above %s for %s", config.score_threshold, prompts)
    stacked = np.concatenate(masks) if masks else np.zeros((0, height, width), dtype=bool)
    return MaskSet(
        masks=np.ascontiguousarray(stacked, dtype=bool),
        scores=np.concatenate(scores).astype(np.float32) if scores else np.zeros(0, dtype=np.float32),
        ids=np.arange(1, stacked.shape[0] + 1, dtype=np.int32),
        prompt=", ".join(prompts),
    )
