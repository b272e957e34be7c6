"""Stereo datasets: folders of image pairs, list files, synthetic flights."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

import dagpipe
from dagpipe.errors import InputError
from dagpipe.model.dataset import expand_frames
from stages.io._datasets import dataset_pairs
from stages.io.sources import StereoFilesConfig, SyntheticSceneConfig
from tests.conftest import ROOT, write


def pair(folder, left_name, right_name, seed=0, shift=4):
    rng = np.random.default_rng(seed)
    left = cv2.GaussianBlur(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8), (3, 3), 0)
    right = np.roll(left, -shift, axis=1)
    for name, image in ((left_name, left), (right_name, right)):
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), image)


class TestDatasetPairs:
    def test_folder_in_natural_order(self, tmp_path):
        for i in (10, 2, 1):
            pair(tmp_path, f"f{i}_left.png", f"f{i}_right.png", seed=i)
        (tmp_path / "notes.txt").write_text("not an image")
        pairs = dataset_pairs(tmp_path, "{frame}_left.png", "{frame}_right.png")
        assert [name for name, _, _ in pairs] == ["f1", "f2", "f10"]
        assert pairs[0][2] == tmp_path / "f1_right.png"
        assert [n for n, _, _ in dataset_pairs(tmp_path, "{frame}_left.png", "{frame}_right.png", "f1*")] == ["f1", "f10"]

    def test_subfolder_patterns(self, tmp_path):
        for i in range(3):
            pair(tmp_path, f"left/{i:04d}.png", f"right/{i:04d}.png", seed=i)
        pairs = dataset_pairs(tmp_path, "left/{frame}.png", "right/{frame}.png")
        assert [n for n, _, _ in pairs] == ["0000", "0001", "0002"]

    def test_list_file(self, tmp_path):
        pair(tmp_path, "a/l.png", "a/r.png")
        pair(tmp_path, "b/l.png", "b/r.png")
        listing = write(tmp_path / "pairs.txt", "# left right name\na/l.png a/r.png first\n\nb/l.png b/r.png  # no name\n")
        pairs = dataset_pairs(listing, "{frame}_left.png", "{frame}_right.png")
        assert [(n, left.relative_to(tmp_path).as_posix()) for n, left, _ in pairs] == [("first", "a/l.png"), ("l", "b/l.png")]

    @pytest.mark.parametrize(
        "case, message, field",
        [
            ("missing_right", "no right image", "right_pattern"),
            ("no_match", "no left image matches", "left_pattern"),
            ("bad_pattern", "must contain '{frame}' once", "left_pattern"),
            ("bad_line", "line 1: expected 'LEFT RIGHT [NAME]'", "dataset"),
            ("missing_listed", "line 1: no such image", "dataset"),
            ("absent", "the dataset does not exist", "dataset"),
        ],
    )
    def test_bad_datasets(self, tmp_path, case, message, field):
        target, left_pattern = tmp_path, "{frame}_left.png"
        if case == "missing_right":
            pair(tmp_path, "x_left.png", "x_right.png")
            (tmp_path / "x_right.png").unlink()
        elif case == "bad_pattern":
            left_pattern = "left.png"
        elif case == "bad_line":
            target = write(tmp_path / "l.txt", "only_one_path.png\n")
        elif case == "missing_listed":
            target = write(tmp_path / "l.txt", "a.png b.png\n")
        elif case == "absent":
            target = tmp_path / "nowhere"
        with pytest.raises(InputError) as info:
            dataset_pairs(target, left_pattern, "{frame}_right.png")
        assert message in info.value.message and info.value.field == field


class TestStereoFrames:
    def test_synthetic_seeds_and_conflicts(self):
        frames = SyntheticSceneConfig(seed=5, frames=3).dataset_frames()
        assert frames == [
            ("seed5", {"frames": None, "seed": 5}),
            ("seed6", {"frames": None, "seed": 6}),
            ("seed7", {"frames": None, "seed": 7}),
        ]
        assert SyntheticSceneConfig().dataset_frames() is None
        with pytest.raises(InputError, match="caps a 'dataset'"):
            StereoFilesConfig(frames=2).dataset_frames()

    @pytest.mark.slow
    def test_folder_dataset_runs_per_frame(self, tmp_path):
        for i in range(3):
            pair(tmp_path / "flight", f"{i}_left.png", f"{i}_right.png", seed=i)
        calib = write(tmp_path / "calib.yaml", "fx: 500\nfy: 500\ncx: 32\ncy: 24\nbaseline_mm: 60\n")
        graph = write(
            tmp_path / "g.yaml",
            f"extends: {ROOT / 'graphs' / 'v1.yaml'}\nname: flight\nnodes:\n"
            f"  stereo: {{stage: stereo_files, config: {{dataset: flight, calibration: {calib.name}, frames: 2}}}}\n"
            "  disparity: {config: {num_disparities: 16}}\n"
            "  segment: {stage: masks_from_file, config: {path: 'masks/{frame}.npz'}}\n",
        )
        frames = expand_frames(dagpipe.load_graph(graph))
        assert [f.name for f in frames] == ["0", "1"]  # 'frames' caps the dataset
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "dagpipe",
                "run",
                str(graph),
                "--target",
                "depth",
                "--json",
                "--cache",
                str(tmp_path / "cache"),
                "--out",
                str(tmp_path / "out"),
            ],
            capture_output=True,
            text=True,
            cwd=ROOT,
            timeout=300,
        )
        assert proc.returncode == 0, proc.stderr
        summary = json.loads(proc.stdout)
        assert [f["status"] for f in summary["frames"]] == ["ok", "ok"]
        for name in ("0", "1"):
            values = np.load(tmp_path / "out" / name / "depth.npy")
            # the right image is the left shifted by 4 px: Z = f B / d = 500 * 60 / 4
            assert np.nanmedian(values) == pytest.approx(7500, rel=0.05)
        assert (tmp_path / "out" / "dataset.json").is_file() and (tmp_path / "out" / "frames.md").is_file()
