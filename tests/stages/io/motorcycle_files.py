"""The bundled Motorcycle pair written to files as a user would have them.

``write_motorcycle_files(folder)`` writes a Middlebury 2014 scene folder
(``im0.png``, ``im1.png``, ``calib.txt``, ``disp0.pfm``), the sample's
SAM-like masks as COCO RLE (``masks.json``), COCO polygons
(``masks_polygons.json``) and a palette PNG (``masks_palette.png``), and
its true objects (``truth.json``), so that tests can run the file path
and compare it with the sample path.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from stages.io._disparity_files import write_pfm
from stages.io._mask_files import write_coco_rle
from stages.samples._motorcycle import MOTORCYCLE_CALIBRATION, derive_motorcycle_masks, read_motorcycle


def calib_text(calib: dict[str, float], width: int, height: int, ndisp: float) -> str:
    fx, cx, cy = calib["fx"], calib["cx"], calib["cy"]
    return (
        f"cam0=[{fx!r} 0 {cx!r}; 0 {calib['fy']!r} {cy!r}; 0 0 1]\n"
        f"cam1=[{fx!r} 0 {cx + calib['doffs']!r}; 0 {calib['fy']!r} {cy!r}; 0 0 1]\n"
        f"doffs={calib['doffs']!r}\nbaseline={calib['baseline_mm']!r}\n"
        f"width={width}\nheight={height}\nndisp={ndisp:g}\nisint=0\n"
    )


def polygons(mask: np.ndarray) -> list[list[float]]:
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return [c.reshape(-1, 2).astype(float).ravel().tolist() for c in contours if len(c) >= 3]


def write_motorcycle_files(folder: Path) -> dict[str, Path]:
    folder.mkdir(parents=True, exist_ok=True)
    sample = read_motorcycle()
    left, right, disparity = sample["left"], sample["right"], sample["gt_disparity"]
    height, width = disparity.shape
    masks, scores, truth = derive_motorcycle_masks(disparity, left)
    ids = np.arange(1, len(masks) + 1)
    files = {
        name: folder / name
        for name in ("im0.png", "im1.png", "calib.txt", "disp0.pfm", "masks.json", "truth.json", "masks_polygons.json", "masks_palette.png")
    }
    cv2.imwrite(str(files["im0.png"]), cv2.cvtColor(left, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(files["im1.png"]), cv2.cvtColor(right, cv2.COLOR_RGB2BGR))
    files["calib.txt"].write_text(calib_text(MOTORCYCLE_CALIBRATION, width, height, np.ceil(np.nanmax(disparity))))
    write_pfm(files["disp0.pfm"], disparity)
    write_coco_rle(files["masks.json"], masks, scores, ids)
    write_coco_rle(files["truth.json"], truth, np.ones(len(truth), np.float32), ids)
    annotations = [{"id": int(i), "segmentation": polygons(m), "score": float(s)} for i, m, s in zip(ids, masks, scores)]
    files["masks_polygons.json"].write_text(json.dumps({"images": [{"height": height, "width": width}], "annotations": annotations}))
    labels = np.zeros((height, width), np.uint8)
    for i, m in zip(ids, masks):
        labels[m] = i
    palette = Image.fromarray(labels)  # mode L; putpalette makes it P
    palette.putpalette([v for k in range(256) for v in ((37 * k) % 256, (91 * k) % 256, (173 * k) % 256)])
    palette.save(files["masks_palette.png"])
    (folder / "masks_palette.scores.json").write_text(json.dumps([float(s) for s in scores]))
    return files
