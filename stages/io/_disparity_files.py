"""Disparity and depth maps in the files other tools read and write.

Conventions of the benchmarks the files come from:

``.pfm``
    Portable float map, Middlebury's format for disparities [Sch14]_: a
    ``Pf`` header (one channel), width and height, a scale whose sign is the
    byte order (negative: little-endian), then float32 rows from the
    *bottom* of the image up. Invalid (unknown) disparity is +inf.
``.png`` (16-bit)
    KITTI's format for disparities [Men15]_: ``round(256 d)`` as uint16, 0
    where there is no value.
``.tif``/``.tiff``, ``.npy``
    float32 arrays, NaN (or inf) where invalid.

Every reader returns float32 with NaN where the value is unknown; a
disparity that is not positive is unknown too (it puts the point at
infinity or behind the camera).

References
----------
.. [Sch14] D. Scharstein et al., "High-resolution stereo datasets with
   subpixel-accurate ground truth", GCPR 2014 (the PFM files of
   vision.middlebury.edu/stereo).
.. [Men15] M. Menze and A. Geiger, "Object scene flow for autonomous
   vehicles", CVPR 2015 (the KITTI 2015 stereo development kit).
"""

from __future__ import annotations

import io
import logging
import os
import re
from pathlib import Path

import cv2
import numpy as np

from dagpipe.errors import InputError
from stages._files import check_readable_file, write_atomic
from stages.io._images import decode_image

__all__ = [
    "read_disparity_file",
    "read_nonocc",
    "read_pfm",
    "write_depth_png",
    "write_float_tiff",
    "write_kitti_png",
    "write_npy",
    "write_pfm",
]

log = logging.getLogger(__name__)

_PFM_HEADER = re.compile(rb"\A(P[fF])\s+(\d+)\s+(\d+)\s+(\S+)\s")
_KITTI_SCALE = 256.0


def read_pfm(path: str | os.PathLike[str], *, field: str | None = None) -> np.ndarray:
    """A one-channel PFM file as an (H, W) float32 array, top row first.

    Values are returned as stored (inf included); :func:`read_disparity_file`
    turns unknown values into NaN.
    """
    path = Path(path)
    check_readable_file(path, field=field, what="PFM")
    data = path.read_bytes()
    match = _PFM_HEADER.match(data)
    if match is None:
        raise InputError("not a PFM file (it must start with 'Pf', width, height and scale).", field=field, file=str(path))
    kind, width, height, scale_text = match.groups()
    if kind != b"Pf":
        raise InputError("the PFM file has three channels (PF); a disparity map has one (Pf).", field=field, file=str(path))
    try:
        scale = float(scale_text)
    except ValueError:
        scale = 0.0
    width, height = int(width), int(height)
    if scale == 0.0 or not width or not height:
        raise InputError(f"the PFM header is broken (size {width}x{height}, scale {scale_text!r}).", field=field, file=str(path))
    body = data[match.end() :]
    expected = width * height * 4
    if len(body) < expected:
        raise InputError(
            f"the PFM file is truncated: {width}x{height} floats need {expected} bytes, it holds {len(body)}.",
            field=field,
            file=str(path),
        )
    values = np.frombuffer(body[:expected], dtype="<f4" if scale < 0 else ">f4").reshape(height, width)
    return np.ascontiguousarray(values[::-1], dtype=np.float32)


def write_pfm(path: str | os.PathLike[str], disparity: np.ndarray) -> Path:
    """Write an (H, W) disparity map as a little-endian PFM, NaN stored as +inf (Middlebury's unknown)."""
    values = np.asarray(disparity, dtype=np.float32)
    if values.ndim != 2:
        raise ValueError(f"disparity must be (H, W), got shape {values.shape}")
    stored = np.where(np.isfinite(values), values, np.float32(np.inf)).astype("<f4")[::-1]
    header = f"Pf\n{values.shape[1]} {values.shape[0]}\n-1\n".encode("ascii")
    return write_atomic(Path(path), header + stored.tobytes())


def _encode_png(path: Path, image: np.ndarray) -> Path:
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError(f"OpenCV failed to encode {path.name}")
    return write_atomic(path, encoded.tobytes())


def _uint16_png(path: Path, values: np.ndarray, scale: float, what: str) -> Path:
    """``round(scale * v)`` as a 16-bit PNG, 0 where invalid; values it cannot hold become 0 (invalid) too,
    with a warning when they are more than 1 % of the valid pixels."""
    values = np.asarray(values, dtype=np.float64)
    valid = np.isfinite(values) & (values > 0)
    scaled = np.rint(np.where(valid, values, 0.0) * scale)
    beyond = valid & (scaled > 65535)
    # a few far pixels (distant trees in a depth map) are expected; a share of them is data lost from this file
    if beyond.sum() > 0.01 * valid.sum():
        log.warning(
            "%s: %d pixels have %s beyond %.6g, more than a 16-bit PNG holds; they are written as 0 (invalid) "
            "there (the .pfm/.npy/.tiff files hold them)",
            path.name,
            int(beyond.sum()),
            what,
            65535 / scale,
        )
    stored = np.zeros(values.shape, dtype=np.uint16)
    keep = valid & ~beyond
    # the smallest positive values would round to 0, which means 'none': keep them at the smallest step
    stored[keep] = np.maximum(scaled[keep], 1).astype(np.uint16)
    return _encode_png(path, stored)


def write_kitti_png(path: str | os.PathLike[str], disparity: np.ndarray) -> Path:
    """Write a disparity map in KITTI's 16-bit PNG format: round(256 d), 0 where invalid, not positive or beyond 255.99 px."""
    return _uint16_png(Path(path), disparity, _KITTI_SCALE, "disparities")


def write_depth_png(path: str | os.PathLike[str], depth_mm: np.ndarray) -> Path:
    """Write depth as a 16-bit PNG of whole millimetres: 0 where invalid or beyond 65535 mm."""
    return _uint16_png(Path(path), depth_mm, 1.0, "depths (mm)")


def write_npy(path: str | os.PathLike[str], values: np.ndarray) -> Path:
    """Write an array as ``.npy`` (float32), atomically."""
    buffer = io.BytesIO()
    np.save(buffer, np.asarray(values, dtype=np.float32))
    return write_atomic(Path(path), buffer.getvalue())


def write_float_tiff(path: str | os.PathLike[str], values: np.ndarray) -> Path:
    """Write an (H, W) float32 array as a one-channel float TIFF (NaN kept)."""
    path = Path(path)
    ok, encoded = cv2.imencode(".tiff", np.asarray(values, dtype=np.float32))
    if not ok:
        raise RuntimeError(f"OpenCV failed to encode {path.name}")
    return write_atomic(path, encoded.tobytes())


def read_disparity_file(path: str | os.PathLike[str], *, field: str) -> np.ndarray:
    """A disparity map from a PFM, KITTI 16-bit PNG, float TIFF or ``.npy`` file; NaN where unknown.

    Raises
    ------
    InputError
        If the file is missing, of another type, not one channel, or (PNG)
        not 16-bit: an 8-bit PNG holds no sub-pixel disparity and is most
        often a visualisation, not the data.
    """
    path = Path(path)
    check_readable_file(path, field=field, what="disparity")
    suffix = path.suffix.lower()
    if suffix == ".pfm":
        values: np.ndarray | None = read_pfm(path, field=field)
    elif suffix == ".npy":
        try:
            values = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise InputError(f"not a readable .npy array ({exc}).", field=field, file=str(path)) from None
    elif suffix in (".png", ".tif", ".tiff"):
        values = decode_image(path, field=field)  # its header's size checked first
        if values is None:
            raise InputError("the file is not an image OpenCV can decode.", field=field, file=str(path))
        if suffix == ".png":
            if values.dtype != np.uint16:
                raise InputError(
                    f"a PNG disparity map must be 16-bit (KITTI: d x 256, 0 = none), got {values.dtype}; "
                    "an 8-bit PNG is usually a visualisation. Give the 16-bit file, a PFM, float TIFF or .npy.",
                    field=field,
                    file=str(path),
                )
            values = np.where(values > 0, values.astype(np.float32) / np.float32(_KITTI_SCALE), np.float32(np.nan))
    else:
        raise InputError(
            f"unknown disparity file type '{path.suffix}'; use .pfm (Middlebury), a 16-bit .png (KITTI), a float .tif/.tiff or .npy.",
            field=field,
            file=str(path),
        )
    values = np.asarray(values)
    if values.ndim != 2 or values.dtype.kind not in "uif":
        raise InputError(
            f"a disparity map must be one channel of numbers, got {values.dtype} of shape {values.shape}.", field=field, file=str(path)
        )
    values = values.astype(np.float32)
    return np.where(np.isfinite(values) & (values > 0), values, np.float32(np.nan))


def read_nonocc(path: str | os.PathLike[str], *, field: str) -> np.ndarray:
    """The non-occluded pixels of the left view, as an (H, W) bool mask.

    An 8-bit image follows Middlebury's ``mask0nocc.png``: 255 marks
    non-occluded pixels (128 occluded, 0 no truth), also in a palette PNG's
    colours (a 1-bit palette: white); an 8-bit image of 0s and 1s marks them
    with 1. A 16-bit
    PNG is a KITTI ``disp_noc`` map: the pixels it has a disparity for.
    """
    path = Path(path)
    check_readable_file(path, field=field, what="non-occlusion mask")
    image = decode_image(path, field=field)
    if image is not None and image.ndim == 3:
        # OpenCV expands a palette PNG to colour; its grey palette colours (not its indices: a mask's meaning is
        # its grey level, 255 non-occluded) are what Middlebury's rule reads
        from PIL import Image, UnidentifiedImageError  # lazy, for start-up: Pillow

        try:
            with Image.open(path) as opened:
                grey = np.asarray(opened.convert("L")) if opened.mode == "P" else None
        except (UnidentifiedImageError, OSError, SyntaxError, ValueError):
            grey = None
        if grey is not None:
            image = grey
    if image is None or image.ndim != 2 or image.dtype not in (np.uint8, np.uint16):
        raise InputError(
            "the non-occlusion mask must be a one-channel PNG: 8-bit with 255 for non-occluded pixels "
            "(Middlebury mask0nocc.png) or a 16-bit KITTI disp_noc map.",
            field=field,
            file=str(path),
        )
    if image.dtype == np.uint8 and image.max(initial=0) <= 1:  # a mask of 0s and 1s (a 1-bit image's indices)
        return image == 1
    return image == 255 if image.dtype == np.uint8 else image > 0
