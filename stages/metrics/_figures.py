"""Figures of one pipeline run, drawn into pixels at the size a report shows them.

Each ``*_figure`` function returns PNG bytes, drawn with OpenCV
(:mod:`stages.metrics._raster`) in milliseconds; point clouds are splatted with a
z-buffer, or rendered by Open3D's offscreen renderer on request. Branch
colours come from the branch id (``tab20``), so a branch has the same colour
in every figure and in every version. The interactive 3-D view is a plotly
figure. plotly and Open3D are imported here only, when a figure is drawn.
"""

from __future__ import annotations

import atexit
import gc
import json
import os
import sys
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Iterator, Mapping

import cv2
import numpy as np

from dagpipe.errors import InputError
from stages.metrics import _raster as raster
from stages.metrics._colours import branch_colours
from stages.types import BranchDepths, BranchGeometry, MaskSet, PointClouds


@dataclass(frozen=True)
class Names:
    """How the figures name and colour a branch: by its id, or by its track over a flight's frames.

    A tracked branch is called and coloured by its track (the same colour
    in every frame); one without a track keeps its id.
    """

    tracks: Mapping[int, int] = field(default_factory=dict)  # branch id -> track id

    def label(self, branch_id: Any) -> str:
        track = self.tracks.get(int(branch_id))
        return f"branch {int(branch_id)}" if track is None else f"track {track}"

    def colours(self, ids: np.ndarray) -> np.ndarray:
        return branch_colours(np.array([self.tracks.get(int(i), int(i)) for i in np.asarray(ids).reshape(-1)], dtype=np.int64))


BY_ID = Names()


def _shown_size(shape: tuple[int, int], width: int) -> tuple[int, int]:
    """(H, W) of an image of ``shape`` drawn ``width`` px wide (never enlarged)."""
    scale = min(1.0, width / shape[1])
    return max(1, round(shape[0] * scale)), max(1, round(shape[1] * scale))


_TITLE = 30  # px above an image for its title


def mask_overlay_figure(left: np.ndarray, masks: MaskSet, alpha: float, *, width: int, title: str = "", names: Names = BY_ID) -> bytes:
    """The left image with each mask blended in its branch colour and outlined (paper Fig. 4), ``width`` px wide."""
    from stages.io._images import resize_image, resize_masks  # lazy, for start-up: stages.io._images

    shape = _shown_size(left.shape[:2], width)
    image = resize_image(left, shape).astype(np.float32)
    shown = resize_masks(masks.masks, shape)
    colours = names.colours(masks.ids)
    kernel = np.ones((3, 3), np.uint8)
    for mask, colour in zip(shown, colours):
        rgb = 255.0 * colour
        image[mask] = (1 - alpha) * image[mask] + alpha * rgb
        image[mask & ~cv2.erode(mask.view(np.uint8), kernel).astype(bool)] = rgb
    canvas = raster.Canvas(shape[1], shape[0] + _TITLE)
    canvas.paste(np.clip(np.rint(image), 0, 255).astype(np.uint8), 0, _TITLE)
    covered = int(np.any(masks.masks, axis=0).sum()) if len(masks) else 0
    canvas.title(title or f"{len(masks)} masks, {covered} px")
    canvas.legend(
        [(raster.to_rgb(c), f"{names.label(i)}: {int(m.sum())} px") for i, m, c in zip(masks.ids, masks.masks, colours)],
        shape[1] - 8,
        _TITLE + 8,
    )
    return canvas.png()


def depth_map_figure(depth: np.ndarray, *, width: int, branches: BranchDepths | None = None, title: str = "depth") -> bytes:
    """The depth map in mm (turbo), invalid pixels grey, with a labelled colour bar.

    The colour range is the 2nd-98th percentile of the ``branches``' valid
    depths (of every valid pixel without them, or when they have none),
    widened by 5 %: sky and background far beyond the branches would
    otherwise take the whole scale and paint every branch one colour.
    Depths beyond the range take its end colours.
    """
    from stages.io._images import resize_image  # lazy, for start-up: stages.io._images

    finite = depth[np.isfinite(depth)]
    of_branches = np.concatenate(_valid_depths(branches)) if branches is not None and len(branches) else np.zeros(0)
    reference = of_branches if of_branches.size else finite
    low, high = (float(v) for v in np.percentile(reference, [2, 98])) if reference.size else (0.0, 1.0)
    margin = max(0.05 * (high - low), 1.0)  # 1 mm at least, so a flat depth still gets a readable bar
    low, high = low - margin, high + margin
    shape = _shown_size(depth.shape, width - 110)
    shown = resize_image(depth, shape, labels=True)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(-1, 1), cv2.COLORMAP_TURBO)[:, 0, ::-1].copy()  # BGR -> RGB
    level = np.clip((shown - low) / (high - low) * 255, 0, 255)
    image = lut[np.nan_to_num(level, nan=0).astype(np.uint8)]
    image[~np.isfinite(shown)] = 128
    canvas = raster.Canvas(shape[1] + 110, shape[0] + _TITLE)
    canvas.paste(image, 0, _TITLE)
    # the colour bar: the LUT as a vertical strip, high values at the top
    top, bottom, x = _TITLE + 30, _TITLE + shape[0] - 10, shape[1] + 10
    strip = lut[np.linspace(255, 0, max(bottom - top, 1)).astype(int)]
    canvas.paste(np.repeat(strip[:, None, :], 16, axis=1), x, top)
    bar = raster.Axes(canvas, (x, top, x + 16, bottom), (0.0, 1.0), (low, high))
    for value in raster.nice_ticks(low, high, 5):
        v = float(bar.py(value))
        canvas.line(x + 16, v, x + 20, v)
        canvas.text(raster.format_number(value), x + 22, v, scale=0.35, middle=True)
    canvas.text("depth Z (mm)", x, top - 18, scale=0.35)
    canvas.text("ends: and beyond", x, top - 6, scale=0.3)  # depths beyond the range take the end colours
    basis = "the branches' depths" if of_branches.size else "all depths"
    canvas.title(f"{title} ({finite.size / max(depth.size, 1):.0%} valid; colours span {basis}, 2nd-98th percentile)")
    return canvas.png()


def _valid_depths(branches: BranchDepths) -> list[np.ndarray]:
    return [d[m & np.isfinite(d)].astype(np.float64) for d, m in zip(branches.depths, branches.masks)]


def _same_depths(before: BranchDepths, after: BranchDepths) -> bool:
    return before is after or (
        len(before) == len(after)
        and all(a.shape == b.shape and np.array_equal(a, b, equal_nan=True) for a, b in zip(before.depths, after.depths))
    )


_PANEL = (300, 230)  # one small-multiple panel, px
_PAD = (52, 34, 12, 44)  # plot area inset in a panel: left, top, right, bottom


def _panel_box(k: int, columns: int) -> tuple[float, float, float, float]:
    px, py = (k % columns) * _PANEL[0], _TITLE + (k // columns) * _PANEL[1]
    return px + _PAD[0], py + _PAD[1], px + _PANEL[0] - _PAD[2], py + _PANEL[1] - _PAD[3]


def depth_histograms_figure(before: BranchDepths, after: BranchDepths, bins: int, title: str = "", names: Names = BY_ID) -> bytes:
    """Per-branch depth histograms before (grey) and after (branch colour) the depth stages (paper Fig. 5).

    Both histograms of a branch share one set of bins spanning both
    distributions and a log count axis, so the narrowing is visible on one
    axis. When the two inputs are the same (a version without depth
    optimisation) one histogram is drawn.
    """
    same = _same_depths(before, after)
    before_of = dict(zip((int(i) for i in before.ids), _valid_depths(before)))
    colours = names.colours(after.ids)
    count = max(1, len(after))
    columns = min(4, count)
    canvas = raster.Canvas(columns * _PANEL[0], _TITLE + -(-count // columns) * _PANEL[1])
    canvas.title(title or "per-branch depth")
    if not len(after):
        canvas.text("no branches", _PANEL[0] / 2, _TITLE + _PANEL[1] / 2, scale=0.5, align="centre")
    for k, z_after in enumerate(_valid_depths(after)):
        branch = int(after.ids[k])
        z_before = np.zeros(0) if same else before_of.get(branch, np.zeros(0))
        box = _panel_box(k, columns)
        both = np.concatenate([z_before, z_after])
        if both.size == 0:
            canvas.text(f"{names.label(branch)}: no valid depth", (box[0] + box[2]) / 2, (box[1] + box[3]) / 2, scale=0.42, align="centre")
            continue
        edges = np.histogram_bin_edges(both, bins=bins)
        counts = [np.histogram(z, bins=edges)[0] for z in (z_before, z_after)]
        axes = raster.Axes(
            canvas, box, (float(edges[0]), float(edges[-1])), (0.8, 1.5 * max(int(c.max(initial=0)) for c in counts)), log_y=True
        )
        legend = []
        if z_before.size:
            axes.bars(edges, counts[0], raster.GREY)
            legend.append((raster.GREY, f"before sd={z_before.std():.1f}"))
        if z_after.size:
            colour = raster.to_rgb(colours[k])
            axes.bars(edges, counts[1], colour, alpha=0.85)
            legend.append((colour, f"{'' if same else 'after '}sd={z_after.std():.1f}"))
        axes.frame(title=f"{names.label(branch)} (N={z_after.size})", x_label="Z (mm)")
        canvas.legend(legend, box[2] - 2, box[1] + 2)
    return canvas.png()


@contextmanager
def _native_stdout_silenced() -> Iterator[None]:
    """Discard what native code prints to stdout (Filament's start-up log).

    ``dagpipe run --json`` promises exactly one JSON object on stdout; Open3D's
    own errors still reach stderr.
    """
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.close(devnull)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


# Filament (Open3D's renderer) tolerates one renderer per process, released
# before the interpreter tears its modules down; starting one costs seconds,
# so it is kept between figures of the same size.
_RENDERER: dict[str, Any] = {}


def _release_renderer() -> None:
    renderer = _RENDERER.pop("renderer", None)
    _RENDERER.pop("size", None)
    del renderer

    gc.collect()


atexit.register(_release_renderer)


def _open3d_views(
    points: np.ndarray,
    colours: np.ndarray,
    eyes: list[np.ndarray],
    centre: np.ndarray,
    size: tuple[int, int],
    point_size: float,
    fov_deg: float,
) -> list[np.ndarray]:
    try:
        import open3d as o3d  # lazy, for start-up: open3d
    except ImportError as exc:
        raise InputError(
            f"'open3d' needs Open3D: pip install 'dagpipe[render3d]', or draw with 'points' ({exc})", field="cloud_renderer"
        ) from None

    with _native_stdout_silenced():
        if _RENDERER.get("size") != size:
            _release_renderer()
            o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
            _RENDERER["renderer"] = o3d.visualization.rendering.OffscreenRenderer(*size)
            _RENDERER["size"] = size
            # exact branch colours: no tone mapping or colour grading
            _RENDERER["renderer"].scene.view.set_post_processing(False)
        renderer = _RENDERER["renderer"]
        renderer.scene.clear_geometry()
        renderer.scene.set_background([1.0, 1.0, 1.0, 1.0])
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
        cloud.colors = o3d.utility.Vector3dVector(colours.astype(np.float64))
        material = o3d.visualization.rendering.MaterialRecord()
        material.shader = "defaultUnlit"
        material.point_size = float(point_size)
        renderer.scene.add_geometry("branches", cloud, material)
        images = []
        for eye in eyes:
            renderer.setup_camera(fov_deg, centre.astype(np.float64), eye.astype(np.float64), [0.0, -1.0, 0.0])
            images.append(np.asarray(renderer.render_to_image()).copy())
        renderer.scene.clear_geometry()
    return images


def _point_colours(clouds: PointClouds, names: Names = BY_ID) -> np.ndarray:
    """Each point's branch colour, (N, 3) in [0, 1]."""
    if not clouds.points.size:
        return np.zeros((0, 3))
    order = np.argsort(clouds.ids)
    slot = order[np.searchsorted(clouds.ids[order], clouds.branch)]
    return names.colours(clouds.ids)[slot]


def _nice_length(target: float) -> float:
    """The 1, 2 or 5 times a power of ten nearest below ``target`` (> 0)."""
    power = 10.0 ** np.floor(np.log10(target))
    return float(max(m * power for m in (1.0, 2.0, 5.0) if m * power <= target))


def _view_guides(
    canvas: raster.Canvas, view: tuple[int, int, int, int], eye: np.ndarray, centre: np.ndarray, up: np.ndarray, fov_deg: float
) -> None:
    """A scale bar (true at the depth of the view's centre) and the camera's X, Y, Z axes as this view sees them."""
    left, top, width, height = view
    forward = (centre - eye) / np.linalg.norm(centre - eye)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    upward = np.cross(right, forward)
    focal = 0.5 * height / np.tan(np.radians(fov_deg) / 2)
    mm_per_px = float(np.linalg.norm(centre - eye)) / focal
    length = _nice_length(0.2 * width * mm_per_px)
    x0, y = left + 12, top + height - 12
    x1 = x0 + length / mm_per_px
    canvas.line(x0, y, x1, y, thickness=2)
    for x in (x0, x1):
        canvas.line(x, y - 4, x, y + 4)
    canvas.text(f"{raster.format_number(length)} mm", (x0 + x1) / 2, y - 7, scale=0.38, align="centre")
    origin = np.array([left + width - 46.0, top + height - 44.0])
    for axis, name in zip(np.eye(3), "XYZ"):
        tip = origin + 28.0 * np.array([axis @ right, -(axis @ upward)])
        if np.linalg.norm(tip - origin) < 4:  # along the line of sight: a circle, crossed when it points into the view
            cv2.circle(canvas.image, (int(origin[0]), int(origin[1])), 4, raster.BLACK, 1, cv2.LINE_AA)
            if axis @ forward > 0:
                canvas.line(origin[0] - 3, origin[1] - 3, origin[0] + 3, origin[1] + 3)
                canvas.line(origin[0] - 3, origin[1] + 3, origin[0] + 3, origin[1] - 3)
            else:
                cv2.circle(canvas.image, (int(origin[0]), int(origin[1])), 1, raster.BLACK, -1)
            canvas.text(name, origin[0] + 6, origin[1] + 12, scale=0.35)
            continue
        canvas.line(*origin, *tip)
        canvas.text(name, *(tip + 7 * (tip - origin) / np.linalg.norm(tip - origin)), scale=0.35, align="centre", middle=True)


def cloud_views_figure(
    clouds: PointClouds,
    *,
    renderer: str,
    size: tuple[int, int],
    point_size: float,
    oblique_deg: float,
    fov_deg: float = 40.0,
    title: str = "",
    names: Names = BY_ID,
) -> bytes:
    """Per-branch point clouds coloured by branch, from the camera and from an oblique view (paper Fig. 6/7).

    Both views look at the median point; the distance frames the 1st-99th
    percentile extent of the cloud, so a few far outliers (sky pixels) do
    not shrink the branches to a dot, while scatter around them stays in
    view. The oblique eye is the camera's eye rotated by ``oblique_deg``
    about the vertical axis through the median point. ``renderer``
    ``points`` splats the points with a z-buffer here
    (:func:`stages.metrics._raster.render_points`); ``open3d`` renders them with
    Open3D's offscreen Filament renderer. Each view has a scale bar, true
    at the depth of the median point, and the camera's X, Y, Z axes as the
    view sees them.
    """
    points = clouds.points.astype(np.float64)
    colours = _point_colours(clouds, names)
    width, height = size
    canvas = raster.Canvas(2 * width + 10, height + _TITLE + 22)
    canvas.title(title or f"{points.shape[0]} points")
    views = ("camera view", f"rotated {oblique_deg:g} degrees")
    if points.shape[0]:
        centre = np.median(points, axis=0)
        low, high = np.percentile(points, [1, 99], axis=0)
        radius = max(0.5 * float(np.linalg.norm(high - low)), 1.0)
        distance = radius / np.tan(np.radians(fov_deg) / 2) * 1.1
        theta = np.radians(oblique_deg)
        towards = np.array([0.0, 0.0, -1.0])  # from the centre back to the camera
        rotated = np.array([np.sin(theta), 0.0, -np.cos(theta)])
        eyes = [centre + distance * towards, centre + distance * rotated]
        up = np.array([0.0, -1.0, 0.0])
        if renderer == "open3d":
            images = _open3d_views(points, colours, eyes, centre, size, point_size, fov_deg)
        else:
            # more points than a quarter of the view's pixels cover nothing more: a seeded subset draws the same picture
            shown = np.random.default_rng(0).permutation(points.shape[0])[: width * height // 4]
            images = [
                raster.render_points(
                    points[shown], colours[shown], eye=e, centre=centre, up=up, fov_deg=fov_deg, size=size, point_size=point_size
                )
                for e in eyes
            ]
        for k, (image, eye) in enumerate(zip(images, eyes)):
            left = k * (width + 10)
            canvas.paste(image[:height, :width], left, _TITLE + 22)
            canvas.rect(left, _TITLE + 22, left + width - 1, _TITLE + 21 + height, raster.GREY, fill=False)
            _view_guides(canvas, (left, _TITLE + 22, width, height), eye, centre, up, fov_deg)
    for k, name in enumerate(views):
        canvas.text(name, k * (width + 10) + width / 2, _TITLE + 16, scale=0.42, align="centre")
        if not points.shape[0]:
            canvas.text("no points", k * (width + 10) + width / 2, _TITLE + 22 + height / 2, scale=0.5, align="centre")
    counts = {int(b): int(n) for b, n in zip(*np.unique(clouds.branch, return_counts=True))}
    canvas.legend(
        [(raster.to_rgb(c), f"{names.label(i)}: {counts.get(int(i), 0)} points") for i, c in zip(clouds.ids, names.colours(clouds.ids))],
        8,
        _TITLE + 30,
        align="left",
    )
    return canvas.png()


def cloud_view_3d(clouds: PointClouds, geometry: BranchGeometry | None, *, max_points: int, title: str = "", names: Names = BY_ID) -> str:
    """An interactive plotly figure (its JSON) of the per-branch clouds and their fitted axes.

    Rotate, zoom, toggle branches: each branch is one legend entry
    (clicking it hides the branch and its axis); at most ``max_points``
    points per branch, a seeded random subset, keep the page light.
    Coordinates are the camera's (mm), shown with Y down as the image is.
    The figure is written as plotly.js reads it, without importing plotly.
    """

    def hex_colour(rgb: np.ndarray) -> str:
        return "#" + "".join(f"{int(round(255 * c)):02x}" for c in rgb)

    def rounded(values: np.ndarray) -> list[float]:
        return np.round(values.astype(np.float64), 1).tolist()

    traces: list[dict[str, object]] = []
    rng = np.random.default_rng(0)
    for branch_id, colour in zip(clouds.ids, names.colours(clouds.ids)):
        points = clouds.points[clouds.branch == branch_id]
        if points.shape[0] > max_points:
            points = points[np.sort(rng.choice(points.shape[0], max_points, replace=False))]
        group, name = f"branch{int(branch_id)}", names.label(branch_id)
        traces.append(
            {
                "type": "scatter3d",
                "mode": "markers",
                "name": name,
                "legendgroup": group,
                "x": rounded(points[:, 0]),
                "y": rounded(points[:, 2]),
                "z": rounded(-points[:, 1]),
                "marker": {"size": 1.5, "color": hex_colour(colour)},
            }
        )
        record = geometry.record(int(branch_id)) if geometry is not None else None
        if record and record.axis_endpoints_mm:
            (x0, y0, z0), (x1, y1, z1) = record.axis_endpoints_mm
            diameter = record.diameter_mm
            label = f"{name} axis" + (f", Ø {diameter:.0f} mm" if diameter else "")
            traces.append(
                {
                    "type": "scatter3d",
                    "mode": "lines",
                    "name": label,
                    "legendgroup": group,
                    "showlegend": False,
                    "x": [x0, x1],
                    "y": [z0, z1],
                    "z": [-y0, -y1],
                    "line": {"color": "black", "width": 5},
                    "hovertext": label,
                    "hoverinfo": "text",
                }
            )
    layout = {
        "title": {"text": title or "per-branch point clouds and fitted axes (drag to rotate, scroll to zoom, click a branch to toggle)"},
        "scene": {
            "aspectmode": "data",
            "xaxis": {"title": {"text": "X (mm)"}},
            "yaxis": {"title": {"text": "Z (mm)"}},
            "zaxis": {"title": {"text": "-Y (mm)"}},
        },
        "margin": {"l": 0, "r": 0, "t": 40, "b": 0},
        "height": 640,
        "legend": {"itemsizing": "constant"},
    }
    return json.dumps({"data": traces, "layout": layout}, separators=(",", ":"))
