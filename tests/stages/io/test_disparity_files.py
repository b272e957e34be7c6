from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from dagpipe.errors import InputError
from stages.io._disparity_files import (
    read_disparity_file,
    read_nonocc,
    read_pfm,
    write_depth_png,
    write_float_tiff,
    write_kitti_png,
    write_pfm,
)


def _disparity() -> np.ndarray:
    values = np.random.default_rng(0).uniform(0.5, 200.0, (7, 9)).astype(np.float32)
    values[2, 3] = values[0, 0] = np.nan
    return values


class TestPfm:
    def test_round_trip_keeps_values_and_unknowns(self, tmp_path: Path) -> None:
        values = _disparity()
        write_pfm(tmp_path / "d.pfm", values)
        stored = read_pfm(tmp_path / "d.pfm")
        assert np.isinf(stored[2, 3]) and np.isinf(stored[0, 0])  # Middlebury's unknown
        np.testing.assert_array_equal(read_disparity_file(tmp_path / "d.pfm", field="d"), values)

    def test_rows_are_stored_bottom_up_little_endian(self, tmp_path: Path) -> None:
        write_pfm(tmp_path / "d.pfm", np.array([[1, 2], [3, 4]], np.float32))
        data = (tmp_path / "d.pfm").read_bytes()
        assert data.startswith(b"Pf\n2 2\n-1\n")
        assert np.frombuffer(data[len(b"Pf\n2 2\n-1\n") :], "<f4").tolist() == [3, 4, 1, 2]

    def test_big_endian_file(self, tmp_path: Path) -> None:
        (tmp_path / "d.pfm").write_bytes(b"Pf\n2 1\n1.0\n" + np.array([5, 6], ">f4").tobytes())
        assert read_pfm(tmp_path / "d.pfm").tolist() == [[5.0, 6.0]]

    @pytest.mark.parametrize(
        ("data", "message"),
        [(b"P6\n2 2\n255\n", "not a PFM"), (b"PF\n1 1\n-1\n" + bytes(12), "three channels"), (b"Pf\n4 4\n-1\n" + bytes(8), "truncated")],
    )
    def test_broken_files(self, tmp_path: Path, data: bytes, message: str) -> None:
        (tmp_path / "d.pfm").write_bytes(data)
        with pytest.raises(InputError, match=message) as info:
            read_pfm(tmp_path / "d.pfm", field="truth_disparity")
        assert info.value.field == "truth_disparity" and info.value.file == str(tmp_path / "d.pfm")


class TestKittiPng:
    def test_round_trip_is_exact_to_a_256th(self, tmp_path: Path) -> None:
        values = _disparity()
        values[1, 1] = 0.001  # kept as the smallest storable disparity, not as 'none'
        write_kitti_png(tmp_path / "d.png", values)
        raw = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint16 and raw[2, 3] == 0 and raw[1, 1] == 1
        read = read_disparity_file(tmp_path / "d.png", field="d")
        assert np.isnan(read[2, 3]) and read[1, 1] == 1 / 256
        values[1, 1] = read[1, 1]
        assert np.nanmax(np.abs(read - values)) <= 1 / 512 + 1e-6

    def test_eight_bit_png_is_refused(self, tmp_path: Path) -> None:
        cv2.imwrite(str(tmp_path / "d.png"), np.zeros((3, 3), np.uint8))
        with pytest.raises(InputError, match="must be 16-bit"):
            read_disparity_file(tmp_path / "d.png", field="truth_disparity")

    def test_unknown_type(self, tmp_path: Path) -> None:
        (tmp_path / "d.exr").write_bytes(b"x")
        with pytest.raises(InputError, match="unknown disparity file type"):
            read_disparity_file(tmp_path / "d.exr", field="truth_disparity")


class TestOtherFiles:
    def test_float_tiff_and_npy(self, tmp_path: Path) -> None:
        values = _disparity()
        write_float_tiff(tmp_path / "d.tiff", values)
        np.save(tmp_path / "d.npy", values)
        for name in ("d.tiff", "d.npy"):
            np.testing.assert_array_equal(read_disparity_file(tmp_path / name, field="d"), values)

    def test_depth_png_in_whole_millimetres(self, tmp_path: Path, caplog) -> None:
        depth = np.array([[1234.4, np.nan], [70000.0, 0.2]], np.float32)
        with caplog.at_level("WARNING"):
            stored = cv2.imread(str(write_depth_png(tmp_path / "z.png", depth)), cv2.IMREAD_UNCHANGED)
        # beyond 65535 mm is written as invalid, not as a valid-looking 65535
        assert stored.dtype == np.uint16 and stored.tolist() == [[1234, 0], [0, 1]]
        assert "1 pixels have depths (mm) beyond 65535" in caplog.text
        caplog.clear()
        many = np.full((20, 20), 1500.0, np.float32)
        many[0, 0] = 70000.0  # one far pixel in 400: written invalid without a warning
        with caplog.at_level("WARNING"):
            write_depth_png(tmp_path / "z.png", many)
        assert caplog.text == ""

    def test_kitti_png_refuses_to_clip(self, tmp_path: Path, caplog) -> None:
        with caplog.at_level("WARNING"):
            write_kitti_png(tmp_path / "d.png", np.array([[300.0, 10.0]], np.float32))
        assert cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED).tolist() == [[0, 2560]] and "beyond 255.996" in caplog.text

    def test_nonocc_masks(self, tmp_path: Path) -> None:
        cv2.imwrite(str(tmp_path / "mask0nocc.png"), np.array([[255, 128, 0]], np.uint8))
        assert read_nonocc(tmp_path / "mask0nocc.png", field="n").tolist() == [[True, False, False]]
        cv2.imwrite(str(tmp_path / "noc.png"), np.array([[0, 300]], np.uint16))
        assert read_nonocc(tmp_path / "noc.png", field="n").tolist() == [[False, True]]
        cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((2, 2, 3), np.uint8))
        with pytest.raises(InputError, match="one-channel PNG"):
            read_nonocc(tmp_path / "rgb.png", field="truth_nonocc")

    def test_nonocc_palette_and_one_bit_masks_read_as_the_masks_reader_reads_them(self, tmp_path: Path) -> None:
        from PIL import Image

        truth = np.array([[1, 0, 1], [0, 1, 1]], np.uint8)
        palette = Image.fromarray(truth, mode="P")
        palette.putpalette([0, 0, 0, 255, 255, 255])
        palette.save(tmp_path / "palette.png", bits=1)
        Image.fromarray(truth.astype(bool)).save(tmp_path / "one_bit.png")
        cv2.imwrite(str(tmp_path / "ones.png"), truth)
        for name in ("palette.png", "one_bit.png", "ones.png"):
            assert read_nonocc(tmp_path / name, field="truth_nonocc").tolist() == truth.astype(bool).tolist(), name
