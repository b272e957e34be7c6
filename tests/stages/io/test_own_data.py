"""Your own stereo data, right the first time: every ordinary mistake is loud or impossible.

The bundled Motorcycle pair is written to files as a user would have them
(:mod:`tests.stages.io.motorcycle_files`) and run through the file path; its
ground-truth metrics must equal the sample path's.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

import dagpipe
from dagpipe.cli import main
from dagpipe.model.dataset import expand_frames
from stages.io._disparity_files import read_pfm
from stages.io._mask_files import read_masks, write_coco_rle
from tests.conftest import ROOT, write
from tests.stages.io.motorcycle_files import write_motorcycle_files

GRAPHS = ROOT / "graphs"


@pytest.fixture(scope="module")
def moto(tmp_path_factory) -> dict[str, Path]:
    return write_motorcycle_files(tmp_path_factory.mktemp("moto") / "Motorcycle")


def files(moto: dict[str, Path], **extra: object) -> dict[str, object]:
    """Overrides that run a graph on the Motorcycle files with its masks and truth."""
    return {
        "stereo.stage": "stereo_files",
        "stereo.left": str(moto["im0.png"]),
        "stereo.right": str(moto["im1.png"]),
        "stereo.calibration": str(moto["calib.txt"]),
        "stereo.truth_disparity": str(moto["disp0.pfm"]),
        "stereo.truth_masks": str(moto["truth.json"]),
        "segment.stage": "masks_from_file",
        "segment.path": str(moto["masks.json"]),
        **extra,
    }


def cli_args(overrides: dict[str, object]) -> list[str]:
    args = []
    for key, value in overrides.items():
        node, _, field = key.partition(".")
        args += ["--stage", f"{node}={value}"] if field == "stage" else ["--set", f"{key}={value}"]
    return args


def run_cli(capsys, graph: Path, overrides: dict[str, object], *extra: str) -> tuple[int, str, str]:
    code = main(["run", str(graph), *cli_args(overrides), *extra])
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    return code, captured.out, captured.err


@pytest.fixture(scope="module")
def versions(moto, tmp_path_factory):
    """V1-V6 on the sample and on its files (metrics only), each path through its own cache."""
    results = {}
    for path, overrides in (("sample", {"stereo.stage": "motorcycle"}), ("files", files(moto))):
        cache = tmp_path_factory.mktemp(f"cache-{path}")
        results[path] = {
            v: dagpipe.run(dagpipe.load_graph(GRAPHS / f"v{v}.yaml", overrides), cache=cache, targets=["metrics"]) for v in range(1, 7)
        }
    return results


class TestMotorcycleThroughFiles:
    @pytest.mark.slow
    def test_every_version_scores_as_the_sample_does(self, versions):
        for v in range(1, 7):
            sample, own = versions["sample"][v].metrics, versions["files"][v].metrics
            assert own == sample, f"v{v}"
        m = versions["files"][6].metrics
        assert m["avg_gt_branch_mae_mm"] > 0 and 0 < m["disparity_density"] <= 1 and m["disparity_epe_px"] > 0
        assert [b["id"] for b in m["branches"]] == [2, 3, 4, 5, 6]  # the file's ids (mask 1 fails s_k > 0.7)

    @pytest.mark.slow
    def test_out_dir_holds_what_other_tools_open(self, moto, tmp_path):
        graph = dagpipe.load_graph(GRAPHS / "v6.yaml", files(moto))
        result = dagpipe.run(graph, cache=tmp_path / "cache", out_dir=tmp_path / "out")
        out = tmp_path / "out"
        disparity = np.asarray(result.output("disparity"))
        np.testing.assert_array_equal(read_pfm(out / "disparity.pfm"), np.where(np.isnan(disparity), np.inf, disparity))
        kitti = cv2.imread(str(out / "disparity.png"), cv2.IMREAD_UNCHANGED)
        assert kitti.dtype == np.uint16 and ((kitti == 0) == ~(disparity > 0)).all()  # 0: none (or d = 0, at infinity)
        np.testing.assert_allclose(kitti[kitti > 0] / 256.0, disparity[kitti > 0], atol=1 / 512)
        depth = np.asarray(result.output("depth"))
        np.testing.assert_array_equal(np.load(out / "depth.npy"), depth)
        np.testing.assert_array_equal(cv2.imread(str(out / "depth.tiff"), cv2.IMREAD_UNCHANGED), depth)
        millimetres = cv2.imread(str(out / "depth.png"), cv2.IMREAD_UNCHANGED)
        assert millimetres.dtype == np.uint16 and ((millimetres == 0) == np.isnan(depth)).all()
        assert np.abs(millimetres[millimetres > 0] - depth[millimetres > 0]).max() <= 0.5
        branches = result.output("adaptive_bilateral")
        saved = np.load(out / "adaptive_bilateral.npz")
        assert saved["ids"].tolist() == branches.ids.tolist() == [2, 3, 4, 5, 6]
        for k in range(len(branches)):
            np.testing.assert_array_equal(saved["depth"][k], branches.full(k))
            assert saved["mask"][k].sum() == branches.masks[k].sum()
        masks, _, ids = read_masks(out / "overlap_resolve.json", image_shape=depth.shape)
        assert ids.tolist() == [2, 3, 4, 5, 6]
        assert sorted(p.name for p in out.glob("point_cloud_branch*.ply")) == [f"point_cloud_branch{i}.ply" for i in (2, 3, 4, 5, 6)]
        assert [b["id"] for b in json.loads((out / "metrics.json").read_text())["branches"]] == [2, 3, 4, 5, 6]


class TestSourcesAreStages:
    """1. Files given to a graph whose source is a sample are refused with what to write."""

    def test_files_set_on_the_sample_source_are_refused_with_the_fix(self, moto, capsys, tmp_path):
        overrides = {"stereo.left": moto["im0.png"], "stereo.right": moto["im1.png"], "stereo.calibration": moto["calib.txt"]}
        code, out, err = run_cli(capsys, GRAPHS / "v1.yaml", overrides, "--json", "--cache", str(tmp_path / "c"))
        assert code == 2 and json.loads(out)["error"]["kind"] == "graph"
        assert "node 'stereo': field 'left': unknown field for stage 'synthetic_scene'" in err
        assert "--stage stereo=stereo_files" in err
        assert not (tmp_path / "c" / "entries").exists()

    def test_a_graph_file_naming_files_for_the_sample_fails_validation(self, moto, tmp_path, capsys):
        graph = write(
            tmp_path / "mine.yaml",
            f"extends: {GRAPHS / 'v1.yaml'}\nnodes:\n  stereo: {{config: {{left: {moto['im0.png']}, right: {moto['im1.png']}}}}}\n",
        )
        assert main(["validate", str(graph)]) == 2
        err = capsys.readouterr().err
        assert "mine.yaml: node 'stereo': field 'left'" in err and "'stage: stereo_files' in a graph file" in err

    def test_a_sample_segmenter_on_files_names_the_segmenters_to_use(self, moto, capsys, tmp_path):
        overrides = {k: v for k, v in files(moto).items() if not k.startswith("segment.")}
        code, _, err = run_cli(capsys, GRAPHS / "v4.yaml", overrides, "--cache", str(tmp_path / "c"))
        assert code == 2 and "node 'segment'" in err and "masks_from_file" in err and "--stage segment=" in err


class TestOneCommand:
    """2. Any version on one's own pair and masks, one command, no YAML."""

    @pytest.mark.slow
    @pytest.mark.parametrize("version", [2, 5])
    def test_any_version_runs_from_the_command_line(self, moto, capsys, tmp_path, version):
        code, out, _ = run_cli(
            capsys, GRAPHS / f"v{version}.yaml", files(moto), "--json", "-q", "--target", "metrics", "--cache", str(tmp_path / "c")
        )
        assert code == 0 and json.loads(out)["metrics"]["avg_gt_branch_mae_mm"] > 0

    def test_the_own_data_template_validates_with_the_files_given(self, moto, capsys):
        sets = [
            "--set",
            f"stereo.left={moto['im0.png']}",
            "--set",
            f"stereo.right={moto['im1.png']}",
            "--set",
            f"stereo.calibration={moto['calib.txt']}",
            "--set",
            f"segment.path={moto['masks.json']}",
        ]
        assert main(["validate", str(GRAPHS / "examples" / "own_data.yaml"), *sets]) == 0


class TestScale:
    """3. scale resizes the files' images, calibration, truth and masks together."""

    @pytest.mark.slow
    def test_half_scale_from_files_equals_the_sample_at_half_scale(self, moto, tmp_path):
        own = dagpipe.run(
            dagpipe.load_graph(GRAPHS / "v4.yaml", files(moto, **{"stereo.scale": 0.5})), cache=tmp_path / "c", targets=["metrics"]
        )
        sample = dagpipe.run(
            dagpipe.load_graph(GRAPHS / "v4.yaml", {"stereo.stage": "motorcycle", "stereo.scale": 0.5}),
            cache=tmp_path / "c",
            targets=["metrics"],
        )
        pair = own.output("stereo", "pair")
        assert pair.shape == (250, 370) and pair.source_shape == (500, 741)
        assert pair.calibration.fx == pytest.approx(994.978 * 370 / 741) and pair.calibration.fy == pytest.approx(994.978 / 2)
        assert own.output("segment").masks.shape[1:] == (250, 370)
        assert own.metrics == sample.metrics


class TestCalibrationSize:
    """4. A calibration for other-sized images is refused, or scaled on request."""

    @pytest.mark.slow
    def test_full_resolution_calibration_with_quarter_images(self, moto, capsys, tmp_path):
        full = tmp_path / "calib_full.txt"
        text = moto["calib.txt"].read_text()
        full.write_text(text.replace("width=741", "width=2964").replace("height=500", "height=2000"))
        overrides = files(moto, **{"stereo.calibration": full})
        code, _, err = run_cli(capsys, GRAPHS / "v1.yaml", overrides, "-q", "--cache", str(tmp_path / "c"))
        assert code == 2 and "2964x2000 px images but the images are 741x500 px" in err and "scale_calibration: true" in err
        code, _, _ = run_cli(
            capsys,
            GRAPHS / "v1.yaml",
            {**overrides, "stereo.scale_calibration": "true"},
            "-q",
            "--target",
            "stereo",
            "--cache",
            str(tmp_path / "c"),
        )
        assert code == 0

    def test_yaml_calibration_with_its_size(self, moto, capsys, tmp_path):
        calib = write(
            tmp_path / "calib.yaml",
            "fx: 994.978\nfy: 994.978\ncx: 311.193\ncy: 254.877\nbaseline_mm: 193.001\ndoffs: 31.086\nwidth: 1482\nheight: 1000\n",
        )
        code, _, err = run_cli(
            capsys, GRAPHS / "v1.yaml", files(moto, **{"stereo.calibration": calib}), "-q", "--cache", str(tmp_path / "c")
        )
        assert code == 2 and "1482x1000 px images" in err and "field 'calibration'" in err and "calib.yaml" in err


@pytest.mark.slow
class TestDisparityRange:
    """5. The search range comes from the scene's bounds; a range the scene does not fit is loud."""

    def test_auto_range_reaches_the_calibrations_ndisp(self, versions):
        result = versions["files"][1]
        assert result.output("stereo", "pair").max_disparity == 60.0  # ndisp=60 in calib.txt
        assert np.nanmax(np.asarray(result.output("disparity"))) < 64
        assert "disparity" not in result.warnings  # the range holds the scene: no advice to widen it

    def test_a_range_the_scene_exceeds_warns_with_the_fix_every_time(self, moto, capsys, tmp_path):
        overrides = files(moto, **{"disparity.num_disparities": 32})
        for status in ("ran", "cached"):
            code, out, err = run_cli(
                capsys, GRAPHS / "v1.yaml", overrides, "--json", "-q", "--target", "depth", "--cache", str(tmp_path / "c")
            )
            stage = next(s for s in json.loads(out)["stages"] if s["id"] == "disparity")
            assert code == 0 and stage["status"] == status
            assert "sit at the top of the search range (32 px)" in err and "raise num_disparities" in err
            assert any("top of the search range" in w for w in stage["warnings"])

    def test_min_depth_bounds_the_range(self, moto, tmp_path):
        graph = dagpipe.load_graph(GRAPHS / "v1.yaml", files(moto, **{"stereo.min_depth_mm": 2500}))
        pair = dagpipe.run(graph, cache=tmp_path / "c", targets=["stereo"]).output("stereo", "pair")
        assert pair.max_disparity == pytest.approx(994.978 * 193.001 / 2500 - 31.086)


class TestSwapped:
    """6. Left and right swapped is refused with the fix."""

    @pytest.mark.slow
    def test_swapped_pair(self, moto, capsys, tmp_path):
        overrides = files(moto, **{"stereo.left": moto["im1.png"], "stereo.right": moto["im0.png"]})
        code, _, err = run_cli(capsys, GRAPHS / "v1.yaml", overrides, "-q", "--cache", str(tmp_path / "c"))
        assert code == 2 and "look swapped" in err and "Exchange 'left' and 'right'" in err and "im1.png" in err
        code, _, _ = run_cli(
            capsys,
            GRAPHS / "v1.yaml",
            {**overrides, "stereo.check_order": "false"},
            "-q",
            "--target",
            "stereo",
            "--cache",
            str(tmp_path / "c"),
        )
        assert code == 0


class TestMaskIds:
    """7. The file's ids reach metrics, point clouds and figures; polygons and palette PNGs are read."""

    @pytest.mark.slow
    def test_coco_ids_are_kept(self, moto, tmp_path):
        masks, scores, _ = read_masks(moto["masks.json"])
        ids = np.array([40, 7, 13, 21, 5, 99])
        write_coco_rle(tmp_path / "masks.json", masks, scores, ids)
        graph = dagpipe.load_graph(GRAPHS / "v6.yaml", files(moto, **{"segment.path": tmp_path / "masks.json"}))
        result = dagpipe.run(graph, cache=tmp_path / "c", out_dir=tmp_path / "out")
        kept = ids[scores > 0.7].tolist()
        assert [b["id"] for b in result.metrics["branches"]] == kept
        assert sorted(p.name for p in (tmp_path / "out").glob("point_cloud_branch*.ply")) == sorted(
            f"point_cloud_branch{i}.ply" for i in kept
        )
        assert result.output("figures").names  # drawn with the file's ids (colours and titles by id)

    def test_polygons_and_palette_png_read_as_the_masks(self, moto):
        exact, scores, ids = read_masks(moto["masks.json"])
        polygons, poly_scores, poly_ids = read_masks(moto["masks_polygons.json"])
        assert poly_ids.tolist() == ids.tolist() and np.allclose(poly_scores, scores)
        for a, b in zip(polygons, exact):
            assert (a & b).sum() / (a | b).sum() > 0.9
        palette, palette_scores, palette_ids = read_masks(moto["masks_palette.png"])
        assert palette_ids.tolist() == ids.tolist() and np.allclose(palette_scores, scores)
        overlapped = exact.sum(axis=0) > 1
        for k, (a, b) in enumerate(zip(palette, exact)):
            assert not (a & ~b).any() and not (b & ~a & ~overlapped).any(), k  # equal but where masks overlap

    @pytest.mark.slow
    @pytest.mark.parametrize("masks_file", ["masks_polygons.json", "masks_palette.png"])
    def test_runs_with_either_file(self, moto, tmp_path, masks_file):
        graph = dagpipe.load_graph(GRAPHS / "v4.yaml", files(moto, **{"segment.path": moto[masks_file]}))
        result = dagpipe.run(graph, cache=tmp_path / "c", targets=["metrics"])
        assert [b["id"] for b in result.metrics["branches"]] == [2, 3, 4, 5, 6]


class TestDatasets:
    """Middlebury and KITTI folders work as stereo.dataset with no pattern options."""

    def test_a_middlebury_scene_folder(self, moto, versions):
        folder = moto["im0.png"].parent
        graph = dagpipe.load_graph(
            GRAPHS / "v1.yaml",
            {
                "stereo.stage": "stereo_files",
                "stereo.dataset": folder,
                "stereo.truth_masks": moto["truth.json"],
                "segment.stage": "masks_from_file",
                "segment.path": moto["masks.json"],
            },
        )
        (frame,) = expand_frames(graph)
        config = frame.graph.nodes["stereo"].config
        assert (
            frame.name == "Motorcycle"
            and Path(config.calibration) == moto["calib.txt"]
            and Path(config.truth_disparity) == moto["disp0.pfm"]
        )

    def test_a_folder_of_middlebury_scenes_with_masks_per_frame(self, moto, tmp_path, capsys):
        root = tmp_path / "MiddEval3"
        for name in ("Scene10", "Scene2"):
            scene = root / name
            scene.mkdir(parents=True)
            for file in ("im0.png", "im1.png", "calib.txt", "masks.json"):
                (scene / file).write_bytes(moto[file].read_bytes())
            (scene / "disp0GT.pfm").write_bytes(moto["disp0.pfm"].read_bytes())
        overrides = {
            "stereo.stage": "stereo_files",
            "stereo.dataset": root,
            "segment.stage": "masks_from_file",
            "segment.path": str(root / "{frame}" / "masks.json"),
        }
        frames = expand_frames(dagpipe.load_graph(GRAPHS / "v1.yaml", overrides))
        assert [f.name for f in frames] == ["Scene2", "Scene10"]
        assert frames[0].graph.nodes["stereo"].config.truth_disparity.endswith("Scene2/disp0GT.pfm")
        assert [f.graph.nodes["segment"].config.path for f in frames] == [str(root / n / "masks.json") for n in ("Scene2", "Scene10")]
        # one masks file for every frame is refused, with the fix
        code, _, err = run_cli(capsys, GRAPHS / "v1.yaml", {**overrides, "segment.path": moto["masks.json"]}, "-q")
        assert code == 2 and "node 'segment', field 'path'" in err and "every frame of the dataset would read this same file" in err
        assert "{frame}" in err
        code, _, err = run_cli(capsys, GRAPHS / "v1.yaml", {**overrides, "stereo.calibration": moto["calib.txt"]}, "-q")
        assert code == 2 and "bring their own 'calib.txt'" in err and "remove 'calibration'" in err

    @pytest.mark.slow
    def test_a_kitti_2015_folder(self, moto, versions, tmp_path, capsys):
        from stages.io._disparity_files import write_kitti_png
        from stages.samples._motorcycle import MOTORCYCLE_CALIBRATION as C

        root = tmp_path / "kitti" / "training"
        truth = read_pfm(moto["disp0.pfm"])
        for folder, data in (("image_2", moto["im0.png"].read_bytes()), ("image_3", moto["im1.png"].read_bytes())):
            write(root / folder / "000000_10.png", "").write_bytes(data)
        write_kitti_png(write(root / "disp_occ_0" / "000000_10.png", ""), np.where(np.isfinite(truth), truth, np.nan))
        (root / "disp_noc_0" / "000000_10.png").parent.mkdir()
        (root / "disp_noc_0" / "000000_10.png").write_bytes((root / "disp_occ_0" / "000000_10.png").read_bytes())
        p2 = [C["fx"], 0, C["cx"], 0.0, 0, C["fy"], C["cy"], 0, 0, 0, 1, 0]
        p3 = [C["fx"], 0, C["cx"] + C["doffs"], -C["fx"] * C["baseline_mm"] / 1000, 0, C["fy"], C["cy"], 0, 0, 0, 1, 0]
        write(
            root / "calib_cam_to_cam" / "000000.txt",
            "calib_time: 09-Jan-2012\n"
            f"P_rect_02: {' '.join(map(repr, map(float, p2)))}\nP_rect_03: {' '.join(map(repr, map(float, p3)))}\nS_rect_02: 741 500\n",
        )
        overrides = {
            "stereo.stage": "stereo_files",
            "stereo.dataset": tmp_path / "kitti",
            "stereo.min_depth_mm": 2000,
            "segment.stage": "masks_from_file",
            "segment.path": moto["masks.json"],
        }
        code, out, err = run_cli(
            capsys,
            GRAPHS / "v1.yaml",
            overrides,
            "--json",
            "-q",
            "--target",
            "metrics",
            "--cache",
            str(tmp_path / "c"),
            "--out",
            str(tmp_path / "out"),
        )
        assert code == 0, err
        (frame,) = json.loads(out)["frames"]
        metrics = frame["metrics"]
        assert frame["name"] == "000000" and metrics["disparity_pixels"] == np.isfinite(truth).sum()
        assert metrics["disparity_pixels_noc"] == metrics["disparity_pixels"] and 0.8 < metrics["disparity_density"] <= 1
        assert metrics["disparity_bad3"] < 0.1


class TestTruthFromFiles:
    @pytest.mark.slow
    def test_without_true_masks_there_is_no_contamination_to_report(self, moto, tmp_path):
        overrides = {k: v for k, v in files(moto).items() if k != "stereo.truth_masks"}
        m = dagpipe.run(dagpipe.load_graph(GRAPHS / "v4.yaml", overrides), cache=tmp_path / "c", targets=["metrics"]).metrics
        # a depth truth alone cannot tell which pixels are the branch: the depth error is the mask's
        assert m["avg_gt_mask_mae_mm"] > 0 and m["avg_gt_branch_mae_mm"] is None
        assert m["avg_contamination"] is None and m["avg_recall"] is None
        assert all(b["contamination"] is None and b["truth_id"] is None for b in m["branches"])

    @pytest.mark.slow
    def test_branches_name_the_true_instance_by_its_id(self, moto, tmp_path):
        masks, scores, ids = read_masks(moto["truth.json"])
        write_coco_rle(tmp_path / "truth.json", masks, scores, ids + 100)
        overrides = files(moto, **{"stereo.truth_masks": tmp_path / "truth.json"})
        m = dagpipe.run(dagpipe.load_graph(GRAPHS / "v1.yaml", overrides), cache=tmp_path / "c", targets=["metrics"]).metrics
        assert [(b["id"], b["truth_id"]) for b in m["branches"]] == [(i, i + 100) for i in (2, 3, 4, 5, 6)]

    @pytest.mark.slow
    def test_a_depth_map_given_as_truth_is_refused_or_loud(self, moto, tmp_path, capsys):
        out = tmp_path / "out"
        assert (
            run_cli(capsys, GRAPHS / "v1.yaml", files(moto), "-q", "--target", "depth", "--out", str(out), "--cache", str(tmp_path / "c"))[
                0
            ]
            == 0
        )
        code, _, err = run_cli(
            capsys, GRAPHS / "v1.yaml", files(moto, **{"stereo.truth_disparity": out / "depth.tiff"}), "-q", "--cache", str(tmp_path / "c")
        )
        assert code == 2 and "beyond the images' width" in err and "is it a depth map?" in err
        # the 16-bit depth PNG reads as a plausible KITTI disparity: the disagreement is loud
        code, _, err = run_cli(
            capsys,
            GRAPHS / "v1.yaml",
            files(moto, **{"stereo.truth_disparity": out / "depth.png"}),
            "-q",
            "--target",
            "metrics",
            "--cache",
            str(tmp_path / "c"),
        )
        assert code == 0 and "disagree on most pixels" in err and "not depths" in err

    @pytest.mark.slow
    def test_a_branch_without_points_is_a_normal_result(self, moto, tmp_path):
        masks, scores, ids = read_masks(moto["masks.json"])
        band = np.zeros((1, *masks.shape[1:]), bool)
        band[0, 200:300, 5:40] = True  # in the left band the 64-disparity search cannot match
        write_coco_rle(tmp_path / "masks.json", np.concatenate([masks, band]), np.append(scores, 0.9), np.append(ids, 77))
        graph = dagpipe.load_graph(GRAPHS / "v1.yaml", files(moto, **{"segment.path": tmp_path / "masks.json"}))
        result = dagpipe.run(graph, cache=tmp_path / "c", out_dir=tmp_path / "out")
        branch = next(b for b in result.metrics["branches"] if b["id"] == 77)
        assert branch["pixels"] == 0 and branch["sigma_z_mm"] is None
        assert (tmp_path / "out" / "point_cloud_branch77.ply").read_bytes().startswith(b"ply\n")
