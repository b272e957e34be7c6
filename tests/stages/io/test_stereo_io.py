from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from dagpipe.errors import InputError
from stages.disparity._sgbm import sgbm_disparity
from stages.io._calibration import check_calibration, read_calibration
from stages.io._images import check_pair, read_image
from stages.samples._motorcycle import read_motorcycle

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
            "width": 2964.0,
            "height": 1988.0,
            "ndisp": 270.0,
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


def _shifted_pair(shift: int, *, height: int = 48, width: int = 160) -> tuple[np.ndarray, np.ndarray]:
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


KITTI_CALIB = """calib_time: 09-Jan-2012 13:57:47
S_rect_02: 1.242000e+03 3.750000e+02
P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
S_rect_03: 1.242000e+03 3.750000e+02
P_rect_03: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
"""


class TestCalibrationFormatsAndSizes:
    def test_kitti_cam_to_cam(self, tmp_path: Path) -> None:
        path = tmp_path / "000000.txt"
        path.write_text(KITTI_CALIB)
        calib = read_calibration(path)
        assert calib["fx"] == pytest.approx(721.5377) and calib["cx"] == pytest.approx(609.5593) and calib["doffs"] == 0.0
        # t_x = P[0, 3] / f: 0.0622 m for camera 2, -0.4706 m for camera 3
        assert calib["baseline_mm"] == pytest.approx((44.85728 + 339.5242) / 721.5377 * 1000)
        assert (calib["width"], calib["height"]) == (1242.0, 375.0) and calib["ndisp"] == 256.0  # the most KITTI's PNGs hold

    def test_kitti_per_frame_p2_p3(self, tmp_path: Path) -> None:
        lines = [
            line.replace("P_rect_02", "P2").replace("P_rect_03", "P3") for line in KITTI_CALIB.splitlines() if line.startswith("P_rect")
        ]
        path = tmp_path / "calib.txt"
        path.write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n" + "\n".join(lines) + "\n")
        calib = read_calibration(path)
        assert calib["baseline_mm"] == pytest.approx(532.7, abs=0.1) and "width" not in calib

    def test_kitti_bad_matrix(self, tmp_path: Path) -> None:
        path = tmp_path / "calib.txt"
        path.write_text("P_rect_02: 1 2 3\nP_rect_03: 1 2 3\n")
        with pytest.raises(InputError, match="12 numbers") as info:
            read_calibration(path)
        assert info.value.field == "P_rect_02"

    def test_mapping_with_size(self, tmp_path: Path) -> None:
        path = tmp_path / "calib.yaml"
        path.write_text(json.dumps({**GOOD, "width": 1920, "height": 1080}))
        assert read_calibration(path)["width"] == 1920.0
        path.write_text(json.dumps({**GOOD, "width": 1920}))
        with pytest.raises(InputError, match="both 'width' and 'height'"):
            read_calibration(path)

    def test_fit_refuses_another_size_and_scales_on_request(self) -> None:
        from stages.io._calibration import fit_calibration

        full = {**GOOD, "width": 1920.0, "height": 1080.0, "ndisp": 128.0}
        assert fit_calibration(full, (1920, 1080)) == {**GOOD, "ndisp": 128.0}
        with pytest.raises(InputError, match="1920x1080 px images but the images are 960x540 px") as info:
            fit_calibration(full, (960, 540), file="c.txt", field="calibration")
        assert info.value.file == "c.txt" and info.value.field == "calibration"
        half = fit_calibration(full, (960, 540), rescale=True)
        assert half["fx"] == GOOD["fx"] / 2 and half["cy"] == GOOD["cy"] / 2 and half["ndisp"] == 64.0
        assert half["baseline_mm"] == GOOD["baseline_mm"]
        with pytest.raises(InputError, match="aspect ratio"):
            fit_calibration(full, (960, 720), rescale=True)
        with pytest.raises(InputError, match="needs the size"):
            fit_calibration(dict(GOOD), (960, 540), rescale=True)

    @pytest.mark.parametrize("size", [(480, 270), (1280, 720)])  # a 1080p calibration at half size and at 720p
    def test_principal_point_far_from_the_centre_warns(self, caplog, size) -> None:
        from stages.io._calibration import fit_calibration

        with caplog.at_level("WARNING"):
            fit_calibration(dict(GOOD), size)
        assert "principal point" in caplog.text and f"far from the centre of the {size[0]}x{size[1]} images" in caplog.text

    @pytest.mark.parametrize(
        ("key", "value", "message"), [("baseline_mm", 0.063, "give it in millimetres"), ("fx", 3.6, "give it in pixels")]
    )
    def test_unit_mistakes_are_refused(self, key: str, value: float, message: str) -> None:
        from stages.io._calibration import fit_calibration

        with pytest.raises(InputError, match=message) as info:
            fit_calibration({**GOOD, key: value}, (1920, 1080))
        assert info.value.field == key and "check_units: false" in str(info.value)
        fit_calibration({**GOOD, key: value}, (1920, 1080), check_units=False)


class TestPairChecks:
    def test_swapped_pair_has_negative_disparities(self) -> None:
        from stages.disparity._sgbm import disparity_signs

        data = read_motorcycle()
        positive, negative = disparity_signs(data["left"], data["right"], max_disparity=60)
        assert positive > 0.9 and negative < 0.05
        positive, negative = disparity_signs(data["right"], data["left"], max_disparity=60)
        assert negative > 0.9 and positive < 0.05

    def test_disparity_warnings(self) -> None:
        from stages.disparity._sgbm import disparity_warnings

        good = np.full((50, 200), 10.0, np.float32)
        good[:, :32] = np.nan
        assert disparity_warnings(good, search=(0, 32)) == []
        piled = good.copy()
        piled[:, 100:] = 31.5
        (message,) = disparity_warnings(piled, search=(0, 32))
        assert "top of the search range (32 px)" in message and "e.g. to 64" in message
        wide = np.full((50, 200), 10.0, np.float32)
        wide[:, :96] = np.nan
        (message,) = disparity_warnings(wide, search=(0, 96))
        assert "the left 96 px (48%)" in message
        sparse = np.full((50, 200), np.nan, np.float32)
        sparse[:5] = 10.0
        assert any("only 10% of the pixels" in m for m in disparity_warnings(sparse))

    def test_the_highest_disparity_is_the_one_the_matcher_gives_at_every_downscale(self) -> None:
        """SGBM gives no disparity above the top of its search, and reaches it where a scene is nearer than
        the search: below the asked search's end at 1/4 resolution (64 px: the top is 60), above it where
        OpenCV's sixteens of candidates at 1/2 or 1/4 resolution widen the search (48 px: 62 and 60). What the
        widened search finds is kept; the matcher's warning sees a pile at the top."""
        from stages.disparity._sgbm import disparity_warnings, highest_disparity, searched_range, sgbm_disparity

        rng = np.random.default_rng(0)
        texture = cv2.GaussianBlur(rng.uniform(0, 255, (120, 520)).astype(np.uint8), (3, 3), 0)

        def pair(shift: int) -> tuple[np.ndarray, np.ndarray]:
            left, right = (np.stack([texture[:, x : x + 320]] * 3, axis=-1) for x in (100, 100 + shift))
            return left, right

        reached = {}
        for downscale in (1, 2, 4):
            for width in (48, 64):
                values = sgbm_disparity(*pair(80), num_disparities=width, downscale=downscale)  # beyond every search
                highest = highest_disparity(0, width, downscale)
                assert np.nanmax(values) <= highest
                assert np.isnan(values[:, : searched_range(0, width, downscale)[1]]).all()  # the band it leaves
                reached[downscale, width] = float(np.nanmax(values)) == highest
        assert reached[1, 48] and reached[4, 48] and reached[4, 64]
        assert [highest_disparity(0, 48, s) for s in (1, 2, 4)] == [47.0, 62.0, 60.0]
        assert highest_disparity(0, 64, 4) == 60.0 and highest_disparity(-16, 64) == 47.0
        assert searched_range(0, 48, 2) == (0, 64) and searched_range(-16, 64) == (-16, 48)
        for downscale in (2, 4):  # 56 px: beyond the asked 48, inside the 64 searched at 1/2 and 1/4
            values = sgbm_disparity(*pair(56), num_disparities=48, downscale=downscale)
            assert np.mean(np.abs(values[np.isfinite(values)] - 56) < downscale / 2) > 0.99
            assert np.isfinite(values).mean() > 0.7
        piled = np.full((50, 400), 10.0, np.float32)
        piled[:, :64] = np.nan
        piled[:, 200:] = 60.0  # a pile at 1/4 resolution's top, 4 px below the search's end
        assert disparity_warnings(piled, search=(0, 64)) == []
        (message,) = disparity_warnings(piled, search=(0, 64), highest=60.0)
        assert "top of the search range" in message

    def test_the_advice_to_widen_the_range_is_given_only_where_it_helps(self) -> None:
        """Pixels at the top of the range from a pair whose exposures differ, or scattered ones, are not a near
        object: the warning says what would help instead of a wider range."""
        from stages.disparity._sgbm import disparity_warnings

        rng = np.random.default_rng(0)
        left = rng.integers(40, 200, (50, 200, 3)).astype(np.uint8)
        piled = np.full((50, 200), 10.0, np.float32)
        piled[:, :32] = np.nan
        piled[:, 100:] = 31.5
        (message,) = disparity_warnings(piled, search=(0, 32), left=left, right=left)
        assert "raise num_disparities" in message  # same exposure, a region at the top: a near object
        darker = (left * 0.6).astype(np.uint8)
        (message,) = disparity_warnings(piled, search=(0, 32), left=left, right=darker)
        # a region at the top is a near object whatever the exposure: both are said
        assert "raise num_disparities" in message and "0.60x the left's" in message and "equalise the views' exposure" in message
        scattered = np.full((50, 200), 10.0, np.float32)
        scattered[:, :32] = np.nan
        scattered[rng.random((50, 200)) < 0.1] = 31.5
        (message,) = disparity_warnings(scattered, search=(0, 32), left=left, right=left)
        assert "scattered" in message and "raise num_disparities" not in message
        (message,) = disparity_warnings(scattered, search=(0, 32), left=left, right=darker)
        assert "0.60x the left's" in message and "wider range would not help" in message and "raise num_disparities" not in message

    def test_resize_keeps_labels_unmixed(self) -> None:
        from stages.io._images import resize_image, scaled_size

        labels = np.zeros((10, 10), bool)
        labels[:, 5:] = True
        assert scaled_size((500, 741), 0.5) == (250, 370)
        small = resize_image(labels, (5, 5), labels=True)
        assert small.dtype == bool and small[:, 3:].all() and not small[:, :2].any()
        values = np.where(labels, np.float32(np.nan), np.float32(3.0))
        assert set(np.unique(resize_image(values, (5, 5), labels=True)[:, :2])) == {3.0}


def test_a_corrupt_png_is_named_with_the_decoders_words_and_nothing_bare_on_stderr(tmp_path, capfd):
    import cv2
    import numpy as np

    from dagpipe.errors import InputError
    from stages.io._images import read_image

    good = tmp_path / "good.png"
    cv2.imwrite(str(good), np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8))
    broken = tmp_path / "left.png"
    data = bytearray(good.read_bytes())
    for i in range(60, 120):  # inside the image data: libpng's CRC check fails, and libpng says so on stderr itself
        data[i] ^= 0x55
    broken.write_bytes(bytes(data))
    capfd.readouterr()
    with pytest.raises(
        InputError, match=r"cannot decode the PNG: it is broken \(broken PNG file \(bad header checksum in b'IDAT'\)\)"
    ) as err:
        read_image(broken, field="left")
    assert err.value.file == str(broken) and err.value.field == "left"
    assert "libpng" not in capfd.readouterr().err  # said in the error, not printed bare
    # a truncated one too
    broken.write_bytes(good.read_bytes()[: len(good.read_bytes()) // 2])
    with pytest.raises(InputError, match="cannot decode the PNG: it is broken"):
        read_image(broken, field="left")
    assert "libpng" not in capfd.readouterr().err
