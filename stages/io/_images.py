"""Stereo images, a classical SGBM disparity, and checks of what a matcher found.

The readers turn user files into plain arrays and dicts and raise
:class:`dagpipe.errors.InputError` naming the field and file when a file is
unusable; the array functions raise :class:`ValueError` naming the parameter
when the programmer passes a bad option.
"""

from __future__ import annotations

import os
import stat
import threading
from pathlib import Path

import cv2
import numpy as np

from dagpipe.errors import InputError
from stages._files import check_readable_file

__all__ = [
    "check_pair",
    "read_image",
    "resize_image",
    "resize_masks",
    "scaled_size",
]


def _channels(image: np.ndarray) -> int:
    return 1 if image.ndim == 2 else image.shape[2]


def _describe(image: np.ndarray) -> str:
    return f"{image.shape[1]}x{image.shape[0]} px with {_channels(image)} channel(s)"


def read_image(path: str | os.PathLike[str], *, field: str, allow_gray: bool = False) -> np.ndarray:
    """Read an 8-bit image file as an RGB array.

    Parameters
    ----------
    path : str or path-like
        Image file in any format OpenCV decodes (PNG, JPEG, TIFF, BMP, ...).
    field : str
        Name of the configuration field the path came from, used in errors.
    allow_gray : bool, optional
        Accept single-channel images and return them as three equal channels.
        Off by default because the colour stages (LAB validation, coloured
        point clouds) need real colour, and a grayscale file given where a
        colour image was expected is usually a mistake.

    Returns
    -------
    image : (H, W, 3) ndarray of uint8
        The pixels in RGB order. An alpha channel is dropped.

    Raises
    ------
    InputError
        If the file is missing, a directory, unreadable, not an image, not
        8-bit, or grayscale while ``allow_gray`` is False.

    Notes
    -----
    The file is read with ``cv2.IMREAD_UNCHANGED``, so the EXIF orientation
    tag is ignored: a rectified stereo pair must keep the pixel order its
    calibration refers to. 16-bit (and floating-point) images are rejected
    rather than scaled, because no scaling is right for every camera (a
    12-bit sensor stored in 16 bits would come out nearly black); the user
    converts them with the scaling that suits the data.
    """
    path = Path(path)
    check_readable_file(path, field=field, what="image")
    image = decode_image(path, field=field)
    if image is None:
        raise InputError(
            "the file is not an image OpenCV can decode (PNG, JPEG, TIFF, BMP, ...); check that it is an image and not truncated.",
            field=field,
            file=str(path),
        )
    if image.dtype != np.uint8:
        bits = "a 16-bit" if image.dtype == np.uint16 else f"a {image.dtype}"
        raise InputError(
            f"the image is {bits} image; stereo matching needs 8-bit images, so "
            "convert it to 8 bits per channel with the scaling that suits the camera.",
            field=field,
            file=str(path),
        )
    channels = _channels(image)
    if channels <= 2:
        if not allow_gray:
            raise InputError(
                "the image is grayscale but a colour (RGB) image is expected; give the "
                "colour image, or allow grayscale input for this field.",
                field=field,
                file=str(path),
            )
        gray = image if image.ndim == 2 else image[..., 0]
        return np.repeat(gray[..., None], 3, axis=2)
    code = cv2.COLOR_BGR2RGB if channels == 3 else cv2.COLOR_BGRA2RGB
    return cv2.cvtColor(image, code)


_OPENCV_LOG = threading.Lock()


def decode_image(path: Path, *, field: str | None) -> np.ndarray | None:
    """``cv2.imread(path, IMREAD_UNCHANGED)``: an image declaring more than :data:`MAX_IMAGE_PIXELS` refused from
    its header, and a broken PNG refused with what is wrong with it, before a pixel is decoded.

    libpng writes a corrupt file's complaint ("IDAT: CRC error") to the process's stderr itself, bare; so
    a PNG's chunks are checked with Pillow (``verify``: their checksums, no decoding) before OpenCV reads
    it, and the complaint is the error's, naming the file. OpenCV's own log is silenced while it reads
    (under a lock: the level saved and restored by one reader at a time).
    """
    check_image_size(path, field=field)
    if Path(path).suffix.lower() == ".png":
        from PIL import Image, UnidentifiedImageError  # lazy, for start-up: Pillow

        try:
            with Image.open(path) as image:
                image.verify()
        except UnidentifiedImageError:
            pass  # no PNG at all (no libpng error to come): the reader below says it is not an image
        except (OSError, SyntaxError, ValueError) as exc:
            raise InputError(
                f"cannot decode the PNG: it is broken ({exc}); check that it is an image and not truncated.", field=field, file=str(path)
            ) from None
    with _OPENCV_LOG:
        level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
        try:
            return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        except cv2.error as exc:
            text = str(exc)
            if "Insufficient memory" in text or "allocate" in text:
                reason = f"it declares more pixels than memory holds, more than the {MAX_IMAGE_PIXELS:,} an input image may have"
            else:
                reason = text.strip().splitlines()[-1][:120]
            raise InputError(f"OpenCV cannot decode the image: {reason}.", field=field, file=str(path)) from None
        finally:
            cv2.utils.logging.setLogLevel(level)


def check_pair(
    left: np.ndarray,
    right: np.ndarray,
    *,
    left_file: str | None = None,
    right_file: str | None = None,
) -> None:
    """Check that two images form a stereo pair of one size.

    Parameters
    ----------
    left, right : (H, W) or (H, W, C) ndarray
        The rectified left and right images.
    left_file, right_file : str, optional
        Their files, named in the error.

    Raises
    ------
    InputError
        If the heights, widths or channel counts differ.
    """
    if left.shape[:2] != right.shape[:2] or _channels(left) != _channels(right):
        names = f" ('{left_file or 'left'}' and '{right_file or 'right'}')"
        raise InputError(
            f"the left and right images{names} differ: left is {_describe(left)}, right "
            f"is {_describe(right)}; give a rectified pair of the same size and format."
        )


def scaled_size(shape: tuple[int, int], scale: float) -> tuple[int, int]:
    """``(H, W)`` of an image of ``shape`` resized by ``scale`` (rounded, at least 1 px)."""
    return max(1, round(shape[0] * scale)), max(1, round(shape[1] * scale))


def resize_image(image: np.ndarray, shape: tuple[int, int], *, labels: bool = False) -> np.ndarray:
    """``image`` resized to ``shape`` (H, W).

    Pixel values are averaged over each new pixel's area (``cv2.INTER_AREA``);
    ``labels`` (masks, disparities, ids) take the value of the nearest source
    pixel instead (``cv2.INTER_NEAREST``), which never mixes two objects or
    a value with an unknown (NaN) one.
    """
    if image.shape[:2] == tuple(shape):
        return image
    source = image.view(np.uint8) if image.dtype == bool else image
    resized = cv2.resize(source, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST if labels else cv2.INTER_AREA)
    return resized.astype(bool) if image.dtype == bool else resized


def resize_masks(masks: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A (K, H, W) stack of masks resized to ``shape`` (H, W) by nearest pixel, as :func:`resize_image` resizes labels."""
    if masks.shape[1:] == tuple(shape):
        return masks
    if not len(masks):
        return np.zeros((0, *shape), dtype=bool)
    return np.stack([resize_image(mask, shape, labels=True) for mask in masks])


MAX_IMAGE_PIXELS = 200_000_000  # a 14k x 14k image; a larger header is a bomb, not a photograph
_PILLOW_LIMIT = threading.Lock()


def image_header_size(path: str | os.PathLike[str]) -> tuple[int, int] | None:
    """``(W, H)`` an image file's header declares, without decoding its pixels (None: not a format whose
    header Pillow reads, or no readable image there)."""
    try:
        info = os.stat(path)
    except (OSError, ValueError):  # missing, unreadable, a NUL in the name: the reader says what is wrong
        return None
    if not stat.S_ISREG(info.st_mode):
        return None  # a FIFO or a device would block or never end: the reader refuses those itself
    # remembered by what a rewrite changes (ctime and the inode cannot be set back as an mtime can): a dataset's
    # frames are listed on every look of a live run
    key = (os.fspath(path), info.st_size, info.st_mtime_ns, info.st_ctime_ns, info.st_ino)
    if key not in _HEADER_SIZES:
        if len(_HEADER_SIZES) > 100_000:
            _HEADER_SIZES.clear()
        _HEADER_SIZES[key] = _read_header_size(path)
    return _HEADER_SIZES[key]


_HEADER_SIZES: dict[tuple[str, int, int, int, int], tuple[int, int] | None] = {}


def _read_header_size(path: str | os.PathLike[str]) -> tuple[int, int] | None:
    from PIL import Image, UnidentifiedImageError  # lazy, for start-up: Pillow

    # Pillow's own limit (a warning, then an error at twice it) is lifted while the header is read, under a
    # lock so that two readers do not leave it lifted; callers apply the project's limit
    with _PILLOW_LIMIT:
        pillow_limit, Image.MAX_IMAGE_PIXELS = Image.MAX_IMAGE_PIXELS, None
        try:
            with Image.open(path) as image:
                return int(image.size[0]), int(image.size[1])
        except (UnidentifiedImageError, OSError, ValueError, SyntaxError):
            return None
        finally:
            Image.MAX_IMAGE_PIXELS = pillow_limit


def check_image_size(path: Path, *, field: str | None) -> None:
    """Refuse an image whose header declares more than :data:`MAX_IMAGE_PIXELS` pixels, before decoding it."""
    size = image_header_size(path)
    if size is None:
        return  # not a format Pillow reads the header of: OpenCV's own limit applies
    width, height = size
    if width * height > MAX_IMAGE_PIXELS:
        raise InputError(
            f"the image is {width}x{height} px, more than the {MAX_IMAGE_PIXELS:,} pixels an input image may have.",
            field=field,
            file=str(path),
        )
