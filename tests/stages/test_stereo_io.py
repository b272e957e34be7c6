from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from dagpipe.errors import InputError
from stages._motorcycle import read_motorcycle
from stages._stereo_io import (
    check_calibration,
    check_pair,
    read_calibration,
    read_image,
    sgbm_disparity,
)

MIDDLEBURY_CALIB = """cam0=[3979.911 0 1244.772; 0 3979.911 1019.507; 0 0 1]
cam1=[3979.911 0 1369.115; 0 3979.911 1019.507; 0 0 1]
doffs=124.343
baseline=193.001
width=2964
height=1988
ndisp=270
isint=0
vmin=23
vmax=245
dyavg=0
dymax=0
"""

GOOD = {"fx": 1120.0, "fy": 1119.0, "cx": 960.5, "cy": 540.25, "baseline_mm": 63.0, "doffs": 0.0}


def _rgb(height: int = 12, width: int = 17, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


def _write_bgr(path: Path, rgb: np.ndarray) -> Path:
    assert cv2.imwrite(str(path), rgb[..., ::-1])
    return path


class TestReadImage:
    def test_png_round_trip_is_rgb(self, tmp_path: Path) -> None:
        rgb = _rgb()
        image = read_image(_write_bgr(tmp_path / "a.png", rgb), field="left")
        assert image.dtype == np.uint8 and image.shape == rgb.shape
        np.testing.assert_array_equal(image, rgb)

    def test_alpha_is_dropped(self, tmp_path: Path) -> None:
        rgb = _rgb()
        bgra = np.dstack([rgb[..., ::-1], np.full(rgb.shape[:2], 7, np.uint8)])
        cv2.imwrite(str(tmp_path / "a.png"), bgra)
        np.testing.assert_array_equal(read_image(tmp_path / "a.png", field="left"), rgb)

    def test_gray_rejected_by_default(self, tmp_path: Path) -> None:
        cv2.imwrite(str(tmp_path / "g.png"), _rgb()[..., 0])
        with pytest.raises(InputError, match="grayscale") as info:
            read_image(tmp_path / "g.png", field="left")
        assert info.value.field == "left" and info.value.file == str(tmp_path / "g.png")

    def test_gray_allowed_gives_three_equal_channels(self, tmp_path: Path) -> None:
        gray = _rgb()[..., 0]
        cv2.imwrite(str(tmp_path / "g.png"), gray)
        image = read_image(tmp_path / "g.png", field="left", allow_gray=True)
        assert image.shape == (*gray.shape, 3)
        for channel in range(3):
            np.testing.assert_array_equal(image[..., channel], gray)

    def test_16_bit_rejected(self, tmp_path: Path) -> None:
        cv2.imwrite(str(tmp_path / "w.png"), np.full((4, 5, 3), 40000, np.uint16))
        with pytest.raises(InputError, match="16-bit") as info:
            read_image(tmp_path / "w.png", field="right")
        assert info.value.field == "right"

    @pytest.mark.parametrize("kind", ["missing", "directory", "text"])
    def test_bad_files_name_field_and_file(self, tmp_path: Path, kind: str) -> None:
        path = tmp_path / "x.png"
        if kind == "directory":
            path.mkdir()
        elif kind == "text":
            path.write_text("not an image")
        with pytest.raises(InputError) as info:
            read_image(path, field="left")
        assert info.value.field == "left" and info.value.file == str(path)
        assert "left" in str(info.value) and str(path) in str(info.value)


class TestReadCalibration:
    def test_middlebury(self, tmp_path: Path) -> None:
        (tmp_path / "calib.txt").write_text(MIDDLEBURY_CALIB)
        calib = read_calibration(tmp_path / "calib.txt")
        assert calib == {
            "fx": 3979.911,
            "fy": 3979.911,
            "cx": 1244.772,
            "cy": 1019.507,
            "baseline_mm": 193.001,
            "doffs": 124.343,
        }

    def test_middlebury_doffs_from_cam1(self, tmp_path: Path) -> None:
        text = MIDDLEBURY_CALIB.replace("doffs=124.343\n", "")
        (tmp_path / "calib.txt").write_text(text)
        assert read_calibration(tmp_path / "calib.txt")["doffs"] == pytest.approx(124.343)

    def test_middlebury_doffs_defaults_to_zero(self, tmp_path: Path) -> None:
        text = "cam0=[1000 0 300; 0 1001 200; 0 0 1]\nbaseline=63\n"
        (tmp_path / "calib.txt").write_text(text)
        calib = read_calibration(tmp_path / "calib.txt")
        assert calib["doffs"] == 0.0 and calib["fy"] == 1001.0 and calib["cy"] == 200.0

    @pytest.mark.parametrize("suffix", [".yaml", ".yml", ".json"])
    def test_mapping(self, tmp_path: Path, suffix: str) -> None:
        path = tmp_path / f"calib{suffix}"
        path.write_text(json.dumps(GOOD))
        assert read_calibration(path) == GOOD

    def test_mapping_doffs_optional(self, tmp_path: Path) -> None:
        path = tmp_path / "calib.yaml"
        path.write_text("fx: 1120\nfy: 1120\ncx: 960\ncy: 540\nbaseline_mm: 63\n")
        calib = read_calibration(path)
        assert calib["doffs"] == 0.0 and isinstance(calib["fx"], float)

    def test_unknown_key_suggests(self, tmp_path: Path) -> None:
        path = tmp_path / "calib.yaml"
        path.write_text("fx: 1\nfy: 1\ncx: 0\ncy: 0\nbaseline: 63\n")
        with pytest.raises(InputError, match="baseline_mm") as info:
            read_calibration(path)
        assert info.value.field == "baseline" and info.value.file == str(path)

    @pytest.mark.parametrize(
        ("suffix", "text", "field"),
        [
            (".yaml", "fx: 1\nfy: 1\ncx: 0\nbaseline_mm: 63\n", "cy"),
            (".yaml", "fx: 1\nfy: 1\ncx: 0\ncy: zero\nbaseline_mm: 63\n", "cy"),
            (".yaml", "fx: 1\nfy: 1\ncx: 0\ncy: 0\nbaseline_mm: -63\n", "baseline_mm"),
            (".yaml", "fx: 1\nfy: 1\ncx: 0\ncy: .nan\nbaseline_mm: 63\n", "cy"),
            (".yaml", "fx: [1\n", None),
            (".json", "[1, 2]", None),
            (".txt", "fx: 1\n", None),
            (".txt", "baseline=63\n", "cam0"),
            (".txt", "cam0=[1 0 2; 0 1 3]\nbaseline=63\n", "cam0"),
            (".txt", "cam0=[1 0 2; 0 1 3; 0 0 1]\nbaseline=6x3\n", "baseline"),
            (".txt", "cam0=[0 0 2; 0 1 3; 0 0 1]\nbaseline=63\n", "fx"),
        ],
    )
    def test_bad_files(self, tmp_path: Path, suffix: str, text: str, field: str | None) -> None:
        path = tmp_path / f"calib{suffix}"
        path.write_text(text)
        with pytest.raises(InputError) as info:
            read_calibration(path)
        assert info.value.field == field and info.value.file == str(path)

    def test_missing_file(self, tmp_path: Path) -> None:
        with pytest.raises(InputError, match="does not exist"):
            read_calibration(tmp_path / "none.txt")


class TestCheckCalibration:
    def test_good_passes_and_is_not_modified(self) -> None:
        calib = dict(GOOD)
        assert check_calibration(calib) is None
        assert calib == GOOD

    @pytest.mark.parametrize(
        ("key", "value"),
        [
            ("fx", 0.0),
            ("fy", -5.0),
            ("baseline_mm", 0),
            ("cx", math.nan),
            ("doffs", math.inf),
            ("cy", "540"),
            ("fx", True),
        ],
    )
    def test_bad_value_names_field(self, key: str, value: object) -> None:
        with pytest.raises(InputError) as info:
            check_calibration({**GOOD, key: value}, file="c.yaml")
        assert info.value.field == key and info.value.file == "c.yaml"
        assert repr(value) in str(info.value)

    def test_missing_key(self) -> None:
        calib = {k: v for k, v in GOOD.items() if k != "doffs"}
        with pytest.raises(InputError) as info:
            check_calibration(calib)
        assert info.value.field == "doffs"

    def test_negative_principal_point_allowed(self) -> None:
        check_calibration({**GOOD, "cx": -3.0, "doffs": -10.0})


class TestCheckPair:
    def test_same_size_passes(self) -> None:
        check_pair(_rgb(), _rgb(seed=1))
        check_pair(_rgb()[..., 0], _rgb(seed=1)[..., 0])

    def test_size_mismatch_names_files_and_sizes(self) -> None:
        with pytest.raises(InputError) as info:
            check_pair(_rgb(12, 17), _rgb(12, 18), left_file="l.png", right_file="r.png")
        message = str(info.value)
        assert "l.png" in message and "r.png" in message
        assert "17x12" in message and "18x12" in message

    def test_channel_mismatch(self) -> None:
        with pytest.raises(InputError, match="1 channel"):
            check_pair(_rgb(), _rgb()[..., 0])


def _shifted_pair(
    shift: int, *, height: int = 48, width: int = 160
) -> tuple[np.ndarray, np.ndarray]:
    """Textured left image and the right view of a plane at disparity ``shift``."""
    rng = np.random.default_rng(3)
    texture = rng.integers(0, 256, (height, width + shift, 3), dtype=np.uint8)
    texture = cv2.GaussianBlur(texture, (3, 3), 0)
    # A left pixel at x shows what the right camera sees at x - shift.
    return texture[:, :width].copy(), texture[:, shift:].copy()


class TestSgbmDisparity:
    @pytest.mark.parametrize("mode", ["sgbm", "hh", "sgbm_3way", "hh4"])
    def test_recovers_constant_shift(self, mode: str) -> None:
        left, right = _shifted_pair(10)
        disparity = sgbm_disparity(left, right, num_disparities=32, mode=mode)
        assert disparity.dtype == np.float32 and disparity.shape == left.shape[:2]
        valid = disparity[np.isfinite(disparity)]
        assert valid.size > 0.5 * disparity.size
        assert np.mean(np.abs(valid - 10) < 0.5) > 0.95

    def test_border_band_and_range_are_nan(self) -> None:
        left, right = _shifted_pair(10)
        disparity = sgbm_disparity(left, right, min_disparity=4, num_disparities=16)
        assert np.isnan(disparity[:, : 4 + 16]).all()
        finite = disparity[np.isfinite(disparity)]
        assert finite.min() >= 4 and finite.max() < 20

    @pytest.mark.parametrize("downscale", [2, 4])
    def test_downscale_recovers_full_resolution_shift(self, downscale: int) -> None:
        left, right = _shifted_pair(12, height=50, width=163)
        disparity = sgbm_disparity(left, right, num_disparities=48, downscale=downscale)
        assert disparity.shape == (50, 163)
        valid = disparity[np.isfinite(disparity)]
        assert np.mean(np.abs(valid - 12) < downscale / 2) > 0.9
        # Matching at 1/s over ceil(48/s) -> 16 disparities leaves a band of 16 s px.
        assert np.isnan(disparity[:, : 16 * downscale]).all()

    def test_gray_input_and_inputs_unchanged(self) -> None:
        left, right = _shifted_pair(10)
        gray_left, gray_right = left[..., 0].copy(), right[..., 0].copy()
        before = gray_left.copy(), gray_right.copy()
        disparity = sgbm_disparity(gray_left, gray_right, num_disparities=16)
        np.testing.assert_array_equal(gray_left, before[0])
        np.testing.assert_array_equal(gray_right, before[1])
        assert np.nanmedian(disparity) == pytest.approx(10, abs=0.25)

    def test_matches_motorcycle_ground_truth(self) -> None:
        data = read_motorcycle()
        disparity = sgbm_disparity(data["left"], data["right"], num_disparities=64, downscale=2)
        both = np.isfinite(disparity) & np.isfinite(data["gt_disparity"])
        error = np.abs(disparity[both] - data["gt_disparity"][both])
        assert both.mean() > 0.7 and np.median(error) < 1.0

    @pytest.mark.parametrize(("width", "downscale"), [(16, 1), (20, 4), (8, 2)])
    def test_too_narrow_for_range_is_input_error(self, width: int, downscale: int) -> None:
        left, right = _shifted_pair(4, width=width)
        with pytest.raises(InputError, match="too narrow") as info:
            sgbm_disparity(left, right, num_disparities=16, downscale=downscale)
        assert info.value.field == "num_disparities"

    def test_narrow_but_sufficient_image(self) -> None:
        left, right = _shifted_pair(4, width=17)
        assert sgbm_disparity(left, right, num_disparities=16).shape == (48, 17)

    def test_size_mismatch_is_input_error(self) -> None:
        left, right = _shifted_pair(10)
        with pytest.raises(InputError):
            sgbm_disparity(left, right[:, :-1])

    @pytest.mark.parametrize(
        ("option", "value"),
        [
            ("num_disparities", 0),
            ("num_disparities", 24),
            ("block_size", 4),
            ("block_size", 0),
            ("mode", "bm"),
            ("downscale", 3),
            ("p1", -1),
            ("p2", 10),
            ("pre_filter_cap", 0),
            ("uniqueness_ratio", -1),
            ("speckle_window_size", 1.5),
            ("min_disparity", 0.5),
        ],
    )
    def test_bad_option_raises_value_error(self, option: str, value: object) -> None:
        left, right = _shifted_pair(10)
        kwargs = {option: value}
        if option == "p2":
            kwargs["p1"] = 10
        with pytest.raises(ValueError, match=option):
            sgbm_disparity(left, right, **kwargs)

    def test_non_uint8_image_raises(self) -> None:
        left, right = _shifted_pair(10)
        with pytest.raises(ValueError, match="left"):
            sgbm_disparity(left.astype(np.float32), right)
