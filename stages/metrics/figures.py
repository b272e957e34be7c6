"""The figures of one run: masks, depth, per-branch depth distributions, point clouds."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from dagpipe import Config, Figures, stage
from stages._config import Fraction
from stages.types import (
    BranchDepths,
    BranchGeometry,
    BranchTracks,
    Depth,
    MaskSet,
    PointClouds,
    StereoPair,
)


class FiguresConfig(Config):
    width: int = Field(960, ge=200, le=8000, description="width of the image figures (masks, depth) in px, as a report shows them")
    bins: int = Field(60, ge=5, le=1000, description="histogram bins per branch")
    overlay_alpha: Fraction = Field(0.45, description="opacity of the mask colours over the left image")
    cloud_renderer: Literal["points", "open3d"] = Field(
        "points", description="points: z-buffered point splats drawn here; open3d: offscreen Filament renderer (software Vulkan works)"
    )
    cloud_size: tuple[int, int] = Field((640, 480), description="width and height of each point-cloud view (px)")
    point_size: float = Field(2.0, gt=0, le=20, description="rendered point size (px)")
    oblique_deg: float = Field(60.0, ge=-180, le=180, description="second view: the camera rotated about the vertical axis")
    view_points: int = Field(4000, ge=10, le=1_000_000, description="interactive 3-D view: points per branch at most")


@stage("figures", outputs={"figures": Figures}, pinned=("before",))
def figures(
    config: FiguresConfig,
    stereo: StereoPair,
    masks: MaskSet,
    depth: Depth,
    before: BranchDepths,
    after: BranchDepths,
    clouds: PointClouds,
    geometry: BranchGeometry | None = None,
    tracks: BranchTracks | None = None,
) -> Figures:
    """PNG figures of a run, as in [Lin26]_: ``masks`` (Fig. 4: masks over the left image),
    ``depth`` (the depth map, coloured over the range of the branches'
    depths as they enter the depth stages, so variants of those stages
    share one depth figure), ``histograms`` (Fig. 5: per-branch depth before and after the
    depth stages) and ``clouds`` (Fig. 6/7: per-branch point clouds coloured
    by branch, two views, with a scale bar and the camera axes), and the
    interactive view ``clouds_3d`` (plotly: the clouds and, with
    ``geometry``, the fitted axes; rotate, zoom, toggle branches). The box
    plots of Fig. 8 are drawn by ``dagpipe report`` from the metrics'
    ``depth_box_mm``, one panel per run on one shared depth axis.

    ``before`` is the per-branch depth the depth stages start from
    (``branch_depth``) and ``after`` the depth the run ends with; in a
    version without depth stages they are the same node and each histogram
    is drawn once. Figures comparing versions are drawn by ``dagpipe
    report`` from the runs' metrics. With ``tracks`` (a flight's
    ``branch_tracks``), branches are named and coloured by their track, the
    same in every frame.
    """
    from stages.metrics import _figures as draw  # lazy, for start-up: OpenCV

    names = draw.BY_ID if tracks is None else draw.Names({int(b): int(t) for b, t in zip(tracks.branch_ids, tracks.track_ids) if t >= 0})
    drawn = {
        "masks": draw.mask_overlay_figure(stereo.left, masks, config.overlay_alpha, width=config.width, names=names),
        "depth": draw.depth_map_figure(depth.values, width=config.width, branches=before),
        "histograms": draw.depth_histograms_figure(before, after, config.bins, names=names),
        "clouds": draw.cloud_views_figure(
            clouds,
            renderer=config.cloud_renderer,
            size=tuple(config.cloud_size),  # type: ignore[arg-type]  # the config holds two sizes
            point_size=config.point_size,
            oblique_deg=config.oblique_deg,
            names=names,
        ),
    }
    views = {"clouds_3d": draw.cloud_view_3d(clouds, geometry, max_points=config.view_points, names=names)}
    return Figures.from_png(drawn, views)
