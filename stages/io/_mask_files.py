"""Instance-mask sets read from and written to files.

A mask set is ``(masks, scores, ids)``: ``masks`` a ``(K, H, W)`` bool
array, one instance per slice, ``scores`` a ``(K,)`` float32 array of
confidences in [0, 1], and ``ids`` a ``(K,)`` int32 array of the instance
ids the file gives them (kept through the pipeline, so a branch keeps its
number in metrics, point-cloud files and figures). Three file formats hold
one:

``.json``
    COCO [Lin14]_: a list of annotations, or a COCO dict with
    ``"annotations"`` (and optionally one ``"images"`` entry giving
    ``height``/``width``, which fixes the size when there are no
    annotations and is needed for polygons). Each annotation's
    ``segmentation`` is run-length encoded, ``{"size": [h, w], "counts":
    ...}`` with compressed (str) or uncompressed (list) counts, or a list of
    polygons ``[[x0, y0, x1, y1, ...], ...]`` rasterised as COCO does; an
    optional ``score``; and an optional ``id`` (every annotation has one, or
    none has and they are numbered 1, 2, ...).
``.png``
    An instance-label image: 8- or 16-bit grayscale, or a palette
    (indexed-colour) PNG whose indices are the labels. Every label not in
    ``ignore_labels`` (0, the background, by default) is one mask whose id
    is the label, in increasing order; an 8-bit image holding 255 beside
    other labels (Pascal VOC's void border, or a mask) is refused unless
    ``ignore_labels`` says which.
    A label image cannot hold overlapping masks. Scores come from an
    optional sidecar ``<stem>.scores.json`` (a JSON list, one score per
    label in increasing label order), else ``default_score``.
``.npz``
    Arrays ``masks`` (K, H, W) of bool or 0/1, optional ``scores`` (K,) and
    optional ``ids`` (K,) of distinct non-negative integers.

Errors in a file raise :class:`dagpipe.errors.InputError` with the file and,
as ``field``, the part of the file at fault.

References
----------
.. [Lin14] T.-Y. Lin et al., "Microsoft COCO: Common objects in context",
   ECCV 2014; RLE as in the ``pycocotools`` ``mask`` API, which encodes here.
"""

from __future__ import annotations

import json
import logging
import os
import zipfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.lib import format as npy
from pycocotools import mask as coco_mask

from dagpipe.errors import InputError
from stages._files import SMALL_FILE_BYTES, check_readable_file, write_atomic
from stages._validate import check_int
from stages.io._images import MAX_IMAGE_PIXELS, check_image_size

__all__ = ["read_masks", "write_coco_rle", "write_label_png"]

_SUFFIXES = (".json", ".png", ".npz")
_MAX_ID = 2**31 - 1

log = logging.getLogger(__name__)


def _check_score_array(scores: np.ndarray, count: int) -> str | None:
    """Describe what is wrong with ``scores`` for ``count`` masks, or None."""
    if scores.shape != (count,):
        return f"there must be one score per mask ({count}), got shape {scores.shape}"
    if scores.dtype.kind not in "iuf":
        return f"scores must be numbers, got dtype {scores.dtype}"
    bad = np.flatnonzero(~((scores >= 0) & (scores <= 1)))
    if bad.size:
        return f"scores must lie in [0, 1], got {scores[bad[0]]!r} at index {bad[0]}"
    return None


def _scores_from(values: Any, count: int, *, file: Path, field: str) -> np.ndarray:
    """Scores read from a file, as float32, or InputError."""
    if not isinstance(values, (list, np.ndarray)) or any(isinstance(v, (bool, str)) or v is None for v in values):
        raise InputError(
            f"scores must be a list of numbers in [0, 1], got {values!r:.80}.",
            field=field,
            file=str(file),
        )
    scores = np.asarray(values)
    problem = _check_score_array(scores, count)
    if problem:
        raise InputError(f"{problem}; fix the scores.", field=field, file=str(file))
    return scores.astype(np.float32)


def _check_frame(frame: tuple[int, int], image_shape: tuple[int, int] | None, *, file: Path) -> None:
    if image_shape is not None and tuple(frame) != tuple(image_shape):
        raise InputError(
            f"the masks are {frame[0]}x{frame[1]} (HxW) but the image is "
            f"{image_shape[0]}x{image_shape[1]}; give masks computed on this image.",
            field="masks",
            file=str(file),
        )


def _rle_counts(counts: str) -> list[int] | None:
    """Run lengths of a compressed COCO RLE string, or None if malformed.

    Each value is stored in 5-bit groups as characters ``48 + g`` (bit 5:
    more groups follow; bit 4 of the last group: sign), and from the fourth
    value on as the difference to the value two places before.
    """
    values: list[int] = []
    value = shift = 0
    for char in counts:
        group = ord(char) - 48
        if not 0 <= group < 64:
            return None
        value |= (group & 0x1F) << shift
        shift += 5
        if group & 0x20:
            continue
        if group & 0x10:
            value -= 1 << shift
        if len(values) > 2:
            value += values[-2]
        values.append(value)
        value = shift = 0
    return values if shift == 0 else None


def _decode_polygons(polygons: list[Any], frame: tuple[int, int] | None, *, file: Path, field: str) -> np.ndarray:
    """COCO polygons ``[[x0, y0, x1, y1, ...], ...]`` as an (h, w) bool mask, rasterised as COCO does.

    pycocotools turns them into one RLE (``frPyObjects`` and ``merge``),
    which is then decoded and checked like any RLE.
    """
    if frame is None:
        raise InputError(
            "polygon segmentations need the image size: add an 'images' entry with height "
            "and width (a COCO dict), or read the file for a known image.",
            field=field,
            file=str(file),
        )
    if not polygons or not all(
        isinstance(polygon, list)
        and len(polygon) >= 6
        and len(polygon) % 2 == 0
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in polygon)
        for polygon in polygons
    ):
        raise InputError(
            "polygons must be lists of at least three x, y pairs of finite numbers, "
            f"[[x0, y0, x1, y1, x2, y2, ...], ...]; got {polygons!r:.80}.",
            field=field,
            file=str(file),
        )
    height, width = frame
    rle = coco_mask.merge(coco_mask.frPyObjects([list(map(float, p)) for p in polygons], height, width))
    return _decode_rle({"size": [height, width], "counts": rle["counts"].decode("ascii")}, file=file, field=field)


def _decode_rle(segmentation: Any, *, file: Path, field: str) -> np.ndarray:
    """One COCO RLE segmentation as an (h, w) bool mask, or InputError.

    The runs alternate background and foreground, starting with background,
    down the columns (Fortran order). They are decoded here rather than by
    ``pycocotools.mask.decode``, which does not check that the runs cover
    the frame (short runs decode into uninitialised memory) and warns on
    every call under NumPy 2; the runs have to be parsed to check them
    anyway, and expanding them is one ``np.repeat``.
    """
    if not isinstance(segmentation, dict):
        raise InputError(
            "the segmentation must be an RLE dict {'size': [h, w], 'counts': ...} or a list of "
            f"polygons, got {type(segmentation).__name__}.",
            field=field,
            file=str(file),
        )
    size, counts = segmentation.get("size"), segmentation.get("counts")
    if not isinstance(size, list) or len(size) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size):
        raise InputError(
            f"'size' must be [height, width] with positive integers, got {size!r}.",
            field=field,
            file=str(file),
        )
    height, width = size
    if isinstance(counts, str):
        runs = _rle_counts(counts)
    elif isinstance(counts, list) and all(isinstance(v, int) and not isinstance(v, bool) for v in counts):
        runs = counts
    else:
        runs = None
    if runs is None or any(v < 0 for v in runs) or sum(runs) != height * width:
        covered = "" if runs is None else f" (the runs cover {sum(runs)} px)"
        raise InputError(
            f"the RLE 'counts' are broken: they must be run lengths covering the "
            f"{height}x{width} frame ({height * width} px){covered}; re-export the masks.",
            field=field,
            file=str(file),
        )
    values = np.arange(len(runs)) % 2 == 1
    return np.repeat(values, runs).reshape(width, height).T


def _image_frame(image: Any, *, file: Path) -> tuple[int, int]:
    """(H, W) of a COCO ``images`` entry, or InputError."""
    size: tuple[Any, Any] = (image.get("height"), image.get("width")) if isinstance(image, dict) else (None, None)
    if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size):
        raise InputError(
            f"the image entry must have positive integer 'height' and 'width', got {image!r:.80}.",
            field="images[0]",
            file=str(file),
        )
    if size[0] * size[1] > MAX_IMAGE_PIXELS:
        raise InputError(
            f"the image entry declares {size[1]}x{size[0]} px, more than the {MAX_IMAGE_PIXELS:,} pixels an input "
            "image may have; nothing was decoded.",
            field="images[0]",
            file=str(file),
        )
    return size


def _annotation_ids(annotations: list[dict[str, Any]], *, file: Path) -> np.ndarray:
    """The annotations' ``id`` values (all or none given; none: 1, 2, ...), checked distinct."""
    given = ["id" in a for a in annotations]
    if not any(given):
        return np.arange(1, len(annotations) + 1, dtype=np.int32)
    if not all(given):
        missing = given.index(False)
        raise InputError(
            "some annotations have an 'id' and some do not; give every annotation an id, or none (then they are numbered 1, 2, ...).",
            field=f"annotations[{missing}].id",
            file=str(file),
        )
    return _checked_ids([a["id"] for a in annotations], len(annotations), file=file, field="annotations.id")


def _checked_ids(values: Any, count: int, *, file: Path, field: str) -> np.ndarray:
    """Instance ids as int32: ``count`` distinct integers in [0, 2^31)."""
    if not isinstance(values, (list, np.ndarray)) or any(isinstance(v, (bool, str, float)) or v is None for v in list(values)):
        raise InputError(f"ids must be integers, got {values!r:.80}.", field=field, file=str(file))
    ids = np.asarray(values)
    if ids.shape != (count,) or (ids.size and (ids.dtype.kind not in "iu" or ids.min() < 0 or ids.max() > _MAX_ID)):
        raise InputError(
            f"there must be one non-negative integer id per mask ({count}), got {values!r:.80}.",
            field=field,
            file=str(file),
        )
    unique, counts = np.unique(ids, return_counts=True)
    if (counts > 1).any():
        raise InputError(f"id {int(unique[counts > 1][0])} is given to two masks; ids must be distinct.", field=field, file=str(file))
    return ids.astype(np.int32)


def _read_coco(path: Path, default_score: float, image_shape: tuple[int, int] | None) -> tuple[list[np.ndarray], Any, np.ndarray, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except RecursionError:
        raise InputError("the JSON nests too deeply to be a masks file; re-export the masks.", file=str(path)) from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        where = f" at line {exc.lineno} column {exc.colno}" if isinstance(exc, json.JSONDecodeError) else ""
        raise InputError(
            f"the file is not valid JSON{where}; fix it or re-export the masks.",
            file=str(path),
        ) from None
    frame = None
    if isinstance(data, dict) and isinstance(data.get("annotations"), list):
        images = data.get("images", [])
        if not isinstance(images, list) or len(images) > 1:
            raise InputError(
                "the COCO file must describe one image, got "
                f"{len(images) if isinstance(images, list) else images!r} 'images'; give one "
                "file per image.",
                field="images",
                file=str(path),
            )
        if images:
            frame = _image_frame(images[0], file=path)
        annotations = data["annotations"]
    elif isinstance(data, list):
        annotations = data
    else:
        raise InputError(
            "the JSON must be a list of COCO annotations or a COCO dict with 'annotations'; re-export the masks.",
            file=str(path),
        )
    for index, annotation in enumerate(annotations):
        if not isinstance(annotation, dict) or "segmentation" not in annotation:
            raise InputError(
                "each annotation must be a dict with a 'segmentation'.",
                field=f"annotations[{index}]",
                file=str(path),
            )
    ids = _annotation_ids(annotations, file=path)
    masks, scores = [], []
    for index, annotation in enumerate(annotations):
        field = f"annotations[{index}].segmentation"
        segmentation = annotation["segmentation"]
        if isinstance(segmentation, list):
            mask = _decode_polygons(segmentation, frame or image_shape, file=path, field=field)
        else:
            mask = _decode_rle(segmentation, file=path, field=field)
        if frame is not None and mask.shape != tuple(frame):
            raise InputError(
                f"the mask is {mask.shape[0]}x{mask.shape[1]} (HxW) but the file's image "
                f"is {frame[0]}x{frame[1]}; all masks must share the image's size.",
                field=field,
                file=str(path),
            )
        frame = mask.shape
        masks.append(mask)
        scores.append(annotation.get("score", default_score))
    return masks, scores, ids, frame


def _png_labels(path: Path) -> np.ndarray:
    """The integer labels of a grayscale or palette PNG (a palette PNG's indices, not its colours)."""
    from PIL import Image, UnidentifiedImageError  # lazy, for start-up: Pillow

    check_image_size(path, field=None)  # from the header, before a pixel is decoded
    try:
        with Image.open(path) as image:
            mode = image.mode
            if mode not in ("1", "L", "P", "I", "I;16", "I;16B", "I;16L"):
                raise InputError(
                    f"a label image must be grayscale (8- or 16-bit) or a palette PNG of label indices, "
                    f"got a {mode} image with {len(image.getbands())} channel(s); save one integer label "
                    "per pixel (colour-coded masks are not label images).",
                    file=str(path),
                )
            labels = np.asarray(image)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise InputError(
            f"the file is not a PNG image that can be decoded ({exc}); re-export the label image.",
            file=str(path),
        ) from None
    if labels.dtype == bool:
        labels = labels.astype(np.uint8)
    if labels.ndim != 2 or labels.dtype.kind not in "iu" or (labels.size and labels.min() < 0):
        raise InputError(f"the label image holds no non-negative integer labels ({labels.dtype}).", file=str(path))
    return labels


def _read_png(
    path: Path, default_score: float, ignore_labels: tuple[int, ...] | None, labels_field: str
) -> tuple[np.ndarray, Any, np.ndarray, tuple[int, ...]]:
    labels = _png_labels(path)
    if ignore_labels is None:
        # beside other labels, 255 of an 8-bit label image is Pascal VOC's void (object borders) as often as a
        # mask: read either way, it would be a silent extra branch or a silently lost one, so the user says
        # which (alone with 0 it is a binary mask's object)
        if labels.dtype == np.uint8 and (labels == 255).any() and ((labels != 0) & (labels != 255)).any():
            raise InputError(
                f"the 8-bit label image holds label 255 ({int((labels == 255).sum())} px) beside other labels: Pascal "
                f"VOC's void (the borders between objects) or a mask? Set {labels_field}: [0, 255] to leave it out, "
                "or [0] to read it as a mask.",
                field=labels_field,
                file=str(path),
            )
        ignore_labels = (0,)
    values = np.unique(labels)
    values = values[~np.isin(values, ignore_labels)]
    masks = labels[None] == values[:, None, None]
    ids = _checked_ids(values, len(values), file=path, field="labels")
    sidecar = path.with_suffix(".scores.json")
    if not os.path.lexists(sidecar):
        return masks, [default_score] * len(values), ids, labels.shape
    check_readable_file(sidecar, field=None, what="scores", max_bytes=SMALL_FILE_BYTES)
    try:
        scores = json.loads(sidecar.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError):
        raise InputError(
            "the scores sidecar is not a readable JSON list; fix or delete it.",
            file=str(sidecar),
        ) from None
    if not isinstance(scores, list) or len(scores) != len(values):
        raise InputError(
            f"the scores sidecar must be a list of {len(values)} scores, one per label of "
            f"'{path.name}' in increasing label order; fix or delete it.",
            file=str(sidecar),
        )
    return masks, _scores_from(scores, len(values), file=sidecar, field="scores"), ids, labels.shape


_MAX_NPZ_BYTES = 4 << 30  # what a mask set's arrays may hold in memory: 4 GiB of declared array data


def _check_npz_members(path: Path) -> None:
    """Refuse a ``.npz`` whose members declare more than a mask set holds, from their headers alone.

    A zip member can expand a thousandfold (17 MB to 4 GB); each ``.npy`` member's header states its shape
    and type, read here before any data is.
    """
    total = 0
    try:
        with zipfile.ZipFile(path) as archive:
            for member in archive.infolist():
                if not member.filename.endswith(".npy"):
                    continue  # not an array numpy reads: nothing _read_npz takes from it
                with archive.open(member) as stream:
                    try:
                        version = npy.read_magic(stream)
                    except ValueError:
                        raise InputError(f"the archive's '{member.filename}' is not a .npy array.", file=str(path)) from None
                    header = {(1, 0): npy.read_array_header_1_0, (2, 0): npy.read_array_header_2_0}.get(version)
                    if header is None:  # 3.0 is for structured types' unicode field names: no mask set's
                        raise InputError(
                            f"the archive's '{member.filename}' is a .npy of format {version}, not a mask array.", file=str(path)
                        )
                    shape, _, dtype = header(stream)
                count = int(np.prod(shape, dtype=np.int64)) if shape else 1
                total += count * dtype.itemsize
                frame = int(np.prod(shape[-2:], dtype=np.int64)) if len(shape) >= 2 else 0
                if frame > MAX_IMAGE_PIXELS or total > _MAX_NPZ_BYTES:
                    raise InputError(
                        f"the archive's '{member.filename}' declares shape {tuple(shape)} of {dtype}: "
                        f"{'more pixels per mask than an input image may have' if frame > MAX_IMAGE_PIXELS else 'more than a mask set holds'} "
                        f"({MAX_IMAGE_PIXELS:,} pixels, {_MAX_NPZ_BYTES >> 30} GiB in all); nothing was read.",
                        file=str(path),
                    )
    except InputError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):
        return  # not a readable archive of .npy members: np.load below says so


def _read_npz(path: Path, default_score: float) -> tuple[np.ndarray, Any, np.ndarray, tuple[int, int]]:
    _check_npz_members(path)
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):
        raise InputError(
            "the file is not a readable .npz archive of plain arrays; re-save it with numpy.savez(path, masks=..., scores=...).",
            file=str(path),
        ) from None
    if "masks" not in arrays:
        raise InputError(
            f"the archive has no 'masks' array (it has {sorted(arrays)}); save the masks under the name 'masks'.",
            field="masks",
            file=str(path),
        )
    masks = arrays["masks"]
    if masks.ndim != 3:
        raise InputError(
            f"'masks' must be a 3-D (K, H, W) array, got shape {masks.shape}.",
            field="masks",
            file=str(path),
        )
    if masks.dtype != bool:
        numeric = np.issubdtype(masks.dtype, np.integer) or np.issubdtype(masks.dtype, np.floating)
        if not numeric or not np.isin(masks, (0, 1)).all():
            raise InputError(
                f"'masks' must be bool or hold only 0 and 1, got {masks.dtype}; save binary masks.",
                field="masks",
                file=str(path),
            )
        masks = masks.astype(bool)
    scores = arrays.get("scores", [default_score] * masks.shape[0])
    if "ids" in arrays:
        ids = _checked_ids(arrays["ids"], masks.shape[0], file=path, field="ids")
    else:
        ids = np.arange(1, masks.shape[0] + 1, dtype=np.int32)
    return masks, scores, ids, masks.shape[1:]


def read_masks(
    path: str | os.PathLike[str],
    *,
    image_shape: tuple[int, int] | None = None,
    default_score: float = 1.0,
    ignore_labels: tuple[int, ...] | None = None,
    labels_field: str = "ignore_labels",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a mask set from a COCO ``.json``, label ``.png`` or ``.npz`` file.

    Parameters
    ----------
    path : str or path-like
        The file; its suffix picks the format (see the module docstring).
    image_shape : (int, int), optional
        ``(H, W)`` of the image the masks belong to; when given, the masks
        must have this size, and an empty set is returned as ``(0, H, W)``.
    default_score : float, optional
        Score of masks whose file gives none, in [0, 1].
    ignore_labels : tuple of int, optional
        Label values of a PNG that are not masks (background, void). None:
        0 (the background), and an 8-bit image holding 255 beside other
        labels is refused, since 255 is then Pascal VOC's void as often as a
        mask (alone with 0 it is a binary mask's object).
    labels_field : str, optional
        The config field that gives ``ignore_labels``, named in that refusal.

    Returns
    -------
    masks : (K, H, W) ndarray of bool
        The masks in file order (label order for a PNG); K may be 0.
    scores : (K,) ndarray of float32
        Their scores.
    ids : (K,) ndarray of int32
        Their ids: COCO annotation ids, PNG labels, the ``.npz``'s ``ids``,
        else 1, 2, ... in file order.

    Raises
    ------
    InputError
        If the file is missing or unreadable, has an unknown suffix, is
        malformed (broken JSON or RLE, masks not 3-D or not binary), holds
        scores outside [0, 1] or NaN, has masks of another size than
        ``image_shape``, or holds no mask and no size when ``image_shape``
        is not given.
    """
    if image_shape is not None:
        if len(image_shape) != 2:
            raise ValueError(f"image_shape must be (H, W), got {image_shape!r}")
        image_shape = (
            check_int(image_shape[0], "image_shape[0]", minimum=1),
            check_int(image_shape[1], "image_shape[1]", minimum=1),
        )
    if not (isinstance(default_score, (int, float)) and 0 <= default_score <= 1):
        raise ValueError(f"default_score must be a number in [0, 1], got {default_score!r}")
    path = Path(path)
    check_readable_file(path, field=None, what="masks")
    suffix = path.suffix.lower()
    if suffix == ".json":
        mask_list, scores, ids, frame = _read_coco(path, default_score, image_shape)
        masks = np.stack(mask_list) if mask_list else None
    elif suffix == ".png":
        masks, scores, ids, frame = _read_png(path, default_score, None if ignore_labels is None else tuple(ignore_labels), labels_field)
    elif suffix == ".npz":
        masks, scores, ids, frame = _read_npz(path, default_score)
    else:
        raise InputError(
            f"unknown mask file type '{path.suffix}'; use one of {', '.join(_SUFFIXES)}.",
            file=str(path),
        )
    if frame is None:
        if image_shape is None:
            raise InputError(
                "the file holds no masks and no image size, so the size of the empty "
                "mask set is unknown; give the image size or add an 'images' entry "
                "with height and width.",
                file=str(path),
            )
        frame = image_shape
    _check_frame(tuple(frame), image_shape, file=path)
    if masks is None:
        masks = np.zeros((0, *frame), dtype=bool)
    return np.ascontiguousarray(masks), _scores_from(scores, masks.shape[0], file=path, field="scores"), ids


def _check_mask_set(masks: np.ndarray, scores: np.ndarray | None, ids: np.ndarray | None, *, min_id: int = 0) -> np.ndarray:
    """Check a mask set to write; return its ids (1, 2, ... when None)."""
    if not isinstance(masks, np.ndarray) or masks.ndim != 3 or masks.dtype != bool:
        raise ValueError(
            "masks must be a (K, H, W) bool array, got "
            f"{getattr(masks, 'dtype', type(masks).__name__)} of shape "
            f"{getattr(masks, 'shape', None)}"
        )
    if scores is not None:
        problem = _check_score_array(np.asarray(scores), masks.shape[0])
        if problem:
            raise ValueError(problem)
    if ids is None:
        return np.arange(1, masks.shape[0] + 1)
    ids = np.asarray(ids)
    if ids.shape != (masks.shape[0],) or ids.dtype.kind not in "iu" or (ids.size and ids.min() < min_id) or np.unique(ids).size != ids.size:
        raise ValueError(f"ids must be {masks.shape[0]} distinct integers >= {min_id}, got {ids!r}")
    return ids


def write_coco_rle(path: str | os.PathLike[str], masks: np.ndarray, scores: np.ndarray, ids: np.ndarray | None = None) -> Path:
    """Write a mask set as a COCO RLE JSON file.

    Parameters
    ----------
    path : str or path-like
        Target file; its directory must exist.
    masks : (K, H, W) ndarray of bool
        The masks; they may overlap.
    scores : (K,) array_like of float
        Their scores in [0, 1].
    ids : (K,) array_like of int, optional
        Their distinct ids, written as the annotations' ``id`` (default 1, 2, ...).

    Returns
    -------
    path : Path
        The file written.

    Notes
    -----
    The file is a COCO dict with one ``images`` entry holding the size (so
    an empty set keeps it) and one annotation per mask with compressed
    string counts and its score. Scores are stored as the decimal form of
    their float32 value, so :func:`read_masks` returns the same masks and
    scores bit for bit, with the same ids.
    """
    ids = _check_mask_set(masks, scores, ids)
    count, height, width = masks.shape
    # pycocotools encodes an (H, W, K) Fortran-ordered uint8 stack.
    encoded = coco_mask.encode(np.asfortranarray(masks.transpose(1, 2, 0).astype(np.uint8))) if count else []
    annotations = [
        {
            "id": int(mask_id),
            "image_id": 0,
            "segmentation": {"size": [height, width], "counts": rle["counts"].decode("ascii")},
            "score": float(np.float32(score)),
        }
        for mask_id, rle, score in zip(ids, encoded, np.asarray(scores))
    ]
    document = {
        "images": [{"id": 0, "height": height, "width": width}],
        "annotations": annotations,
    }
    path = Path(path)
    write_atomic(path, (json.dumps(document, separators=(",", ":")) + "\n").encode("utf-8"))
    return path


def write_label_png(
    path: str | os.PathLike[str], masks: np.ndarray, *, ids: np.ndarray | None = None, scores: np.ndarray | None = None
) -> Path:
    """Write a mask set as an instance-label PNG.

    Parameters
    ----------
    path : str or path-like
        Target ``.png`` file; its directory must exist.
    masks : (K, H, W) ndarray of bool
        The masks.
    ids : (K,) array_like of int, optional
        Their distinct ids in [1, 65535], the labels written (default 1, 2, ...;
        0 is the background).
    scores : (K,) array_like of float, optional
        If given, also written to the sidecar ``<stem>.scores.json`` (in
        increasing label order).

    Returns
    -------
    path : Path
        The PNG written.

    Notes
    -----
    The image is 8-bit when every id is at most 255, else 16-bit. A label
    image holds one label per pixel, so it cannot represent overlaps: where
    masks overlap the higher id wins, and a mask covered entirely by others
    (or empty) is lost. Disjoint non-empty masks read back exactly, with
    their ids.
    """
    ids = _check_mask_set(masks, scores, ids, min_id=1)
    if ids.size and ids.max() > 65535:
        raise ValueError(f"ids must be at most 65535 for a 16-bit PNG, got {int(ids.max())}")
    # 8 bits up to id 254: an 8-bit 255 reads as Pascal VOC's void as often as a mask (see _read_png)
    dtype = np.uint8 if not ids.size or ids.max() < 255 else np.uint16
    labels = ids.astype(dtype)[:, None, None]
    image = (masks * labels).max(axis=0, initial=0).astype(dtype)
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError("OpenCV failed to encode the label image as PNG")
    path = Path(path)
    if scores is not None:
        sidecar = [float(np.float32(s)) for s in np.asarray(scores)[np.argsort(ids)]]
        write_atomic(path.with_suffix(".scores.json"), json.dumps(sidecar).encode("utf-8"))
    write_atomic(path, encoded.tobytes())
    return path
