"""Stereo calibration files, and calibration brought to the images it serves.

Three file formats hold the calibration of a rectified pair (see
:func:`read_calibration`): Middlebury's ``calib.txt``, KITTI's
``calib_cam_to_cam.txt`` (or the per-frame ``P2:``/``P3:`` files; ``ndisp``
is then KITTI's bound, 256 px, the most its disparity files hold), and a
YAML/JSON mapping. A calibration belongs to one image size: when the file
states it (Middlebury ``width``/``height``, KITTI ``S_rect_02``, the
mapping's optional ``width``/``height``), :func:`fit_calibration` checks it
against the images, so that a full-resolution calibration is never
silently used with half-resolution images.
"""

from __future__ import annotations

import difflib
import logging
import math
import os
from pathlib import Path

import numpy as np

from dagpipe.errors import InputError
from dagpipe.model.yamlsafe import YamlProblem, safe_load
from stages._files import SMALL_FILE_BYTES, check_readable_file

__all__ = ["CALIBRATION_KEYS", "check_calibration", "fit_calibration", "read_calibration", "scale_calibration"]

log = logging.getLogger(__name__)

CALIBRATION_KEYS = ("fx", "fy", "cx", "cy", "baseline_mm", "doffs")
SIZE_KEYS = ("width", "height")
_MAPPING_SUFFIXES = (".yaml", ".yml", ".json")
_KITTI_KEYS = ("P_rect_02", "P_rect_03", "P2", "P3")


def _middlebury_number(entries: dict[str, str], key: str, path: Path) -> float:
    try:
        return float(entries[key])
    except ValueError:
        raise InputError(f"'{key}' must be a number, got {entries[key]!r}.", field=key, file=str(path)) from None


def _middlebury_matrix(entries: dict[str, str], key: str, path: Path) -> np.ndarray:
    rows = entries[key].strip("[] ").split(";")
    try:
        matrix = np.array([[float(v) for v in row.split()] for row in rows])
    except ValueError:
        matrix = np.empty(0)
    if matrix.shape != (3, 3):
        raise InputError(
            f"'{key}' must be a 3x3 matrix written '[f 0 cx; 0 f cy; 0 0 1]', got {entries[key]!r}.",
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
    calib = {
        "fx": float(cam0[0, 0]),
        "fy": float(cam0[1, 1]),
        "cx": float(cam0[0, 2]),
        "cy": float(cam0[1, 2]),
        "baseline_mm": _middlebury_number(entries, "baseline", path),
        "doffs": doffs,
    }
    for key in (*SIZE_KEYS, "ndisp"):
        if key in entries:
            calib[key] = _middlebury_number(entries, key, path)
    return calib


def _kitti_matrix(entries: dict[str, str], key: str, path: Path) -> np.ndarray:
    try:
        matrix = np.array([float(v) for v in entries[key].split()])
    except ValueError:
        matrix = np.empty(0)
    if matrix.size != 12:
        raise InputError(f"'{key}' must be a 3x4 projection matrix of 12 numbers, got {entries[key]!r:.80}.", field=key, file=str(path))
    return matrix.reshape(3, 4)


def _parse_kitti(text: str, path: Path) -> dict[str, float]:
    """Calibration from KITTI's ``calib_cam_to_cam.txt`` (``P_rect_02``, ``P_rect_03``, ``S_rect_02``)
    or a per-frame calibration file (``P2``, ``P3``): the left colour camera 2 and the right one, 3.

    With :math:`P_i = K_i [I \\mid t_i]`, :math:`t_{i,x} = P_i[0, 3] / P_i[0, 0]` (metres), so the
    baseline is :math:`(t_{2,x} - t_{3,x})` x 1000 mm and ``doffs`` the difference of the principal points.
    """
    entries = {}
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if sep:
            entries[key.strip()] = value.strip()
    names = ("P_rect_02", "P_rect_03") if "P_rect_02" in entries else ("P2", "P3")
    for key in names:
        if key not in entries:
            raise InputError(f"the KITTI calibration has no '{key}:' line; add it.", field=key, file=str(path))
    left, right = (_kitti_matrix(entries, key, path) for key in names)
    calib = {
        "fx": float(left[0, 0]),
        "fy": float(left[1, 1]),
        "cx": float(left[0, 2]),
        "cy": float(left[1, 2]),
        "baseline_mm": float((left[0, 3] / left[0, 0] - right[0, 3] / right[0, 0]) * 1000.0),
        "doffs": float(right[0, 2] - left[0, 2]),
    }
    if "S_rect_02" in entries:
        size = entries["S_rect_02"].split()
        try:
            calib["width"], calib["height"] = (float(v) for v in size)
        except ValueError:
            raise InputError(
                f"'S_rect_02' must be the image width and height, got {entries['S_rect_02']!r}.", field="S_rect_02", file=str(path)
            ) from None
    # KITTI's disparity PNGs hold at most 256 px: the bound a search needs, as Middlebury's ndisp
    calib["ndisp"] = 256.0
    return calib


def _parse_mapping(text: str, path: Path) -> dict[str, float]:
    """Calibration from a YAML or JSON mapping with the six keys."""
    try:
        data = safe_load(text)
    except YamlProblem as exc:
        raise InputError(
            f"the calibration file is not valid YAML/JSON ({exc}); fix its syntax.",
            file=str(path),
        ) from None
    if not isinstance(data, dict):
        raise InputError(
            f"the calibration file must hold a mapping with keys {', '.join(CALIBRATION_KEYS)}; got a {type(data).__name__}.",
            file=str(path),
        )
    known = (*CALIBRATION_KEYS, *SIZE_KEYS)
    for key in data:
        if key not in known:
            close = difflib.get_close_matches(str(key), known, n=1)
            hint = f" Did you mean '{close[0]}'?" if close else ""
            raise InputError(
                f"unknown calibration key '{key}'; the keys are {', '.join(known)}.{hint}",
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
    if any(k in calib for k in SIZE_KEYS) and not all(k in calib for k in SIZE_KEYS):
        raise InputError("give both 'width' and 'height' of the images the calibration is for, or neither.", field="width", file=str(path))
    return {key: calib[key] for key in known if key in calib}


def read_calibration(path: str | os.PathLike[str]) -> dict[str, float]:
    """Read pinhole stereo calibration from a file.

    Parameters
    ----------
    path : str or path-like
        One of: a Middlebury 2014 ``calib.txt`` [Sch14]_ (any suffix but the
        ones below): ``cam0=[f 0 cx; 0 f cy; 0 0 1]``, ``baseline=`` in mm,
        optional ``doffs=``, ``cam1=``, ``width=``, ``height=`` and
        ``ndisp=``, other keys (``vmin``, ``isint``, ...) ignored; a KITTI
        calibration (``P_rect_02:``/``P_rect_03:`` lines of
        ``calib_cam_to_cam.txt``, with ``S_rect_02:`` the image size, or
        ``P2:``/``P3:`` lines) [Gei12]_; or a ``.yaml``/``.yml``/``.json``
        mapping with keys ``fx, fy, cx, cy, baseline_mm`` and optional
        ``doffs``, ``width``, ``height``.

    Returns
    -------
    calibration : dict of str to float
        Keys ``fx, fy, cx, cy`` (px), ``baseline_mm`` (mm) and ``doffs``
        (px), checked by :func:`check_calibration`; and, when the file has
        them, ``width`` and ``height`` (px) of the images it is for and
        Middlebury's ``ndisp`` (a bound on the disparities, px).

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
    .. [Gei12] A. Geiger, P. Lenz and R. Urtasun, "Are we ready for
       autonomous driving? The KITTI vision benchmark suite", CVPR 2012.
    """
    path = Path(path)
    check_readable_file(path, field=None, what="calibration", max_bytes=SMALL_FILE_BYTES)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise InputError(
            "the calibration file is not UTF-8 text; give a Middlebury calib.txt or a YAML/JSON file.",
            file=str(path),
        ) from None
    if path.suffix.lower() in _MAPPING_SUFFIXES:
        calib = _parse_mapping(text, path)
    elif any(line.split(":", 1)[0].strip() in _KITTI_KEYS for line in text.splitlines()):
        calib = _parse_kitti(text, path)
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
    for key in (*CALIBRATION_KEYS, *(k for k in (*SIZE_KEYS, "ndisp") if k in calib)):
        value = calib[key]
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise InputError(f"'{key}' must be a number, got {value!r}.", field=key, file=file)
        if not math.isfinite(value):
            raise InputError(f"'{key}' must be finite, got {value!r}.", field=key, file=file)
        if key in ("fx", "fy", "baseline_mm", *SIZE_KEYS, "ndisp") and value <= 0:
            unit = "mm" if key == "baseline_mm" else "px"
            raise InputError(
                f"'{key}' must be > 0 ({unit}), got {value!r}; check the calibration.",
                field=key,
                file=file,
            )


def scale_calibration(calib: dict[str, float], sx: float, sy: float) -> dict[str, float]:
    """The calibration of the images resized by ``sx`` across and ``sy`` down.

    .. math:: f_x' = s_x f_x,\\ c_x' = s_x c_x,\\ d_\\mathrm{offs}' = s_x d_\\mathrm{offs},
              \\ f_y' = s_y f_y,\\ c_y' = s_y c_y

    (and ``ndisp`` with :math:`s_x`; the baseline does not change). The
    principal point is scaled as Middlebury scales its half- and
    quarter-size calibrations (and scikit-image its Motorcycle sample),
    without the half-pixel shift an exact pixel-centre mapping would add:
    at most half a pixel, which moves no depth.
    """
    scaled = dict(calib)
    for key in ("fx", "cx", "doffs", "ndisp", "width"):
        if key in scaled:
            scaled[key] = calib[key] * sx
    for key in ("fy", "cy", "height"):
        if key in scaled:
            scaled[key] = calib[key] * sy
    return scaled


def fit_calibration(
    calib: dict[str, float],
    image_size: tuple[int, int],
    *,
    rescale: bool = False,
    check_units: bool = True,
    file: str | None = None,
    field: str | None = None,
) -> dict[str, float]:
    """Check a calibration against the size of its images; return it for them (without size keys).

    Parameters
    ----------
    calib : dict
        As :func:`read_calibration` returns it, with ``width`` and
        ``height`` when the file states the image size.
    image_size : (int, int)
        ``(width, height)`` of the images, px.
    rescale : bool, optional
        When the sizes differ, scale the intrinsics to the images (both
        sides by the same factor, within a pixel) instead of refusing.
    check_units : bool, optional
        Refuse a baseline under 5 mm and a focal length under a tenth of
        the image width (a field of view near 180 degrees): the marks of
        metres where millimetres, or millimetres where pixels, are meant.

    Raises
    ------
    InputError
        If the calibration is for another image size and ``rescale`` is
        False, or the two sizes differ in aspect, or ``rescale`` is asked
        for a calibration that does not state its size, or (``check_units``)
        its baseline or focal length is implausible.

    Notes
    -----
    A calibration without a size cannot be checked; its principal point
    should still lie near the image centre (within 20 % of the image's
    width and height of it), and a warning says so when it does not: the
    mark of a calibration made for other-sized images (a 1080p one used at
    720p puts it a quarter of the width off).
    """
    width, height = image_size
    fitted = {k: v for k, v in calib.items() if k not in SIZE_KEYS}
    if all(k in calib for k in SIZE_KEYS):
        cw, ch = calib["width"], calib["height"]
        if (round(cw), round(ch)) != (width, height):
            if not rescale:
                raise InputError(
                    f"the calibration is for {cw:g}x{ch:g} px images but the images are {width}x{height} px: "
                    f"give the calibration of these images, or set scale_calibration: true to scale its "
                    f"intrinsics by {width / cw:.4g}.",
                    field=field,
                    file=file,
                )
            sx, sy = width / cw, height / ch
            if abs(sx * ch - height) > 1.0 or abs(sy * cw - width) > 1.0:
                raise InputError(
                    f"the calibration's images ({cw:g}x{ch:g} px) and these ({width}x{height} px) differ in "
                    "aspect ratio, so no scaling relates them; give the calibration of these images.",
                    field=field,
                    file=file,
                )
            fitted = {k: v for k, v in scale_calibration(calib, sx, sy).items() if k not in SIZE_KEYS}
    elif rescale:
        raise InputError(
            "scale_calibration needs the size of the images the calibration is for: add width and height to it.",
            field=field,
            file=file,
        )
    if check_units and fitted["baseline_mm"] < 5.0:
        raise InputError(
            f"the baseline is {fitted['baseline_mm']:.4g} mm, smaller than any stereo rig's: give it in millimetres "
            "(depths scale with it), or set check_units: false if it is right.",
            field=field or "baseline_mm",
            file=file,
        )
    if check_units and fitted["fx"] < width / 10:
        raise InputError(
            f"the focal length fx is {fitted['fx']:.4g} px for {width} px wide images (a field of view near 180 "
            "degrees): give it in pixels (depths scale with it), or set check_units: false if it is right.",
            field=field or "fx",
            file=file,
        )
    if abs(fitted["cx"] - width / 2) > 0.2 * width or abs(fitted["cy"] - height / 2) > 0.2 * height:
        log.warning(
            "the principal point (%.1f, %.1f) lies far from the centre of the %dx%d images: a calibration made for "
            "other-sized images gives wrong depths; check it (add width and height to the calibration to have it checked)",
            fitted["cx"],
            fitted["cy"],
            width,
            height,
        )
    return fitted
