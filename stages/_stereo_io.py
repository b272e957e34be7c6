"""Stereo inputs: images, calibration and a classical SGBM disparity.

The readers turn user files into plain arrays and dicts and raise
:class:`dagpipe.errors.InputError` naming the field and file when a file is
unusable; the array functions raise :class:`ValueError` naming the parameter
when the programmer passes a bad option.
"""

from __future__ import annotations

import difflib
import math
import os
import re
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import yaml

from dagpipe.errors import InputError

__all__ = [
    "CALIBRATION_KEYS",
    "check_calibration",
    "check_pair",
    "dataset_pairs",
    "read_calibration",
    "read_image",
    "sgbm_disparity",
]

SgbmMode = Literal["sgbm", "hh", "sgbm_3way", "hh4"]

CALIBRATION_KEYS = ("fx", "fy", "cx", "cy", "baseline_mm", "doffs")

_SGBM_MODES = {
    "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
    "hh": cv2.STEREO_SGBM_MODE_HH,
    "sgbm_3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    "hh4": cv2.STEREO_SGBM_MODE_HH4,
}
_DOWNSCALES = (1, 2, 4)
_MAPPING_SUFFIXES = (".yaml", ".yml", ".json")


def _check_int(name: str, value: object, *, minimum: int | None = None) -> int:
    """Return ``value`` as an int, or raise ValueError naming ``name``."""
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, np.integer))
        or (minimum is not None and value < minimum)
    ):
        expected = "an integer" if minimum is None else f"an integer >= {minimum}"
        raise ValueError(f"{name} must be {expected}, got {value!r}")
    return int(value)


def _channels(image: np.ndarray) -> int:
    return 1 if image.ndim == 2 else image.shape[2]


def _describe(image: np.ndarray) -> str:
    return f"{image.shape[1]}x{image.shape[0]} px with {_channels(image)} channel(s)"


def _check_readable_file(path: Path, *, field: str | None, what: str) -> None:
    """Raise InputError unless ``path`` is an existing, readable regular file."""
    if not path.exists():
        raise InputError(
            f"the {what} file does not exist; check the path (relative paths are "
            "resolved from the working directory).",
            field=field,
            file=str(path),
        )
    if path.is_dir():
        raise InputError(
            f"the path is a directory, not a {what} file; give the path of the file itself.",
            field=field,
            file=str(path),
        )
    try:
        with path.open("rb") as handle:
            handle.read(1)
    except OSError as exc:
        raise InputError(
            f"the {what} file cannot be read ({exc.strerror}); check its permissions.",
            field=field,
            file=str(path),
        ) from None


def _natural_key(text: str) -> list[object]:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", text)]


def dataset_pairs(dataset: str | os.PathLike[str], left_pattern: str, right_pattern: str, frame_glob: str = "*") -> list[tuple[str, Path, Path]]:
    """The ``(frame name, left, right)`` image pairs of a dataset folder or list file.

    A folder: every left image matching ``left_pattern`` (a path relative to
    the folder with ``{frame}`` for the frame name, e.g. ``{frame}_left.png``
    or ``left/{frame}.png``), whose frame name matches ``frame_glob``, pairs
    with ``right_pattern`` formatted with the same name; frames come in
    natural order of their names. A list file: one ``LEFT RIGHT [NAME]`` per
    line (``#`` starts a comment; paths relative to the list file; the name
    defaults to the left file's stem).
    """
    root = Path(dataset)
    if not root.exists():
        raise InputError("the dataset does not exist; give a folder of image pairs or a list file", field="dataset", file=str(root))
    if root.is_file():
        return _listed_pairs(root)
    for name, pattern in (("left_pattern", left_pattern), ("right_pattern", right_pattern)):
        if pattern.count("{frame}") != 1:
            raise InputError(f"must contain '{{frame}}' once, got {pattern!r}", field=name)
    head, tail = left_pattern.split("{frame}")
    matcher = re.compile(re.escape(head) + r"(?P<frame>.+?)" + re.escape(tail) + r"\Z")
    pairs = []
    for left in root.glob(left_pattern.replace("{frame}", frame_glob)):
        match = matcher.match(left.relative_to(root).as_posix())
        if match is None or not left.is_file():
            continue
        name = match.group("frame")
        right = root / right_pattern.format(frame=name)
        if not right.is_file():
            raise InputError(
                f"frame '{name}' has a left image but no right image (right_pattern {right_pattern!r})",
                field="right_pattern",
                file=str(right),
            )
        pairs.append((name, left, right))
    if not pairs:
        raise InputError(
            f"no left image matches {left_pattern.replace('{frame}', frame_glob)!r} in the dataset folder",
            field="left_pattern",
            file=str(root),
        )
    return sorted(pairs, key=lambda pair: _natural_key(pair[0]))


def _listed_pairs(path: Path) -> list[tuple[str, Path, Path]]:
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"the list file cannot be read ({exc})", field="dataset", file=str(path)) from None
    pairs = []
    for number, line in enumerate(text.splitlines(), start=1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        if len(words) not in (2, 3):
            raise InputError(f"line {number}: expected 'LEFT RIGHT [NAME]', got {line.strip()!r}", field="dataset", file=str(path))
        left, right = (path.parent / w for w in words[:2])
        for image in (left, right):
            if not image.is_file():
                raise InputError(f"line {number}: no such image {image.name!r}", field="dataset", file=str(image))
        pairs.append((words[2] if len(words) == 3 else left.stem, left, right))
    if not pairs:
        raise InputError("the list file names no image pairs", field="dataset", file=str(path))
    return pairs


def read_image(
    path: str | os.PathLike[str], *, field: str, allow_gray: bool = False
) -> np.ndarray:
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
    _check_readable_file(path, field=field, what="image")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(
            "the file is not an image OpenCV can decode (PNG, JPEG, TIFF, BMP, ...); "
            "check that it is an image and not truncated.",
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


def _middlebury_number(entries: dict[str, str], key: str, path: Path) -> float:
    try:
        return float(entries[key])
    except ValueError:
        raise InputError(
            f"'{key}' must be a number, got {entries[key]!r}.", field=key, file=str(path)
        ) from None


def _middlebury_matrix(entries: dict[str, str], key: str, path: Path) -> np.ndarray:
    rows = entries[key].strip("[] ").split(";")
    try:
        matrix = np.array([[float(v) for v in row.split()] for row in rows])
    except ValueError:
        matrix = np.empty(0)
    if matrix.shape != (3, 3):
        raise InputError(
            f"'{key}' must be a 3x3 matrix written '[f 0 cx; 0 f cy; 0 0 1]', "
            f"got {entries[key]!r}.",
            field=key,
            file=str(path),
        )
    return matrix


def _parse_middlebury(text: str, path: Path) -> dict[str, float]:
    """Calibration from Middlebury 2014 ``calib.txt`` lines ``key=value``."""
    entries: dict[str, str] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, value = line.partition("=")
        if not sep:
            raise InputError(
                f"line {number} ({line.strip()!r}) is not a 'key=value' line of a "
                "Middlebury calib.txt; YAML or JSON calibration files must end in "
                ".yaml, .yml or .json.",
                file=str(path),
            )
        entries[key.strip()] = value.strip()
    for key in ("cam0", "baseline"):
        if key not in entries:
            raise InputError(
                f"the Middlebury calib.txt has no '{key}=' line; add it.",
                field=key,
                file=str(path),
            )
    cam0 = _middlebury_matrix(entries, "cam0", path)
    if "doffs" in entries:
        doffs = _middlebury_number(entries, "doffs", path)
    elif "cam1" in entries:
        # doffs is by definition the principal-point offset of the right camera.
        doffs = float(_middlebury_matrix(entries, "cam1", path)[0, 2] - cam0[0, 2])
    else:
        doffs = 0.0
    return {
        "fx": float(cam0[0, 0]),
        "fy": float(cam0[1, 1]),
        "cx": float(cam0[0, 2]),
        "cy": float(cam0[1, 2]),
        "baseline_mm": _middlebury_number(entries, "baseline", path),
        "doffs": doffs,
    }


def _parse_mapping(text: str, path: Path) -> dict[str, float]:
    """Calibration from a YAML or JSON mapping with the six keys."""
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise InputError(
            f"the calibration file is not valid YAML/JSON ({exc}); fix its syntax.",
            file=str(path),
        ) from None
    if not isinstance(data, dict):
        raise InputError(
            "the calibration file must hold a mapping with keys "
            f"{', '.join(CALIBRATION_KEYS)}; got a {type(data).__name__}.",
            file=str(path),
        )
    for key in data:
        if key not in CALIBRATION_KEYS:
            close = difflib.get_close_matches(str(key), CALIBRATION_KEYS, n=1)
            hint = f" Did you mean '{close[0]}'?" if close else ""
            raise InputError(
                f"unknown calibration key '{key}'; the keys are "
                f"{', '.join(CALIBRATION_KEYS)}.{hint}",
                field=str(key),
                file=str(path),
            )
    calib = {"doffs": 0.0, **data}
    for key in CALIBRATION_KEYS:
        if key not in calib:
            raise InputError(
                f"the calibration has no '{key}'; add it (doffs alone is optional).",
                field=key,
                file=str(path),
            )
    return {key: calib[key] for key in CALIBRATION_KEYS}


def read_calibration(path: str | os.PathLike[str]) -> dict[str, float]:
    """Read pinhole stereo calibration from a file.

    Parameters
    ----------
    path : str or path-like
        Either a Middlebury 2014 ``calib.txt`` [Sch14]_ (any suffix but the
        ones below): ``cam0=[f 0 cx; 0 f cy; 0 0 1]``, ``baseline=`` in mm,
        optional ``doffs=`` and ``cam1=``, other keys (``width``, ``ndisp``,
        ...) ignored; or a ``.yaml``/``.yml``/``.json`` mapping with keys
        ``fx, fy, cx, cy, baseline_mm`` and optional ``doffs``.

    Returns
    -------
    calibration : dict of str to float
        Keys ``fx, fy, cx, cy`` (px), ``baseline_mm`` (mm) and ``doffs``
        (px), checked by :func:`check_calibration`.

    Raises
    ------
    InputError
        If the file is missing or unreadable, malformed, lacks a key, has an
        unknown key (with a did-you-mean hint), or holds a bad value.

    Notes
    -----
    ``doffs`` is the x-difference of the principal points,
    :math:`c_{x,1} - c_{x,0}`; with it the Middlebury depth is
    :math:`Z = f B / (d + d_\\mathrm{offs})`. A Middlebury file without
    ``doffs=`` takes it from ``cam1`` when present, else 0; a mapping without
    it takes 0, which reduces to the paper's :math:`Z = f_x B / D`.

    References
    ----------
    .. [Sch14] D. Scharstein et al., "High-resolution stereo datasets with
       subpixel-accurate ground truth", GCPR 2014.
    """
    path = Path(path)
    _check_readable_file(path, field=None, what="calibration")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise InputError(
            "the calibration file is not UTF-8 text; give a Middlebury calib.txt or "
            "a YAML/JSON file.",
            file=str(path),
        ) from None
    if path.suffix.lower() in _MAPPING_SUFFIXES:
        calib = _parse_mapping(text, path)
    else:
        calib = _parse_middlebury(text, path)
    check_calibration(calib, file=str(path))
    return {key: float(value) for key, value in calib.items()}


def check_calibration(calib: dict[str, float], *, file: str | None = None) -> None:
    """Check that a calibration dict is usable for triangulation.

    Parameters
    ----------
    calib : dict
        Keys ``fx, fy, cx, cy, baseline_mm, doffs``.
    file : str, optional
        The file the values came from, named in errors.

    Raises
    ------
    InputError
        If a key is missing, a value is not a finite real number, or one of
        ``fx``, ``fy``, ``baseline_mm`` is not strictly positive (Eq. (1) of
        the paper, :math:`Z = f_x B / D`, needs :math:`f_x B > 0`).
    """
    for key in CALIBRATION_KEYS:
        if key not in calib:
            raise InputError(f"the calibration has no '{key}'; add it.", field=key, file=file)
        value = calib[key]
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise InputError(
                f"'{key}' must be a number, got {value!r}.", field=key, file=file
            )
        if not math.isfinite(value):
            raise InputError(f"'{key}' must be finite, got {value!r}.", field=key, file=file)
        if key in ("fx", "fy", "baseline_mm") and value <= 0:
            unit = "mm" if key == "baseline_mm" else "px"
            raise InputError(
                f"'{key}' must be > 0 ({unit}), got {value!r}; check the calibration.",
                field=key,
                file=file,
            )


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


def _matching_range(min_disparity: int, num_disparities: int, scale: int) -> tuple[int, int]:
    """Disparity search range at 1/scale resolution that covers the full one."""
    low = math.floor(min_disparity / scale)
    count = math.ceil((min_disparity + num_disparities) / scale) - low
    return low, 16 * math.ceil(count / 16)


def sgbm_disparity(
    left: np.ndarray,
    right: np.ndarray,
    *,
    min_disparity: int = 0,
    num_disparities: int = 128,
    block_size: int = 5,
    mode: SgbmMode = "sgbm_3way",
    p1: int | None = None,
    p2: int | None = None,
    disp12_max_diff: int = 1,
    pre_filter_cap: int = 63,
    uniqueness_ratio: int = 10,
    speckle_window_size: int = 100,
    speckle_range: int = 2,
    downscale: int = 1,
) -> np.ndarray:
    """Dense disparity of a rectified pair by semi-global block matching.

    A classical stand-in for DEFOM-Stereo that needs no GPU or weights.

    Parameters
    ----------
    left, right : (H, W, C) or (H, W) ndarray of uint8
        Rectified images, C = 1 or 3, same size (see :func:`check_pair`).
    min_disparity : int, optional
        Smallest disparity searched (px at full resolution).
    num_disparities : int, optional
        Width of the searched range, a positive multiple of 16.
    block_size : int, optional
        Odd matching window side ``b >= 1`` (px at matching resolution).
    mode : {"sgbm", "hh", "sgbm_3way", "hh4"}, optional
        OpenCV variant: 5-direction SGBM, full 8-direction dynamic
        programming, the faster 3-way SGBM, or 4-direction HH.
    p1, p2 : int, optional
        Smoothness penalties for disparity changes of 1 and of more than 1
        between neighbours; ``0 <= p1 < p2``. Default
        :math:`P_1 = 8 c b^2`, :math:`P_2 = 32 c b^2` with c channels.
    disp12_max_diff : int, optional
        Largest left-right consistency error in px; non-positive disables.
    pre_filter_cap : int, optional
        Clip of the prefiltered x-derivative, >= 1.
    uniqueness_ratio : int, optional
        Margin in percent by which the best cost must beat the second, >= 0.
    speckle_window_size : int, optional
        Largest speckle region invalidated, 0 disables, >= 0.
    speckle_range : int, optional
        Largest disparity variation inside a speckle region, >= 0.
    downscale : {1, 2, 4}, optional
        Match at 1/downscale resolution and bring the result back.

    Returns
    -------
    disparity : (H, W) ndarray of float32
        Disparity in px of the full-resolution left image; NaN where there
        is no valid match.

    Raises
    ------
    InputError
        If the images differ in size, or are too narrow for the disparity
        range (no column would have every candidate inside the right image).

    Notes
    -----
    OpenCV [Hir08]_ returns fixed-point ``int16`` values :math:`16 d`; they
    are divided by 16. It marks invalid pixels with :math:`16(d_{min} - 1)`,
    including the left band ``x < d_min + n_d`` (right band ``x >= W +
    d_min`` when :math:`d_{min} < 0`), whose pixels have no candidate in the
    right image; every value outside :math:`[d_{min}, d_{min} + n_d)` becomes
    NaN.

    With ``downscale`` :math:`s > 1` both images are padded by edge
    replication to multiples of :math:`s` and averaged over :math:`s \\times s`
    blocks (``cv2.INTER_AREA``); the search range becomes
    :math:`[\\lfloor d_{min}/s \\rfloor, \\lceil (d_{min}+n_d)/s \\rceil)` widened
    to a multiple of 16. Each low-resolution disparity is multiplied by
    :math:`s` and copied to its :math:`s \\times s` block (nearest-neighbour
    upsampling, which never mixes valid and invalid pixels, so NaN stays
    exactly where matching failed). Block size and penalties keep their
    values at the matching resolution.

    References
    ----------
    .. [Hir08] H. Hirschmuller, "Stereo processing by semiglobal matching and
       mutual information", IEEE TPAMI 30(2), 2008.
    """
    for name, image in (("left", left), ("right", right)):
        if image.dtype != np.uint8 or image.ndim not in (2, 3) or (
            image.ndim == 3 and image.shape[2] not in (1, 3)
        ):
            raise ValueError(
                f"{name} must be an (H, W) or (H, W, 1|3) uint8 array, got "
                f"{image.dtype} of shape {image.shape}"
            )
    check_pair(left, right)
    min_disparity = _check_int("min_disparity", min_disparity)
    num_disparities = _check_int("num_disparities", num_disparities, minimum=16)
    if num_disparities % 16:
        raise ValueError(f"num_disparities must be a multiple of 16, got {num_disparities}")
    block_size = _check_int("block_size", block_size, minimum=1)
    if block_size % 2 == 0:
        raise ValueError(f"block_size must be odd, got {block_size}")
    if mode not in _SGBM_MODES:
        raise ValueError(f"mode must be one of {sorted(_SGBM_MODES)}, got {mode!r}")
    if downscale not in _DOWNSCALES:
        raise ValueError(f"downscale must be one of {_DOWNSCALES}, got {downscale!r}")
    channels = _channels(left)
    p1 = 8 * channels * block_size**2 if p1 is None else _check_int("p1", p1, minimum=0)
    p2 = 32 * channels * block_size**2 if p2 is None else _check_int("p2", p2, minimum=0)
    if p2 <= p1:
        raise ValueError(f"p2 must be greater than p1, got p1={p1}, p2={p2}")
    disp12_max_diff = _check_int("disp12_max_diff", disp12_max_diff)
    pre_filter_cap = _check_int("pre_filter_cap", pre_filter_cap, minimum=1)
    uniqueness_ratio = _check_int("uniqueness_ratio", uniqueness_ratio, minimum=0)
    speckle_window_size = _check_int("speckle_window_size", speckle_window_size, minimum=0)
    speckle_range = _check_int("speckle_range", speckle_range, minimum=0)

    height, width = left.shape[:2]
    low, count = _matching_range(min_disparity, num_disparities, downscale)
    pad_y, pad_x = -height % downscale, -width % downscale
    small = ((width + pad_x) // downscale, (height + pad_y) // downscale)
    # OpenCV matches only columns with every candidate inside the right image.
    if small[0] + min(low, 0) <= max(low + count, 0):
        raise InputError(
            f"the images are {width} px wide, too narrow to search disparities "
            f"{min_disparity} to {min_disparity + num_disparities} at 1/{downscale} "
            "resolution; lower num_disparities or downscale.",
            field="num_disparities",
        )
    if downscale > 1:
        left, right = (
            cv2.resize(
                cv2.copyMakeBorder(image, 0, pad_y, 0, pad_x, cv2.BORDER_REPLICATE),
                small,
                interpolation=cv2.INTER_AREA,
            )
            for image in (left, right)
        )
    matcher = cv2.StereoSGBM_create(
        minDisparity=low,
        numDisparities=count,
        blockSize=block_size,
        P1=p1,
        P2=p2,
        disp12MaxDiff=disp12_max_diff,
        preFilterCap=pre_filter_cap,
        uniquenessRatio=uniqueness_ratio,
        speckleWindowSize=speckle_window_size,
        speckleRange=speckle_range,
        mode=_SGBM_MODES[mode],
    )
    disparity = matcher.compute(left, right).astype(np.float32) * np.float32(downscale / 16)
    if downscale > 1:
        disparity = np.repeat(np.repeat(disparity, downscale, axis=0), downscale, axis=1)
        disparity = disparity[:height, :width]
    outside = (disparity < min_disparity) | (disparity >= min_disparity + num_disparities)
    disparity[outside] = np.nan
    return np.ascontiguousarray(disparity)
