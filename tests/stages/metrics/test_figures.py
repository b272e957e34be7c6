"""The figures stage: PNGs of masks, depth, per-branch distributions and point clouds."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

import dagpipe
from stages.metrics import _colours, _figures
from stages.metrics._statistics import depth_box
from stages.types import BranchDepths, PointClouds
from tests.conftest import ROOT

SMALL = {"stereo.scale": 0.25, "disparity.num_disparities": 48, "figures.cloud_size": [320, 240]}


def decoded(png: bytes) -> np.ndarray:
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None
    return image


def branches(depths: list[np.ndarray]) -> BranchDepths:
    masks = tuple(np.isfinite(d) for d in depths)
    boxes = np.array([[0, 0, *d.shape] for d in depths], dtype=np.int32)
    return BranchDepths(np.arange(len(depths), dtype=np.int32), boxes, masks, tuple(depths), (64, 64))


class TestFigureFunctions:
    def test_branch_colours_are_stable_and_never_grey(self):
        colours = _colours.branch_colours(np.arange(40))
        assert np.array_equal(colours[5], _colours.branch_colours(np.array([5]))[0])
        assert len({tuple(c) for c in colours}) == 40
        # consecutive ids are far apart
        assert np.abs(np.diff(colours, axis=0)).sum(axis=1).min() > 0.3
        spread = colours.max(axis=1) - colours.min(axis=1)
        assert spread.min() > 0.1, "grey would read as 'before' or 'invalid'"

    def test_histograms_draw_before_only_when_it_differs(self):
        rng = np.random.default_rng(0)
        noisy = [rng.normal(1500, 50, (20, 20)).astype(np.float32), rng.normal(1800, 80, (10, 30)).astype(np.float32)]
        clean = [np.clip(d, 1450, 1550) for d in noisy]

        def grey_share(png: bytes) -> float:
            # the share of pixels in the grey of the bars drawn for 'before'
            return float((decoded(png) == 150).all(axis=2).mean())

        assert grey_share(_figures.depth_histograms_figure(branches(noisy), branches(clean), bins=20)) > 0.01
        assert grey_share(_figures.depth_histograms_figure(branches(noisy), branches(noisy), bins=20)) < 0.005

    def test_empty_inputs_still_draw(self):
        empty = BranchDepths(np.zeros(0, np.int32), np.zeros((0, 4), np.int32), (), (), (8, 8))
        clouds = PointClouds(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros(0, np.int32), np.zeros(0, np.int32))
        for png in (
            _figures.depth_histograms_figure(empty, empty, bins=10),
            _figures.cloud_views_figure(clouds, renderer="points", size=(64, 48), point_size=1, oblique_deg=30),
            _figures.cloud_views_figure(clouds, renderer="open3d", size=(64, 48), point_size=1, oblique_deg=30),
            _figures.depth_map_figure(np.full((8, 8), np.nan, np.float32), width=300),
        ):
            decoded(png)

    def test_point_renderer_keeps_the_nearest_point(self):
        from stages.metrics._raster import render_points

        # two points on the camera's axis: the near red one hides the far blue one, in either order
        points = np.array([[0.0, 0.0, 2000.0], [0.0, 0.0, 1000.0]])
        colours = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
        for order in ([0, 1], [1, 0]):
            image = render_points(
                points[order],
                colours[order],
                eye=np.zeros(3),
                centre=np.array([0.0, 0.0, 1.0]),
                up=np.array([0.0, -1.0, 0.0]),
                fov_deg=40,
                size=(9, 9),
                point_size=3,
            )
            assert image[4, 4].tolist() == [255, 0, 0] and (image == 255).all(axis=2).sum() == 81 - 9


class TestDepthBox:
    def test_tukey_statistics(self):
        z = np.r_[np.arange(1, 101, dtype=np.float64), 1000.0, np.nan]
        box = depth_box(z)
        q1, med, q3 = np.percentile(z[np.isfinite(z)], [25, 50, 75])
        assert (box["q1"], box["med"], box["q3"]) == (q1, med, q3)
        assert box["whislo"] == 1.0 and box["whishi"] == 100.0 and box["outliers"] == 1
        assert depth_box(np.array([np.nan])) is None


class TestFiguresStage:
    @pytest.mark.slow
    @pytest.mark.parametrize("renderer", ["points", "open3d"])
    def test_v6_figures(self, renderer, tmp_path):
        graph = dagpipe.load_graph(ROOT / "graphs" / "v6.yaml", {**SMALL, "figures.cloud_renderer": renderer})
        result = dagpipe.run(graph, cache=tmp_path / "cache", targets=["figures"], out_dir=tmp_path / "out")
        figures = result.output("figures")
        assert figures.names == ("masks", "depth", "histograms", "clouds")
        for name in figures.names:
            image = decoded((tmp_path / "out" / f"figures_{name}.png").read_bytes())
            assert image.shape[0] > 100 and image.shape[1] > 200
            assert image.std() > 5, f"{name} is blank"
        clouds = decoded(figures["clouds"])
        # the branches are drawn in colour on white
        saturation = cv2.cvtColor(clouds, cv2.COLOR_BGR2HSV)[..., 1]
        assert (saturation > 100).mean() > 0.002

    @pytest.mark.slow
    def test_json_stdout_stays_clean_when_open3d_renders(self, tmp_path):
        sets = [f"--set={k}={json.dumps(v)}" for k, v in SMALL.items()]
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "dagpipe",
                "run",
                "graphs/v6.yaml",
                *sets,
                "--target",
                "figures",
                "--json",
                "--cache",
                str(tmp_path / "cache"),
                "--out",
                str(tmp_path / "out"),
            ],
            capture_output=True,
            text=True,
            cwd=ROOT,
            timeout=600,
        )
        assert proc.returncode == 0, proc.stderr
        summary = json.loads(proc.stdout)
        assert {s["id"]: s["status"] for s in summary["stages"]}["figures"] == "ran"
