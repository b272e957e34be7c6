"""The fragment removal of V4 of the paper: connected components much smaller than the largest go."""

from __future__ import annotations

import cv2
import numpy as np

from stages._validate import check_mask, check_real
from stages.masks._crops import mask_bbox

__all__ = ["component_clean"]


def component_clean(mask: np.ndarray, *, min_fraction: float = 0.01, connectivity: int = 8) -> np.ndarray:
    r"""Drop connected components much smaller than the largest (V4 stage 3).

    Parameters
    ----------
    mask : (H, W) ndarray of bool
        Mask after colour validation.
    min_fraction : float, optional
        Fraction of the largest component's area a component must reach to be
        kept, in [0, 1] (paper: 0.01).
    connectivity : {4, 8}, optional
        Pixel connectivity of the components.

    Returns
    -------
    clean : (H, W) ndarray of bool
        A subset of `mask`.

    Notes
    -----
    .. math::

        M_k^{\text{clean}} = \bigcup_{\{j : |R_j| \ge f \max_j |R_j|\}} R_j

    with :math:`f` = `min_fraction` and :math:`R_j` the connected regions.
    """
    check_mask(mask)
    min_fraction = check_real(min_fraction, "min_fraction", low=0.0, high=1.0)
    if connectivity not in (4, 8):
        raise ValueError(f"connectivity must be 4 or 8, got {connectivity!r}")
    box = mask_bbox(mask)
    if box is None:
        return mask.copy()
    crop = mask[box]
    _, labels, stats, _ = cv2.connectedComponentsWithStats(crop.view(np.uint8), connectivity=int(connectivity))
    areas = stats[1:, cv2.CC_STAT_AREA]
    clean = mask.copy()
    # Dropped components are small: clear each within its own bounding box.
    for label in np.flatnonzero(areas < min_fraction * areas.max()) + 1:
        x, y, w, h = stats[label, :4]
        rows = slice(box[0].start + y, box[0].start + y + h)
        cols = slice(box[1].start + x, box[1].start + x + w)
        clean[rows, cols] &= labels[y : y + h, x : x + w] != label
    return clean
