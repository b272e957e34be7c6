"""Datasets of stereo frames: folders of pairs, list files, and the Middlebury and KITTI layouts.

:func:`dataset_frames` finds the frames of a dataset path: a Middlebury
2014 scene folder (``im0.png``, ``im1.png``, ``calib.txt``, ``disp0.pfm``
or MiddEval3's ``disp0GT.pfm``, ``mask0nocc.png``) or a folder of them; a
KITTI 2015 folder (``image_2/*_10.png`` with ``image_3``, ``disp_occ_0``,
``disp_noc_0`` and ``calib_cam_to_cam``, or the same under ``training/``);
else a folder of pairs named by patterns, or a list file. Each frame
brings the calibration and ground truth its layout holds.

References
----------
.. [Sch14] D. Scharstein et al., "High-resolution stereo datasets with
   subpixel-accurate ground truth", GCPR 2014.
.. [Men15] M. Menze and A. Geiger, "Object scene flow for autonomous
   vehicles", CVPR 2015.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

from dagpipe.errors import InputError
from stages._files import SMALL_FILE_BYTES, check_readable_file

__all__ = ["DatasetFrame", "dataset_frames", "dataset_pairs"]

_MIDDLEBURY_TRUTH = ("disp0.pfm", "disp0GT.pfm")


@dataclass(frozen=True)
class DatasetFrame:
    """One frame of a dataset: its images, and the calibration and truth files its layout holds."""

    name: str
    left: Path
    right: Path
    calibration: Path | None = None
    truth_disparity: Path | None = None
    truth_nonocc: Path | None = None


def _existing(path: Path) -> Path | None:
    return path if path.is_file() else None


def _middlebury_scene(folder: Path) -> DatasetFrame:
    truth = next((folder / n for n in _MIDDLEBURY_TRUTH if (folder / n).is_file()), None)
    if not (folder / "im1.png").is_file():
        raise InputError("the Middlebury scene has im0.png but no im1.png", field="dataset", file=str(folder))
    return DatasetFrame(
        folder.name, folder / "im0.png", folder / "im1.png", _existing(folder / "calib.txt"), truth, _existing(folder / "mask0nocc.png")
    )


def _kitti_root(root: Path) -> Path | None:
    for candidate in (root, root / "training"):
        if (candidate / "image_2").is_dir() and (candidate / "image_3").is_dir():
            return candidate
    return None


def _kitti_frames(root: Path, frame_glob: str) -> list[DatasetFrame]:
    frames = []
    for left in root.glob(f"image_2/{frame_glob}_10.png"):
        name = left.name.removesuffix("_10.png")
        right = root / "image_3" / left.name
        if not right.is_file():
            raise InputError(f"KITTI frame '{name}' has image_2/{left.name} but no image_3/{left.name}", field="dataset", file=str(right))
        frames.append(
            DatasetFrame(
                name,
                left,
                right,
                _existing(root / "calib_cam_to_cam" / f"{name}.txt"),
                _existing(root / "disp_occ_0" / left.name),
                _existing(root / "disp_noc_0" / left.name),
            )
        )
    if not frames:
        raise InputError(f"the KITTI folder has no image_2/{frame_glob}_10.png images", field="dataset", file=str(root))
    return sorted(frames, key=lambda f: _natural_key(f.name))


def dataset_frames(
    dataset: str | os.PathLike[str],
    left_pattern: str,
    right_pattern: str,
    frame_glob: str = "*",
    *,
    layouts: bool = True,
    arriving: bool = False,
) -> list[DatasetFrame]:
    """The frames of a dataset path, in natural order of their names.

    With ``layouts`` (the patterns are the defaults) a Middlebury scene
    folder, a folder of Middlebury scene folders or a KITTI 2015 folder is
    recognised by its files; otherwise, or when it is none of them, the
    path is a folder of pairs or a list file (:func:`dataset_pairs`;
    ``arriving`` as there).
    """
    root = Path(dataset)
    if layouts and root.is_dir():
        if (root / "im0.png").is_file():
            return [_middlebury_scene(root)]
        scenes = sorted((p for p in root.glob(frame_glob) if (p / "im0.png").is_file()), key=lambda p: _natural_key(p.name))
        if scenes:
            return [_middlebury_scene(p) for p in scenes]
        kitti = _kitti_root(root)
        if kitti is not None:
            return _kitti_frames(kitti, frame_glob)
    pairs = dataset_pairs(root, left_pattern, right_pattern, frame_glob, arriving=arriving)
    return [DatasetFrame(name, left, right) for name, left, right in pairs]


def _is_number(text: str) -> bool:
    try:
        return math.isfinite(float(text))
    except ValueError:
        return False


def _natural_key(text: str) -> list[object]:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", text)]


def dataset_pairs(
    dataset: str | os.PathLike[str], left_pattern: str, right_pattern: str, frame_glob: str = "*", *, arriving: bool = False
) -> list[tuple[str, Path, Path]]:
    """The ``(frame name, left, right)`` image pairs of a dataset folder or list file.

    A folder: every left image matching ``left_pattern`` (a path relative to
    the folder with ``{frame}`` for the frame name, e.g. ``{frame}_left.png``
    or ``left/{frame}.png``), whose frame name matches ``frame_glob``, pairs
    with ``right_pattern`` formatted with the same name; frames come in
    natural order of their names. A list file: one ``LEFT RIGHT [NAME]`` per
    line (``#`` starts a comment; paths relative to the list file; the name
    defaults to the left file's stem).

    ``arriving``: the folder is being written (a live run): a frame with
    either image is listed (its other path may not exist yet: the run waits
    for it), and no frame at all is an empty list, not an error. Names that
    are all numbers (time stamps) are in numeric order.
    """
    root = Path(dataset)
    if not root.exists():
        raise InputError("the dataset does not exist; give a folder of image pairs or a list file", field="dataset", file=str(root))
    if root.is_file():
        return _listed_pairs(root)
    for name, pattern in (("left_pattern", left_pattern), ("right_pattern", right_pattern)):
        if pattern.count("{frame}") != 1:
            raise InputError(f"must contain '{{frame}}' once, got {pattern!r}", field=name)
    names: dict[str, None] = {}
    for pattern in (left_pattern, right_pattern) if arriving else (left_pattern,):
        head, tail = pattern.split("{frame}")
        matcher = re.compile(re.escape(head) + r"(?P<frame>.+?)" + re.escape(tail) + r"\Z")
        for path in root.glob(pattern.replace("{frame}", frame_glob)):
            match = matcher.match(path.relative_to(root).as_posix())
            if match is not None and path.is_file():
                names.setdefault(match.group("frame"))
    pairs = []
    for name in names:
        right = root / right_pattern.format(frame=name)
        if not right.is_file() and not arriving:
            raise InputError(
                f"frame '{name}' has a left image but no right image (right_pattern {right_pattern!r})",
                field="right_pattern",
                file=str(right),
            )
        pairs.append((name, root / left_pattern.format(frame=name), right))
    # time stamps (1305031102.2, 1305031102.175304) sort as numbers; other names naturally (frame2 before frame10)
    numeric = all(_is_number(name) for name, _, _ in pairs)
    pairs.sort(key=lambda pair: (float(pair[0]), pair[0]) if numeric else _natural_key(pair[0]))
    if arriving:  # a frame with one image yet is listed: whoever runs the frames waits for the other
        return pairs
    if not pairs:
        raise InputError(
            f"no left image matches {left_pattern.replace('{frame}', frame_glob)!r} in the dataset folder",
            field="left_pattern",
            file=str(root),
        )
    return pairs


def _listed_pairs(path: Path) -> list[tuple[str, Path, Path]]:
    check_readable_file(path, field="dataset", what="list", max_bytes=SMALL_FILE_BYTES)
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
