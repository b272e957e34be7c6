"""Figures drawn straight into pixels: a canvas, plot axes and a point-cloud renderer.

The figures of a run are diagnostics a report shows at page width; drawing
them with OpenCV into an image of that size costs milliseconds where
matplotlib's layout engine costs seconds per figure, and the PNGs are
deterministic. Images are RGB ``uint8``; coordinates are pixels, x right
and y down.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["Axes", "Canvas", "nice_ticks", "render_points", "to_rgb"]

_FONT = cv2.FONT_HERSHEY_SIMPLEX
Colour = tuple[int, int, int]
BLACK: Colour = (0, 0, 0)
GREY: Colour = (150, 150, 150)


def to_rgb(colour: np.ndarray | tuple[float, ...]) -> Colour:
    """A colour with components in [0, 1] as 8-bit RGB."""
    return tuple(int(round(255 * float(c))) for c in colour[:3])  # type: ignore[return-value]


def format_number(value: float) -> str:
    """A tick label: at most 4 significant digits, no trailing zeros."""
    if value == 0:
        return "0"
    if abs(value) >= 1e5 or abs(value) < 1e-3:
        return f"{value:.0e}".replace("e+0", "e").replace("e-0", "e-")
    return f"{value:.4g}"


def nice_ticks(low: float, high: float, count: int = 4) -> list[float]:
    """About ``count`` round tick values (1, 2 or 5 times a power of ten apart) within ``[low, high]``."""
    if not math.isfinite(low) or not math.isfinite(high) or high <= low:
        return [low] if math.isfinite(low) else []
    raw = (high - low) / max(count, 1)
    power = 10.0 ** math.floor(math.log10(raw))
    step = next(m * power for m in (1, 2, 5, 10) if m * power >= raw)
    first = math.ceil(low / step) * step
    return [first + i * step for i in range(int((high - first) / step + 1e-9) + 1)]


class Canvas:
    """A white RGB image to draw text, boxes and lines on; ``png()`` encodes it."""

    def __init__(self, width: int, height: int) -> None:
        self.image = np.full((int(height), int(width), 3), 255, dtype=np.uint8)

    @property
    def size(self) -> tuple[int, int]:
        return self.image.shape[1], self.image.shape[0]

    def text(
        self,
        text: str,
        x: float,
        y: float,
        *,
        scale: float = 0.45,
        colour: Colour = BLACK,
        align: str = "left",
        middle: bool = False,
        bold: bool = False,
    ) -> int:
        """Draw ``text`` with its baseline at ``y`` (its middle with ``middle``); returns its width."""
        thickness = 2 if bold else 1
        (width, height), _ = cv2.getTextSize(text, _FONT, scale, thickness)
        left = x - width if align == "right" else x - width / 2 if align == "centre" else x
        base = y + height / 2 if middle else y
        cv2.putText(self.image, text, (int(round(left)), int(round(base))), _FONT, scale, colour, thickness, cv2.LINE_AA)
        return width

    def rect(self, x0: float, y0: float, x1: float, y1: float, colour: Colour, *, fill: bool = True, alpha: float = 1.0) -> None:
        a, b = (int(round(min(x0, x1))), int(round(min(y0, y1)))), (int(round(max(x0, x1))), int(round(max(y0, y1))))
        if alpha >= 1.0 or not fill:
            cv2.rectangle(self.image, a, b, colour, -1 if fill else 1)
            return
        region = self.image[max(a[1], 0) : b[1] + 1, max(a[0], 0) : b[0] + 1]
        region[...] = np.rint((1 - alpha) * region + alpha * np.asarray(colour, np.float32)).astype(np.uint8)

    def line(self, x0: float, y0: float, x1: float, y1: float, colour: Colour = BLACK, thickness: int = 1) -> None:
        cv2.line(self.image, (int(round(x0)), int(round(y0))), (int(round(x1)), int(round(y1))), colour, thickness, cv2.LINE_AA)

    def paste(self, image: np.ndarray, x: int, y: int) -> None:
        h, w = image.shape[:2]
        self.image[y : y + h, x : x + w] = image

    def title(self, text: str) -> None:
        self.text(text, self.size[0] / 2, 20, scale=0.55, align="centre", bold=True)

    def legend(self, items: list[tuple[Colour, str]], x: float, y: float, *, align: str = "right") -> None:
        """Colour swatches with labels in a white box whose top corner is at (x, y) (right corner with ``align``)."""
        if not items:
            return
        widths = [cv2.getTextSize(label, _FONT, 0.4, 1)[0][0] for _, label in items]
        width, height = max(widths) + 28, 16 * len(items) + 8
        left = x - width if align == "right" else x
        self.rect(left, y, left + width, y + height, (255, 255, 255), alpha=0.85)
        self.rect(left, y, left + width, y + height, GREY, fill=False)
        for k, (colour, label) in enumerate(items):
            top = y + 6 + 16 * k
            self.rect(left + 6, top, left + 16, top + 10, colour)
            self.text(label, left + 22, top + 9, scale=0.4)

    def png(self) -> bytes:
        # level 2: a photograph-like figure compresses hardly better at 6, in a quarter of the time
        ok, encoded = cv2.imencode(".png", cv2.cvtColor(self.image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 2])
        if not ok:
            raise RuntimeError("OpenCV failed to encode a figure as PNG")
        return encoded.tobytes()


@dataclass
class Axes:
    """A plot area of a canvas mapping data ``x`` and ``y`` ranges onto the pixel box ``(x0, y0, x1, y1)``.

    ``log_y`` plots y on a log10 scale (values must be positive). Drawing
    the frame, ticks and labels is :meth:`frame`.
    """

    canvas: Canvas
    box: tuple[float, float, float, float]
    x: tuple[float, float]
    y: tuple[float, float]
    log_y: bool = False

    def _y(self, value: np.ndarray | float) -> np.ndarray | float:
        return np.log10(value) if self.log_y else value

    def px(self, value: np.ndarray | float) -> np.ndarray | float:
        x0, _, x1, _ = self.box
        low, high = self.x
        return x0 + (np.asarray(value, np.float64) - low) / max(high - low, 1e-12) * (x1 - x0)

    def py(self, value: np.ndarray | float) -> np.ndarray | float:
        _, y0, _, y1 = self.box
        low, high = (self._y(v) for v in self.y)
        return y1 - (self._y(np.asarray(value, np.float64)) - low) / max(high - low, 1e-12) * (y1 - y0)

    def frame(self, *, title: str = "", x_label: str = "", y_label: str = "", x_ticks: list[tuple[float, str]] | None = None) -> None:
        canvas, (x0, y0, x1, y1) = self.canvas, self.box
        canvas.rect(x0, y0, x1, y1, BLACK, fill=False)
        ticks = x_ticks if x_ticks is not None else [(t, format_number(t)) for t in nice_ticks(*self.x)]
        for value, label in ticks:
            u = float(self.px(value))
            canvas.line(u, y1, u, y1 + 4)
            canvas.text(label, u, y1 + 16, scale=0.35, align="centre")
        if self.log_y:
            low, high = (math.floor(math.log10(v)) for v in self.y)
            values = [10.0**e for e in range(int(low), int(high) + 1) if self.y[0] <= 10.0**e <= self.y[1]]
        else:
            values = nice_ticks(*self.y)
        for value in values:
            v = float(self.py(value))
            canvas.line(x0 - 4, v, x0, v)
            canvas.text(format_number(value), x0 - 6, v, scale=0.35, align="right", middle=True)
        if title:
            canvas.text(title, (x0 + x1) / 2, y0 - 6, scale=0.42, align="centre")
        if x_label:
            canvas.text(x_label, (x0 + x1) / 2, y1 + 32, scale=0.38, align="centre")
        if y_label:
            canvas.text(y_label, x0, y0 - 6 if not title else y0 - 22, scale=0.38)

    def bars(self, edges: np.ndarray, heights: np.ndarray, colour: Colour, *, alpha: float = 1.0) -> None:
        """Filled bars ``[edges[i], edges[i + 1]] x [bottom, heights[i]]`` (empty bins are left out)."""
        bottom = self.y[0]
        for left, right, height in zip(edges[:-1], edges[1:], heights):
            if height > 0:
                self.canvas.rect(self.px(left), self.py(max(height, bottom)), self.px(right), self.py(bottom), colour, alpha=alpha)  # type: ignore[arg-type]  # px and py map a scalar to a scalar


def render_points(
    points: np.ndarray,
    colours: np.ndarray,
    *,
    eye: np.ndarray,
    centre: np.ndarray,
    up: np.ndarray,
    fov_deg: float,
    size: tuple[int, int],
    point_size: float,
) -> np.ndarray:
    """An unlit perspective rendering of coloured points: each a ``point_size`` square, the nearest one visible.

    The camera at ``eye`` looks at ``centre`` with ``up`` pointing up the
    image and a vertical field of view of ``fov_deg``; ``colours`` are RGB
    in [0, 1]. Every point is splatted onto the pixels of its square and,
    per pixel, the point nearest the camera wins (a z-buffer, by sorting).
    Returns a white (H, W, 3) uint8 image with ``size = (W, H)``.
    """
    width, height = size
    image = np.full((height, width, 3), 255, dtype=np.uint8)
    if not len(points):
        return image
    forward = centre - eye
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, up)
    right = right / np.linalg.norm(right)
    upward = np.cross(right, forward)
    rel = points.astype(np.float64) - eye
    z = rel @ forward
    ahead = z > 1e-6
    focal = 0.5 * height / math.tan(math.radians(fov_deg) / 2)
    u = np.floor(0.5 * width + focal * (rel[ahead] @ right) / z[ahead]).astype(np.int64)
    v = np.floor(0.5 * height - focal * (rel[ahead] @ upward) / z[ahead]).astype(np.int64)
    z, rgb = z[ahead], np.rint(255 * colours[ahead]).astype(np.uint8)
    side = max(1, int(round(point_size)))
    dy, dx = np.divmod(np.arange(side * side), side)
    us = (u[None, :] + (dx - side // 2)[:, None]).ravel()
    vs = (v[None, :] + (dy - side // 2)[:, None]).ravel()
    inside = (us >= 0) & (us < width) & (vs >= 0) & (vs < height)
    # one sort by (pixel, rank of depth): the first entry of each pixel is its nearest point
    rank = np.empty(z.size, dtype=np.int64)
    rank[np.argsort(z, kind="stable")] = np.arange(z.size)
    owner = np.tile(np.arange(z.size), side * side)[inside]
    pixel = (vs * width + us)[inside]
    order = np.argsort(pixel * z.size + rank[owner], kind="stable")
    first = np.r_[True, pixel[order][1:] != pixel[order][:-1]]
    nearest = order[first]
    image.reshape(-1, 3)[pixel[nearest]] = rgb[owner[nearest]]
    return image
