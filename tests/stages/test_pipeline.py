"""V1-V6 end to end on real data (the Middlebury Motorcycle pair) and on a small
synthetic forestry scene, with the invariants every version must keep."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import dagpipe

GRAPHS = Path(__file__).resolve().parents[2] / "graphs"


SAMPLES = {
    "motorcycle": {"stereo.stage": "motorcycle"},
    "synthetic": {"stereo.scale": 0.25},
}


def test_a_mask_filter_inserted_in_a_variant_leaves_the_judges_on_the_segmenters_masks(tmp_path):
    """V1 with an erosion inserted after the segmenter's masks, as a user writes a variant: the version's masks
    are eroded, while the reference of the score without truth, the widths and the histograms' 'before' stay
    on what they measure against (their inputs are references)."""
    variant = tmp_path / "v1_eroded.yaml"
    variant.write_text(f"extends: {GRAPHS / 'v1.yaml'}\nnodes:\n  erode: {{stage: erode, after: score_filter}}\n")
    graph = dagpipe.load_graph(variant)
    wired = {(node, port): str(ref) for node, n in graph.nodes.items() for port, ref in n.inputs.items()}
    assert wired["branch_depth", "masks"] == "erode.masks"
    assert wired["photometric_depth", "masks"] == wired["branch_geometry", "width_masks"] == "score_filter.masks"
    assert wired["photometric_depth", "disparity"] == "disparity.disparity"
    eroded_twice = tmp_path / "v2_denoised.yaml"  # a depth filter after V2's branch depths: 'before' stays
    eroded_twice.write_text(f"extends: {GRAPHS / 'v2.yaml'}\nnodes:\n  median_smooth: {{stage: median_smooth, after: branch_depth}}\n")
    wired = {(node, port): str(ref) for node, n in dagpipe.load_graph(eroded_twice).nodes.items() for port, ref in n.inputs.items()}
    assert wired["figures", "before"] == "branch_depth.branch_depths" and wired["figures", "after"] == "median_smooth.branch_depths"


@pytest.fixture(scope="module", params=sorted(SAMPLES))
def runs(request, tmp_path_factory):
    cache = tmp_path_factory.mktemp("cache")
    out = tmp_path_factory.mktemp("out")
    results = {}
    for v in range(1, 7):
        graph = dagpipe.load_graph(GRAPHS / f"v{v}.yaml", SAMPLES[request.param])
        results[v] = dagpipe.run(graph, cache=cache, out_dir=out / f"v{v}")
    results["overrides"] = SAMPLES[request.param]
    return results, out


def masks(result, node):
    return result.output(node)


@pytest.mark.slow
class TestVersions:
    @pytest.mark.slow
    def test_all_versions_ran_and_shared_stages_ran_once(self, runs):
        results, out = runs
        assert results[1].status["disparity"] == "ran"
        for v in range(2, 7):
            assert results[v].status["disparity"] == "cached"
            assert results[v].status["stereo"] == "cached"
        for v in (5, 6):
            assert results[v].status["overlap_resolve"] == "cached"
        for v in range(1, 7):
            assert (out / f"v{v}" / "metrics.json").is_file()
            assert (out / f"v{v}" / "point_cloud.ply").stat().st_size > 0

    def test_refined_masks_are_subsets(self, runs):
        results, _ = runs
        sam = masks(results[4], "score_filter").masks
        chain = [sam] + [masks(results[4], n).masks for n in ("skeleton_erode", "color_validate", "component_clean", "overlap_resolve")]
        for before, after in zip(chain, chain[1:]):
            assert not (after & ~before).any()
        final = chain[-1]
        assert (final.sum(axis=0) <= 1).all(), "V4 masks must not overlap"
        assert not (masks(results[2], "erode").masks & ~sam).any()

    @pytest.mark.slow
    def test_filters_act_inside_masks_and_never_spread_nan(self, runs):
        results, _ = runs
        for v, nodes in {
            5: ("iqr_outliers", "zscore_outliers", "local_outliers", "median_smooth"),
            6: ("mad_global", "spatial_consensus", "local_mad", "guided_filter", "adaptive_bilateral"),
        }.items():
            base = results[v].output("branch_depth")
            for node in nodes:
                after = results[v].output(node)
                for k in range(len(base)):
                    outside = ~base.masks[k]
                    assert np.isnan(after.depths[k][outside]).all()
                    np.testing.assert_array_equal(np.isnan(after.depths[k]), np.isnan(base.depths[k]))

    def test_paper_shape_of_results(self, runs):
        results, _ = runs
        m = {v: results[v].metrics for v in range(1, 7)}
        assert m[2]["total_pixels"] < m[3]["total_pixels"] < m[1]["total_pixels"]
        assert m[1]["avg_sigma_z_mm"] > m[4]["avg_sigma_z_mm"]
        assert m[6]["avg_sigma_z_mm"] < m[4]["avg_sigma_z_mm"]
        assert m[5]["avg_sigma_z_mm"] < m[4]["avg_sigma_z_mm"]
        assert m[5]["total_pixels"] == m[4]["total_pixels"] == m[6]["total_pixels"]
        # ground truth is present for both samples: refinement must remove contamination
        assert m[4]["avg_contamination"] < m[1]["avg_contamination"]
        # V1 keeps every pixel of the segmenter's masks: the most recall; below 1 only where the segmenter
        # misses part of a branch (the default scene's tips and splits)
        assert m[1]["avg_recall"] == max(m[v]["avg_recall"] for v in range(1, 7))
        assert m[1]["avg_recall"] > 0.75

    def test_second_run_is_fully_cached(self, runs, tmp_path):
        results, _ = runs
        cache = results[6]._execution.cache.root
        again = dagpipe.run(dagpipe.load_graph(GRAPHS / "v6.yaml", results["overrides"]), cache=cache)
        assert set(again.status.values()) == {"cached"}
        assert again.metrics == results[6].metrics

    @pytest.mark.slow
    def test_figures_and_report(self, runs):
        from dagpipe.presentation.report import write_report
        from tests.dagpipe.presentation.test_report import decode_png, parse

        results, out = runs
        names = {"masks", "depth", "histograms", "clouds"}
        for v in range(1, 7):
            assert set(results[v].output("figures").names) == names
            for name in names:
                decode_png(
                    {
                        "src": "data:image/png;base64,"
                        + __import__("base64").b64encode((out / f"v{v}" / f"figures_{name}.png").read_bytes()).decode()
                    }
                )
        page = parse(write_report(out))
        captions = [image["alt"] for image in page.images]
        # a chart per metric that differs, the box plots of Fig. 8 on one axis, then the figures: V4-V6 share
        # V4's masks and so its depth map (coloured over the masks' depths), drawn once
        charts = captions.index("depth per branch (mm)")
        assert charts > 5 and "avg_sigma_z_mm" in captions[:charts]
        figures = captions[charts + 1 :]
        masks = [c for c in figures if c.endswith("figures_masks.png")]
        assert masks == ["v1: figures_masks.png", "v2: figures_masks.png", "v3: figures_masks.png", "v4: figures_masks.png"]
        # a depth map is drawn only where the masks differ (two versions' maps may still coincide, when their
        # masks' depths span the same range)
        depths = [c for c in figures if c.endswith("figures_depth.png")]
        assert depths[0] == "v1: figures_depth.png" and set(depths) <= {m.replace("masks", "depth") for m in masks}
        for image in page.images:
            decode_png(image)

    def test_branch_geometry_in_every_version(self, runs):
        results, _ = runs
        for v in range(1, 7):
            m = results[v].metrics
            measured = [b for b in m["branches"] if b["geometry_reason"] is None]
            assert measured, f"v{v}: no branch measured"
            for b in measured:
                assert b["distance_mm"] > 0 and b["length_mm"] > 0 and abs(np.linalg.norm(b["axis_direction"]) - 1) < 1e-6
                assert b["axis_distance_mm"] > 0 and b["distance_uncertainty_mm"] >= 0
            for b in m["branches"]:
                if b["geometry_reason"] is not None:
                    assert b["diameter_mm"] is None and b["distance_mm"] is None
        if "stereo.stage" not in results["overrides"]:  # the synthetic scene knows its geometry
            m = results[6].metrics
            # a quarter-scale scene: loose bounds (the default scene's figures are in the README)
            assert m["median_gt_support_distance_rel_error"] < 0.05
            assert m["median_gt_diameter_rel_error"] < 0.5
            assert m["avg_gt_axis_angle_deg"] < 15
        else:
            assert all(b.get("gt_diameter_error_mm") is None for b in results[6].metrics["branches"])
