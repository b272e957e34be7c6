from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import skimage.data

from stages.io._calibration import check_calibration
from stages.io._mask_files import read_masks
from stages.samples._motorcycle import (
    MOTORCYCLE_CALIBRATION,
    MOTORCYCLE_MASKS,
    derive_motorcycle_masks,
    read_motorcycle,
    write_motorcycle_masks,
)


@pytest.fixture(scope="module")
def motorcycle() -> dict:
    return read_motorcycle()


@pytest.fixture(scope="module")
def derived(motorcycle: dict) -> tuple[np.ndarray, np.ndarray]:
    return derive_motorcycle_masks(motorcycle["gt_disparity"], motorcycle["left"])[:2]


def _scene() -> tuple[np.ndarray, np.ndarray]:
    """A wall at disparity 10 with a box at disparity 30 in front of it."""
    disparity = np.full((80, 100), 10.0, np.float32)
    disparity[20:50, 30:70] = 30.0
    image = np.full((80, 100, 3), 90, np.uint8)
    image[20:50, 30:70] = (200, 40, 40)
    return disparity, image


class TestReadMotorcycle:
    def test_arrays(self, motorcycle: dict) -> None:
        assert motorcycle["left"].shape == motorcycle["right"].shape == (500, 741, 3)
        assert motorcycle["left"].dtype == motorcycle["right"].dtype == np.uint8
        assert motorcycle["gt_disparity"].shape == (500, 741)
        assert motorcycle["gt_disparity"].dtype == np.float32

    def test_calibration_values(self, motorcycle: dict) -> None:
        assert motorcycle["calibration"] == {
            "fx": 994.978,
            "fy": 994.978,
            "cx": 311.193,
            "cy": 254.877,
            "baseline_mm": 193.001,
            "doffs": 31.086,
        }
        check_calibration(motorcycle["calibration"])

    def test_calibration_is_a_copy(self) -> None:
        read_motorcycle()["calibration"]["fx"] = 1.0
        assert MOTORCYCLE_CALIBRATION["fx"] == 994.978

    def test_ground_truth_inf_becomes_nan(self, motorcycle: dict) -> None:
        raw = skimage.data.stereo_motorcycle()[2]
        gt = motorcycle["gt_disparity"]
        assert np.isinf(raw).any() and not np.isinf(gt).any()
        np.testing.assert_array_equal(np.isnan(gt), ~np.isfinite(raw))
        np.testing.assert_array_equal(gt[np.isfinite(raw)], raw[np.isfinite(raw)])

    def test_ground_truth_is_consistent_with_calibration(self, motorcycle: dict) -> None:
        # Z = f B / (d + doffs) puts the scene about 2.5 to 7 m away.
        calib = motorcycle["calibration"]
        disparity = motorcycle["gt_disparity"] + calib["doffs"]
        depth_m = calib["fx"] * calib["baseline_mm"] / disparity / 1000
        assert 2.0 < np.nanmin(depth_m) and np.nanmax(depth_m) < 7.0


class TestDeriveMotorcycleMasks:
    def test_shapes_and_scores(self, derived: tuple[np.ndarray, np.ndarray]) -> None:
        masks, scores = derived
        assert masks.shape == (6, 500, 741) and masks.dtype == bool
        assert scores.shape == (6,) and scores.dtype == np.float32
        assert np.sum(scores < 0.7) == 1
        assert np.all((scores[scores >= 0.7] >= 0.75) & (scores[scores >= 0.7] <= 0.98))

    def test_every_mask_is_contaminated(self, motorcycle: dict, derived: tuple[np.ndarray, np.ndarray]) -> None:
        gt = motorcycle["gt_disparity"]
        for mask in derived[0]:
            values = gt[mask]
            far = np.abs(values - np.nanmedian(values)) > 3.0
            assert far.sum() > 50

    def test_masks_avoid_the_floor(self, derived: tuple[np.ndarray, np.ndarray]) -> None:
        # The bottom rows of the frame show only floor.
        assert not derived[0][:, 480:].any()

    def test_grown_masks_overlap(self, derived: tuple[np.ndarray, np.ndarray]) -> None:
        assert (derived[0].sum(axis=0) > 1).any()

    def test_deterministic_for_a_seed(self, motorcycle: dict, derived: tuple) -> None:
        again = derive_motorcycle_masks(motorcycle["gt_disparity"], motorcycle["left"])[:2]
        np.testing.assert_array_equal(again[0], derived[0])
        np.testing.assert_array_equal(again[1], derived[1])
        other = derive_motorcycle_masks(motorcycle["gt_disparity"], motorcycle["left"], seed=1)[:2]
        np.testing.assert_array_equal(other[0], derived[0])
        assert not np.array_equal(other[1], derived[1])
        assert np.argmin(other[1]) == np.argmin(derived[1])

    def test_box_in_front_of_wall(self) -> None:
        disparity, image = _scene()
        before = disparity.copy(), image.copy()
        masks, scores, _ = derive_motorcycle_masks(disparity, image, n_masks=3, grow_px=3)
        np.testing.assert_array_equal(disparity, before[0])
        np.testing.assert_array_equal(image, before[1])
        # The wall (largest) and the box: nothing else exists.
        assert masks.shape == (2, 80, 100)
        box = masks[1]
        assert box[22:48, 32:68].all()
        grown_box = np.zeros_like(box)
        grown_box[17:53, 27:73] = True
        assert not (box & ~grown_box).any()
        # Grown sideways past the box edge onto the wall: contamination.
        assert box[35, 28] and box[35, 71] and disparity[35, 28] == 10.0
        assert np.sum(scores < 0.7) == 1

    def test_unknown_disparity_is_never_a_seed(self) -> None:
        disparity, image = _scene()
        disparity[55:75, 5:25] = np.nan
        masks, _, _ = derive_motorcycle_masks(disparity, image, grow_px=3)
        assert masks.shape[0] == 2
        assert not masks[:, 59:71, 9:21].any()

    @pytest.mark.parametrize(
        ("option", "value"),
        [
            ("n_masks", 0),
            ("grow_px", 0),
            ("seed", -1),
            ("layer_px", 0.0),
            ("jump_px", float("nan")),
            ("max_slope", -1.0),
            ("clean_px", 1.5),
            ("min_standout", 1.5),
        ],
    )
    def test_bad_option(self, option: str, value: object) -> None:
        disparity, image = _scene()
        with pytest.raises(ValueError, match=option):
            derive_motorcycle_masks(disparity, image, **{option: value})

    def test_image_must_match(self) -> None:
        disparity, image = _scene()
        with pytest.raises(ValueError, match="image"):
            derive_motorcycle_masks(disparity, image[:-1])


class TestWriteMotorcycleMasks:
    def test_shipped_file_matches_recipe(self, derived: tuple[np.ndarray, np.ndarray]) -> None:
        masks, scores, ids = read_masks(MOTORCYCLE_MASKS, image_shape=(500, 741))
        assert ids.tolist() == list(range(1, len(masks) + 1))  # the ids the motorcycle sample gives its masks
        np.testing.assert_array_equal(masks, derived[0])
        np.testing.assert_array_equal(scores, derived[1])
        assert MOTORCYCLE_MASKS.stat().st_size < 300_000

    def test_regenerates_identical_file(self, tmp_path: Path) -> None:
        path = write_motorcycle_masks(tmp_path / "masks.json")
        assert path.read_bytes() == MOTORCYCLE_MASKS.read_bytes()


class TestTruth:
    def test_truth_is_the_ungrown_object_inside_its_mask(self, motorcycle):
        masks, _, truth = derive_motorcycle_masks(motorcycle["gt_disparity"], motorcycle["left"])
        assert truth.shape == masks.shape
        assert not (truth & ~masks).any()
        assert all(0 < t.sum() < m.sum() for t, m in zip(truth, masks))
