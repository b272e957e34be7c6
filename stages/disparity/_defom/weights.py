"""Checkpoint loading for DEFOM-Stereo and the generated test weights.

The released checkpoints are plain ``torch.save(state_dict)`` files,
sometimes wrapped as ``{"model": ...}``; they are read with
``weights_only=True`` so no arbitrary object is ever unpickled.

The generated weights make every tensor a pure function of its key and
shape, so a reference output computed by the official code can be
reproduced without any weight file (the project's shared ``defom/README.md``):

.. math::

   \\mathrm{seed} = \\mathrm{le64}(\\mathrm{sha256}(key)[:8]), \\quad
   u = 2 \\, (\\mathrm{raw} \\gg 11) \\, 2^{-53} - 1 \\in [-1, 1),

with ``raw`` the first ``numel`` outputs of ``PCG64(seed).random_raw``, and
the value chosen by the first rule that applies: integer tensors are zero;
``mean``/``std`` keep the model's constants; ``running_mean = 0.1 u``;
``running_var = 1 + 0.5 (u + 1) / 2``; ``*.bias = 0.02 u``; other 1-D tensors
``1 + 0.1 u``; ``*.weight`` (2-D or more) ``sqrt(3 / fan_in) u`` with
``fan_in = prod(shape[1:])``; anything else ``0.02 sqrt(3) u``.
"""

from __future__ import annotations

import hashlib
import json
import math
import pickle
import re
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .model import imagenet_buffers

__all__ = ["generated_state_dict", "load_checkpoint", "load_into"]

_PREFIXES = ("module.", "_orig_mod.")
_WRAPPERS = ("model", "state_dict")
_TORCH_SUFFIXES = (".pth", ".pt")
_LISTED = 10


def _uniform(key: str, n: int) -> np.ndarray:
    seed = int.from_bytes(hashlib.sha256(key.encode("utf-8")).digest()[:8], "little")
    raw = np.random.PCG64(seed).random_raw(n)
    return ((raw >> 11).astype(np.float64) * 2.0**-53) * 2.0 - 1.0


def _generated(key: str, shape: tuple[int, ...], floating: bool) -> torch.Tensor:
    if not floating:
        return torch.zeros(shape, dtype=torch.int64)
    if key in ("mean", "std"):
        return imagenet_buffers()[key]
    u = _uniform(key, math.prod(shape))
    if key.endswith("running_mean"):
        value = 0.1 * u
    elif key.endswith("running_var"):
        value = 1.0 + 0.5 * (u + 1) / 2
    elif key.endswith(".bias"):
        value = 0.02 * u
    elif len(shape) == 1:
        value = 1.0 + 0.1 * u
    elif key.endswith(".weight") and len(shape) >= 2:
        value = math.sqrt(3 / math.prod(shape[1:])) * u
    else:
        value = 0.02 * math.sqrt(3) * u
    return torch.from_numpy(value.astype(np.float32).reshape(shape))


def _layout(source: nn.Module | Mapping | str | Path) -> dict[str, tuple[tuple[int, ...], bool]]:
    """Key -> (shape, is floating point) of a model, a manifest mapping or a manifest file."""
    if isinstance(source, nn.Module):
        return {k: (tuple(t.shape), t.is_floating_point()) for k, t in source.state_dict().items()}
    if isinstance(source, (str, Path)):
        path = Path(source)
        if not path.is_file():
            raise FileNotFoundError(f"manifest not found: {path}")
        source = json.loads(path.read_text())
    if not isinstance(source, Mapping):
        raise ValueError(f"model_or_manifest must be a module, a manifest mapping or a path, got {type(source).__name__}")
    try:
        return {k: (tuple(v["shape"]), str(v["dtype"]).startswith(("float", "bfloat"))) for k, v in source.items()}
    except (KeyError, TypeError) as exc:
        raise ValueError(f"manifest entries must be {{'shape': [...], 'dtype': str}}: {exc!r}") from None


def generated_state_dict(model_or_manifest: nn.Module | Mapping | str | Path) -> dict[str, torch.Tensor]:
    """Deterministic weights for every key of a model or manifest (rule in the module docstring).

    Parameters
    ----------
    model_or_manifest : nn.Module, mapping or path
        A model (its ``state_dict`` keys, shapes and dtypes; ``meta`` tensors
        are fine), a manifest ``{key: {"shape": [...], "dtype": "float32"}}``
        or the path of such a JSON file.

    Returns
    -------
    dict of str to Tensor
        Float32 (or int64 for integer entries) CPU tensors, in key order.
    """
    return {key: _generated(key, shape, floating) for key, (shape, floating) in _layout(model_or_manifest).items()}


def _unwrap(obj: object, path: Path) -> dict[str, torch.Tensor]:
    while isinstance(obj, Mapping):
        inner = next((obj[w] for w in _WRAPPERS if isinstance(obj.get(w), Mapping)), None)
        if inner is None:
            break
        obj = inner
    if not isinstance(obj, Mapping) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ValueError(f"{path} does not hold a state dict (a mapping of names to tensors)")
    state: dict[str, torch.Tensor] = {}
    for key, tensor in obj.items():
        name = str(key)
        while name.startswith(_PREFIXES):
            name = name.split(".", 1)[1]
        if name in state:
            raise ValueError(f"{path}: key {key!r} collides with another after prefix stripping")
        state[name] = tensor
    return state


def _first_sentence(exc: Exception) -> str:
    """The gist of a loader's error; torch's run on for a paragraph."""
    text = str(exc).strip()
    if not text:
        return type(exc).__name__
    line = text.splitlines()[0]
    head, sep, _ = line.partition(". ")
    return head + "." if sep else line


def _pickled_objects_message(path: Path, exc: Exception) -> str:
    # torch's own message suggests weights_only=False, i.e. running code from the file: say how to convert instead
    found = re.search(r"GLOBAL (\S+)", str(exc))
    what = f" (such as {found.group(1)})" if found else ""
    return (
        f"{path} holds pickled Python objects{what} besides tensors, which are never loaded: unpickling them would "
        "run code from the file. Save the weights alone where the file is trusted, as a state dict "
        "(torch.save(model.state_dict(), 'defom.pth')) or as safetensors "
        "(safetensors.torch.save_file(model.state_dict(), 'defom.safetensors')), and give that file"
    )


def load_checkpoint(path: str | Path) -> dict[str, torch.Tensor]:
    """Read a state dict from ``.pth``/``.pt`` (weights only) or ``.safetensors``.

    A ``{"model": ...}`` or ``{"state_dict": ...}`` wrapper is removed, and
    ``module.`` (DataParallel) and ``_orig_mod.`` (torch.compile) prefixes are
    stripped.

    Raises
    ------
    FileNotFoundError
        If ``path`` is not a file.
    ValueError
        If the file has another suffix, cannot be read as a checkpoint, or
        does not hold a mapping of names to tensors.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    suffix = path.suffix.lower()
    if suffix not in (".safetensors", *_TORCH_SUFFIXES):
        raise ValueError(f"checkpoint must end in .pth, .pt or .safetensors, got {path}")
    # corrupt or foreign files fail with many exception types (KeyError,
    # UnpicklingError, SafetensorError, EOFError ...): all mean "not a checkpoint"
    try:
        if suffix == ".safetensors":
            from safetensors.torch import load_file  # lazy, for start-up: safetensors

            obj = load_file(str(path), device="cpu")
        else:
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if "weights only" not in str(exc).lower():
            raise ValueError(f"{path} is not a readable checkpoint: {_first_sentence(exc)}") from None
        raise ValueError(_pickled_objects_message(path, exc)) from None
    except Exception as exc:  # noqa: BLE001
        raise ValueError(f"{path} is not a readable checkpoint: {_first_sentence(exc)}") from None
    return _unwrap(obj, path)


def _listing(label: str, keys: list[str]) -> str:
    shown = ", ".join(keys[:_LISTED]) + (", ..." if len(keys) > _LISTED else "")
    return f"{len(keys)} {label} key(s): {shown}"


def load_into(model: nn.Module, state_dict: Mapping[str, torch.Tensor]) -> nn.Module:
    """Load ``state_dict`` into ``model`` strictly and return the model.

    Raises
    ------
    ValueError
        Listing missing keys, unexpected keys (the first ten of each and
        their counts) and shape mismatches, if there are any.
    """
    own = model.state_dict()
    missing = [k for k in own if k not in state_dict]
    unexpected = [k for k in state_dict if k not in own]
    mismatched = [
        f"{k}: checkpoint {tuple(state_dict[k].shape)} vs model {tuple(own[k].shape)}"
        for k in own
        if k in state_dict and tuple(state_dict[k].shape) != tuple(own[k].shape)
    ]
    problems = []
    if missing:
        problems.append(_listing("missing", missing))
    if unexpected:
        problems.append(_listing("unexpected", unexpected))
    if mismatched:
        problems.append(_listing("shape-mismatched", mismatched))
    if problems:
        raise ValueError("state dict does not fit the model: " + "; ".join(problems))
    model.load_state_dict(state_dict, strict=True)
    return model
