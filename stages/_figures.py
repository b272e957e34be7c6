"""Figures of one pipeline run, drawn with matplotlib and Open3D.

Each ``*_figure`` function returns a matplotlib figure
(:meth:`dagpipe.Figures.from_matplotlib` encodes them). Branch colours come from the branch id (``tab20``), so a
branch has the same colour in every figure and in every version. matplotlib
and Open3D are imported here only, when a figure is drawn.
"""

from __future__ import annotations

import atexit
import os
import sys
from contextlib import contextmanager
from typing import Iterator

import numpy as np

from .types import BranchDepths, BranchGeometry, MaskSet, PointClouds


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only: never a window, also without a display
    import matplotlib.pyplot as plt

    return plt


def branch_colours(ids: np.ndarray) -> np.ndarray:
    """RGB colours in [0, 1], one per branch id, stable across figures and versions."""
    from matplotlib import colormaps

    table = np.asarray(colormaps["tab20"].colors)
    # the saturated half of tab20 first; no greys, which mean "before" and "invalid"
    order = np.array([i for i in (*range(0, 20, 2), *range(1, 20, 2)) if i not in (14, 15)])
    return table[order[np.asarray(ids, dtype=np.int64) % order.size]]


def mask_overlay_figure(left: np.ndarray, masks: MaskSet, alpha: float, title: str = ""):
    """The left image with each mask blended in its branch colour and outlined (paper Fig. 4)."""
    import cv2

    plt = _pyplot()
    colours = branch_colours(masks.ids)
    image = left.astype(np.float32) / 255.0
    outline = np.zeros(left.shape[:2], dtype=bool)
    for mask, colour in zip(masks.masks, colours):
        image[mask] = (1 - alpha) * image[mask] + alpha * colour
        edge = mask.astype(np.uint8) - cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8))
        image[edge.astype(bool)] = colour
        outline |= edge.astype(bool)
    height, width = left.shape[:2]
    figure, axes = plt.subplots(figsize=(10, 10 * height / width + 0.6))
    axes.imshow(np.clip(image, 0, 1), interpolation="antialiased")
    axes.set_axis_off()
    for branch_id, mask, colour in zip(masks.ids, masks.masks, colours):
        axes.plot([], [], "s", color=colour, label=f"branch {int(branch_id)}: {int(mask.sum())} px")
    if len(masks):
        axes.legend(loc="upper right", fontsize=7, framealpha=0.8)
    axes.set_title(title or f"{len(masks)} masks, {int(np.any(masks.masks, axis=0).sum()) if len(masks) else 0} px")
    figure.tight_layout()
    return figure


def depth_map_figure(depth: np.ndarray, title: str = "depth"):
    """The depth map in mm (2nd–98th percentile colour range), invalid pixels grey."""
    plt = _pyplot()
    finite = depth[np.isfinite(depth)]
    low, high = (np.percentile(finite, [2, 98]) if finite.size else (0.0, 1.0))
    height, width = depth.shape
    figure, axes = plt.subplots(figsize=(10, 10 * height / width + 0.6))
    cmap = plt.get_cmap("turbo").with_extremes(bad="0.5")
    shown = axes.imshow(np.ma.masked_invalid(depth), cmap=cmap, vmin=low, vmax=max(high, low + 1e-6))
    figure.colorbar(shown, ax=axes, label="Z (mm)", fraction=0.03, pad=0.01)
    axes.set_axis_off()
    axes.set_title(f"{title} ({finite.size / depth.size:.0%} valid)")
    figure.tight_layout()
    return figure


def _valid_depths(branches: BranchDepths) -> list[np.ndarray]:
    return [d[m & np.isfinite(d)].astype(np.float64) for d, m in zip(branches.depths, branches.masks)]


def _panels(count: int, columns: int = 4, size: tuple[float, float] = (3.2, 2.4)):
    plt = _pyplot()
    columns = max(1, min(columns, count))
    rows = max(1, -(-count // columns))
    figure, axes = plt.subplots(rows, columns, figsize=(size[0] * columns, size[1] * rows), squeeze=False)
    for extra in axes.flat[count:]:
        extra.set_axis_off()
    return figure, axes.flat


def depth_histograms_figure(before: BranchDepths, after: BranchDepths, bins: int, title: str = ""):
    """Per-branch depth histograms before (grey) and after (branch colour) the depth stages (paper Fig. 5).

    Both histograms of a branch share one set of bins spanning both
    distributions, so the narrowing is visible on one axis. When the two
    inputs are the same (a version without depth optimisation) one
    histogram is drawn.
    """
    same = before is after or all(
        a.shape == b.shape and np.array_equal(a, b, equal_nan=True) for a, b in zip(before.depths, after.depths)
    )
    before_of = dict(zip((int(i) for i in before.ids), _valid_depths(before)))
    colours = branch_colours(after.ids)
    figure, panels = _panels(max(1, len(after)))
    for k, (axes, z_after) in enumerate(zip(panels, _valid_depths(after))):
        z_before = before_of.get(int(after.ids[k]), np.zeros(0))
        both = np.concatenate([z_before, z_after])
        if both.size == 0:
            axes.set_title(f"branch {int(after.ids[k])}: no valid depth", fontsize=9)
            continue
        edges = np.histogram_bin_edges(both, bins=bins)
        if not same and z_before.size:
            axes.hist(z_before, bins=edges, histtype="stepfilled", color="0.6", label=f"before σ={z_before.std():.1f}")
        if z_after.size:
            label = f"σ={z_after.std():.1f}" if same else f"after σ={z_after.std():.1f}"
            axes.hist(z_after, bins=edges, histtype="stepfilled", color=colours[k], alpha=0.85, label=label)
        axes.set_yscale("log")
        axes.set_title(f"branch {int(after.ids[k])} (N={z_after.size})", fontsize=9)
        axes.set_xlabel("Z (mm)", fontsize=8)
        axes.tick_params(labelsize=7)
        axes.legend(fontsize=7)
    figure.suptitle(title or "per-branch depth")
    figure.tight_layout()
    return figure


def depth_boxplot_figure(branches: BranchDepths, title: str = ""):
    """Per-branch depth box plots (quartiles, Tukey whiskers; outliers as dots) (paper Fig. 8, one version)."""
    plt = _pyplot()
    depths = _valid_depths(branches)
    figure, axes = plt.subplots(figsize=(1.0 + 0.8 * max(1, len(depths)), 4))
    keep = [k for k, z in enumerate(depths) if z.size]
    if keep:
        parts = axes.boxplot(
            [depths[k] for k in keep],
            tick_labels=[str(int(branches.ids[k])) for k in keep],
            patch_artist=True,
            flierprops={"markersize": 1.5, "alpha": 0.4},
        )
        for patch, colour in zip(parts["boxes"], branch_colours(branches.ids[keep])):
            patch.set_facecolor(colour)
    axes.set_xlabel("branch")
    axes.set_ylabel("Z (mm)")
    axes.set_title(title or "per-branch depth")
    figure.tight_layout()
    return figure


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
_RENDERER: dict[str, object] = {}


def _release_renderer() -> None:
    renderer = _RENDERER.pop("renderer", None)
    _RENDERER.pop("size", None)
    del renderer
    import gc

    gc.collect()


atexit.register(_release_renderer)


def _open3d_views(points: np.ndarray, colours: np.ndarray, eyes: list[np.ndarray], centre: np.ndarray,
                  size: tuple[int, int], point_size: float, fov_deg: float) -> list[np.ndarray]:
    import open3d as o3d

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


def _matplotlib_views(points: np.ndarray, colours: np.ndarray, eyes: list[np.ndarray], centre: np.ndarray,
                      size: tuple[int, int], point_size: float) -> list[np.ndarray]:
    plt = _pyplot()
    step = max(1, points.shape[0] // 30000)  # a scatter of more points adds nothing visible
    images = []
    for eye in eyes:
        direction = centre - eye
        figure = plt.figure(figsize=(size[0] / 100, size[1] / 100), dpi=100)
        axes = figure.add_subplot(projection="3d")
        # matplotlib's z is up: plot (X, Z, -Y) so the camera's down axis points down
        axes.scatter(points[::step, 0], points[::step, 2], -points[::step, 1], c=colours[::step], s=point_size, depthshade=False)
        axes.view_init(elev=0, azim=float(np.degrees(np.arctan2(-direction[2], -direction[0]))))
        axes.set_axis_off()
        figure.canvas.draw()
        images.append(np.asarray(figure.canvas.buffer_rgba())[..., :3].copy())
        plt.close(figure)
    return images


def cloud_views_figure(clouds: PointClouds, *, renderer: str, size: tuple[int, int], point_size: float,
                       oblique_deg: float, fov_deg: float = 40.0, title: str = ""):
    """Per-branch point clouds coloured by branch, from the camera and from an oblique view (paper Fig. 6/7).

    Both views look at the median point; the distance frames the 1st–99th
    percentile extent of the cloud, so a few far outliers (sky pixels) do
    not shrink the branches to a dot, while scatter around them stays in
    view. The oblique eye is the camera's eye rotated by ``oblique_deg``
    about the vertical axis through the median point.
    """
    plt = _pyplot()
    points = clouds.points.astype(np.float64)
    index = {int(i): k for k, i in enumerate(clouds.ids)}
    colours = branch_colours(clouds.ids)[[index[int(b)] for b in clouds.branch]] if points.size else np.zeros((0, 3))
    figure, axes = plt.subplots(1, 2, figsize=(12, 12 * size[1] / size[0] / 2 + 0.7))
    if points.shape[0]:
        centre = np.median(points, axis=0)
        low, high = np.percentile(points, [1, 99], axis=0)
        radius = max(0.5 * float(np.linalg.norm(high - low)), 1.0)
        distance = radius / np.tan(np.radians(fov_deg) / 2) * 1.1
        theta = np.radians(oblique_deg)
        towards = np.array([0.0, 0.0, -1.0])  # from the centre back to the camera
        rotated = np.array([np.sin(theta), 0.0, -np.cos(theta)])
        eyes = [centre + distance * towards, centre + distance * rotated]
        if renderer == "open3d":
            images = _open3d_views(points, colours, eyes, centre, size, point_size, fov_deg)
        else:
            images = _matplotlib_views(points, colours, eyes, centre, size, point_size)
        for ax, image, name in zip(axes, images, ("camera view", f"rotated {oblique_deg:g}°")):
            ax.imshow(image)
            ax.set_title(name, fontsize=10)
    for ax in axes:
        ax.set_axis_off()
    for branch_id, colour in zip(clouds.ids, branch_colours(clouds.ids)):
        count = int((clouds.branch == branch_id).sum())
        axes[0].plot([], [], "s", color=colour, label=f"branch {int(branch_id)}: {count} points")
    if len(clouds.ids):
        axes[0].legend(loc="lower left", fontsize=7, framealpha=0.8)
    figure.suptitle(title or f"{points.shape[0]} points")
    figure.tight_layout()
    return figure


def cloud_view_3d(clouds: PointClouds, geometry: BranchGeometry | None, *, max_points: int, title: str = ""):
    """An interactive plotly figure of the per-branch clouds and their fitted axes (rotate, zoom, toggle branches).

    Each branch is one legend entry (clicking it hides the branch and its
    axis); at most ``max_points`` points per branch, a seeded random subset,
    keep the page light. Coordinates are the camera's (mm), shown with Y
    down as the image is.
    """
    import plotly.graph_objects as go

    def hex_colour(rgb: np.ndarray) -> str:
        return "#" + "".join(f"{int(round(255 * c)):02x}" for c in rgb)

    figure = go.Figure()
    rng = np.random.default_rng(0)
    for branch_id, colour in zip(clouds.ids, branch_colours(clouds.ids)):
        points = clouds.points[clouds.branch == branch_id]
        if points.shape[0] > max_points:
            points = points[np.sort(rng.choice(points.shape[0], max_points, replace=False))]
        group, name = f"branch{int(branch_id)}", f"branch {int(branch_id)}"
        figure.add_trace(go.Scatter3d(
            x=np.round(points[:, 0], 1), y=np.round(points[:, 2], 1), z=np.round(-points[:, 1], 1), mode="markers",
            marker={"size": 1.5, "color": hex_colour(colour)}, name=name, legendgroup=group,
        ))
        record = geometry.record(int(branch_id)) if geometry is not None else None
        if record and record.get("axis_endpoints_mm"):
            (x0, y0, z0), (x1, y1, z1) = record["axis_endpoints_mm"]
            diameter = record.get("diameter_mm")
            label = f"{name} axis" + (f", Ø {diameter:.0f} mm" if diameter else "")
            figure.add_trace(go.Scatter3d(
                x=[x0, x1], y=[z0, z1], z=[-y0, -y1], mode="lines", line={"color": "black", "width": 5},
                name=label, legendgroup=group, showlegend=False, hovertext=label, hoverinfo="text",
            ))
    figure.update_layout(
        title=title or "per-branch point clouds and fitted axes (drag to rotate, scroll to zoom, click a branch to toggle)",
        scene={"aspectmode": "data", "xaxis_title": "X (mm)", "yaxis_title": "Z (mm)", "zaxis_title": "-Y (mm)"},
        margin={"l": 0, "r": 0, "t": 40, "b": 0}, height=640, legend={"itemsizing": "constant"},
    )
    return figure
