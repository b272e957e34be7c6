from __future__ import annotations

import json
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
from pycocotools import mask as coco_mask

from dagpipe.errors import InputError
from stages.io._mask_files import read_masks, write_coco_rle, write_label_png


def _overlapping(count: int = 4, shape: tuple[int, int] = (20, 30), seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).random((count, *shape)) < 0.3


def _disjoint(shape: tuple[int, int] = (20, 30)) -> np.ndarray:
    masks = np.zeros((3, *shape), dtype=bool)
    masks[0, :5] = True
    masks[1, 6:9, 3:] = True
    masks[2, 12:, :4] = True
    return masks


def _compressed(mask: np.ndarray) -> dict:
    rle = coco_mask.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": list(mask.shape), "counts": rle["counts"].decode("ascii")}


def _write_json(path: Path, data: object) -> Path:
    path.write_text(json.dumps(data))
    return path


def _no_partials(directory: Path) -> bool:
    return not any(p.name.endswith(".partial") for p in directory.iterdir())


class TestReadMasks:
    def test_annotation_list_with_default_score(self, tmp_path: Path) -> None:
        masks = _overlapping(2)
        path = _write_json(
            tmp_path / "m.json",
            [
                {"segmentation": _compressed(masks[0]), "score": 0.25},
                {"segmentation": _compressed(masks[1])},
            ],
        )
        read, scores, _ = read_masks(path, default_score=0.5)
        np.testing.assert_array_equal(read, masks)
        np.testing.assert_array_equal(scores, np.float32([0.25, 0.5]))
        assert read.dtype == bool and scores.dtype == np.float32

    def test_uncompressed_counts_are_column_major(self, tmp_path: Path) -> None:
        # Runs alternate background/foreground down the columns of a 2x3 frame.
        segmentation = {"size": [2, 3], "counts": [1, 2, 3]}
        path = _write_json(tmp_path / "m.json", [{"segmentation": segmentation}])
        read, scores, _ = read_masks(path)
        np.testing.assert_array_equal(read[0], [[0, 1, 0], [1, 0, 0]])
        assert scores.tolist() == [1.0]

    def test_compressed_and_uncompressed_agree(self, tmp_path: Path) -> None:
        mask = _overlapping(1, (23, 19), seed=5)[0]
        flat = mask.ravel(order="F")
        bounds = np.concatenate([[0], np.flatnonzero(flat[1:] != flat[:-1]) + 1, [flat.size]])
        runs = ([0] if flat[0] else []) + np.diff(bounds).tolist()
        uncompressed = {"size": [23, 19], "counts": runs}
        path = _write_json(
            tmp_path / "m.json",
            [{"segmentation": uncompressed}, {"segmentation": _compressed(mask)}],
        )
        read, _, _ = read_masks(path)
        np.testing.assert_array_equal(read[0], mask)
        np.testing.assert_array_equal(read[1], mask)

    @pytest.mark.filterwarnings("ignore::DeprecationWarning")
    def test_matches_pycocotools_decode(self, tmp_path: Path) -> None:
        rng = np.random.default_rng(7)
        masks = rng.random((6, 64, 45)) < np.linspace(0.001, 0.9, 6)[:, None, None]
        masks[0], masks[-1] = False, True
        encoded = coco_mask.encode(np.asfortranarray(masks.transpose(1, 2, 0).astype(np.uint8)))
        annotations = [{"segmentation": {"size": r["size"], "counts": r["counts"].decode("ascii")}} for r in encoded]
        read, _, _ = read_masks(_write_json(tmp_path / "m.json", annotations))
        reference = coco_mask.decode(encoded).transpose(2, 0, 1).astype(bool)
        np.testing.assert_array_equal(read, reference)
        np.testing.assert_array_equal(read, masks)

    def test_npz_with_and_without_scores(self, tmp_path: Path) -> None:
        masks = _overlapping()
        np.savez(tmp_path / "a.npz", masks=masks.astype(np.uint8), scores=np.linspace(0, 1, 4))
        np.savez(tmp_path / "b.npz", masks=masks)
        read, scores, _ = read_masks(tmp_path / "a.npz")
        np.testing.assert_array_equal(read, masks)
        np.testing.assert_allclose(scores, np.linspace(0, 1, 4))
        default = read_masks(tmp_path / "b.npz", default_score=0.8)[1]
        assert default.tolist() == pytest.approx([0.8] * 4)

    def test_png_labels_in_increasing_order_with_gaps(self, tmp_path: Path) -> None:
        labels = np.zeros((6, 7), np.uint16)
        labels[0, 0], labels[1, :] = 900, 3
        cv2.imwrite(str(tmp_path / "l.png"), labels)
        read, scores, _ = read_masks(tmp_path / "l.png", image_shape=(6, 7))
        np.testing.assert_array_equal(read, [labels == 3, labels == 900])
        assert scores.tolist() == [1.0, 1.0]

    def test_png_sidecar_scores(self, tmp_path: Path) -> None:
        cv2.imwrite(str(tmp_path / "l.png"), np.array([[0, 1], [2, 2]], np.uint8))
        _write_json(tmp_path / "l.scores.json", [0.9, 0.1])
        assert read_masks(tmp_path / "l.png")[1].tolist() == pytest.approx([0.9, 0.1])
        broken = [("[0.9]", "2 scores"), ("[0.9, 1.1]", r"\[0, 1\]"), ("[0.9,", "JSON")]
        for text, message in broken:
            (tmp_path / "l.scores.json").write_text(text)
            with pytest.raises(InputError, match=message) as info:
                read_masks(tmp_path / "l.png")
            assert info.value.file == str(tmp_path / "l.scores.json")

    @pytest.mark.parametrize("kind", ["json-list", "npz", "png"])
    def test_empty_set_with_known_size(self, tmp_path: Path, kind: str) -> None:
        if kind == "json-list":
            path = _write_json(tmp_path / "m.json", [])
        elif kind == "npz":
            path = tmp_path / "m.npz"
            np.savez(path, masks=np.zeros((0, 5, 6), bool))
        else:
            path = tmp_path / "m.png"
            cv2.imwrite(str(path), np.zeros((5, 6), np.uint8))
        masks, scores, _ = read_masks(path, image_shape=(5, 6))
        assert masks.shape == (0, 5, 6) and masks.dtype == bool and scores.shape == (0,)

    def test_empty_set_of_unknown_size(self, tmp_path: Path) -> None:
        path = _write_json(tmp_path / "m.json", {"annotations": []})
        with pytest.raises(InputError, match="size"):
            read_masks(path)

    def test_size_mismatch_names_both_sizes(self, tmp_path: Path) -> None:
        np.savez(tmp_path / "m.npz", masks=np.zeros((1, 20, 30), bool))
        with pytest.raises(InputError) as info:
            read_masks(tmp_path / "m.npz", image_shape=(21, 30))
        assert "20x30" in str(info.value) and "21x30" in str(info.value)

    def test_annotations_of_different_sizes(self, tmp_path: Path) -> None:
        path = _write_json(
            tmp_path / "m.json",
            [
                {"segmentation": {"size": [2, 2], "counts": [4]}},
                {"segmentation": {"size": [2, 3], "counts": [6]}},
            ],
        )
        with pytest.raises(InputError, match="2x3") as info:
            read_masks(path)
        assert info.value.field == "annotations[1].segmentation"

    @pytest.mark.parametrize(
        "counts",
        ["", "0", "o", "zz", "5220003extra", [1, 2], [3, -1, 4], [6, 1], "P1"],
    )
    def test_broken_rle(self, tmp_path: Path, counts: object) -> None:
        segmentation = {"size": [2, 3], "counts": counts}
        path = _write_json(tmp_path / "m.json", [{"segmentation": segmentation}])
        with pytest.raises(InputError, match="RLE") as info:
            read_masks(path)
        assert info.value.file == str(path) and info.value.field == "annotations[0].segmentation"

    @pytest.mark.parametrize(
        "segmentation",
        [
            [[0, 0, 1, 0, 1, 1]],
            {"size": [2], "counts": [2]},
            {"size": [2, 0], "counts": []},
            "abc",
        ],
    )
    def test_not_rle(self, tmp_path: Path, segmentation: object) -> None:
        path = _write_json(tmp_path / "m.json", [{"segmentation": segmentation}])
        with pytest.raises(InputError):
            read_masks(path)

    @pytest.mark.parametrize("score", [1.5, -0.1, float("nan"), "high", None])
    def test_bad_json_score(self, tmp_path: Path, score: object) -> None:
        path = tmp_path / "m.json"
        annotation = {"segmentation": {"size": [1, 1], "counts": [1]}, "score": score}
        path.write_text(json.dumps([annotation]))
        with pytest.raises(InputError, match="score") as info:
            read_masks(path)
        assert info.value.field == "scores"

    @pytest.mark.parametrize("scores", [[0.5, np.nan], [0.5, 2.0], [0.5]])
    def test_bad_npz_scores(self, tmp_path: Path, scores: list[float]) -> None:
        np.savez(tmp_path / "m.npz", masks=np.zeros((2, 3, 3), bool), scores=np.array(scores))
        with pytest.raises(InputError, match="score"):
            read_masks(tmp_path / "m.npz")

    @pytest.mark.parametrize(
        ("arrays", "message"),
        [
            ({"masks": np.zeros((3, 3), bool)}, "3-D"),
            ({"masks": np.full((1, 3, 3), 2, np.uint8)}, "0 and 1"),
            ({"other": np.zeros((1, 3, 3), bool)}, "no 'masks'"),
        ],
    )
    def test_bad_npz_masks(self, tmp_path: Path, arrays: dict, message: str) -> None:
        np.savez(tmp_path / "m.npz", **arrays)
        with pytest.raises(InputError, match=message) as info:
            read_masks(tmp_path / "m.npz")
        assert info.value.field == "masks"

    @pytest.mark.parametrize(
        ("name", "content", "message"),
        [
            ("m.json", "{broken", "not valid JSON"),
            ("m.json", '{"images": []}', "list of COCO annotations"),
            ("m.json", '{"images": [{}, {}], "annotations": []}', "one image"),
            ("m.json", '{"images": [{"height": 2}], "annotations": []}', "height"),
            ("m.npz", "not a zip", "npz"),
            ("m.png", "not a png", "PNG"),
            ("m.txt", "", "unknown mask file type"),
        ],
    )
    def test_broken_files(self, tmp_path: Path, name: str, content: str, message: str) -> None:
        (tmp_path / name).write_text(content)
        with pytest.raises(InputError, match=message) as info:
            read_masks(tmp_path / name)
        assert info.value.file == str(tmp_path / name)

    def test_colour_png_rejected(self, tmp_path: Path) -> None:
        cv2.imwrite(str(tmp_path / "m.png"), np.zeros((3, 3, 3), np.uint8))
        with pytest.raises(InputError, match="grayscale .* or a palette PNG"):
            read_masks(tmp_path / "m.png")

    def test_missing_file(self, tmp_path: Path) -> None:
        with pytest.raises(InputError, match="does not exist") as info:
            read_masks(tmp_path / "none.json")
        assert info.value.file == str(tmp_path / "none.json")

    @pytest.mark.parametrize(
        ("option", "value"),
        [
            ("default_score", 1.5),
            ("default_score", float("nan")),
            ("image_shape", (0, 5)),
            ("image_shape", (5,)),
        ],
    )
    def test_bad_option(self, tmp_path: Path, option: str, value: object) -> None:
        path = _write_json(tmp_path / "m.json", [])
        with pytest.raises(ValueError, match=option):
            read_masks(path, **{option: value})


class TestWriteCocoRle:
    def test_round_trip_is_exact_with_overlaps(self, tmp_path: Path) -> None:
        masks = _overlapping(5, (37, 41))
        scores = np.float32([0.91, 0.7, 0.123456789, 1.0, 0.0])
        before = masks.copy()
        path = write_coco_rle(tmp_path / "m.json", masks, scores)
        np.testing.assert_array_equal(masks, before)
        read, read_scores, _ = read_masks(path)
        assert (masks.sum(axis=0) > 1).any()
        np.testing.assert_array_equal(read, masks)
        np.testing.assert_array_equal(read_scores, scores)
        segmentation = json.loads(path.read_text())["annotations"][0]["segmentation"]
        assert isinstance(segmentation["counts"], str)
        assert _no_partials(tmp_path)

    def test_empty_set_keeps_size(self, tmp_path: Path) -> None:
        path = write_coco_rle(tmp_path / "m.json", np.zeros((0, 4, 9), bool), np.zeros(0))
        masks, scores, _ = read_masks(path)
        assert masks.shape == (0, 4, 9) and scores.shape == (0,)

    def test_overwrites_existing_file(self, tmp_path: Path) -> None:
        path = tmp_path / "m.json"
        path.write_text("old")
        write_coco_rle(path, _overlapping(1), [0.5])
        assert read_masks(path)[0].shape == (1, 20, 30)
        assert _no_partials(tmp_path)

    @pytest.mark.parametrize(
        ("masks", "scores"),
        [
            (np.zeros((1, 3, 3), np.uint8), [0.5]),
            (np.zeros((3, 3), bool), [0.5]),
            (np.zeros((2, 3, 3), bool), [0.5]),
            (np.zeros((1, 3, 3), bool), [1.5]),
            (np.zeros((1, 3, 3), bool), [np.nan]),
        ],
    )
    def test_bad_arguments(self, tmp_path: Path, masks: np.ndarray, scores: list[float]) -> None:
        with pytest.raises(ValueError):
            write_coco_rle(tmp_path / "m.json", masks, scores)
        assert not any(tmp_path.iterdir())


class TestWriteLabelPng:
    def test_round_trip_exact_for_disjoint_masks(self, tmp_path: Path) -> None:
        masks = _disjoint()
        path = write_label_png(tmp_path / "m.png", masks)
        assert cv2.imread(str(path), cv2.IMREAD_UNCHANGED).dtype == np.uint8
        read, scores, _ = read_masks(path)
        np.testing.assert_array_equal(read, masks)
        assert scores.tolist() == [1.0] * 3
        assert _no_partials(tmp_path)

    def test_scores_sidecar_round_trip(self, tmp_path: Path) -> None:
        scores = np.float32([0.3, 0.75, 0.99])
        path = write_label_png(tmp_path / "m.png", _disjoint(), scores=scores)
        np.testing.assert_array_equal(read_masks(path)[1], scores)

    def test_higher_index_wins_on_overlap(self, tmp_path: Path) -> None:
        masks = np.zeros((2, 4, 4), bool)
        masks[0, :3, :3] = True
        masks[1, 2:, 2:] = True
        read, _, _ = read_masks(write_label_png(tmp_path / "m.png", masks))
        np.testing.assert_array_equal(read[0], masks[0] & ~masks[1])
        np.testing.assert_array_equal(read[1], masks[1])

    def test_sixteen_bit_for_many_masks(self, tmp_path: Path) -> None:
        masks = np.zeros((300, 20, 20), bool)
        masks[np.arange(300), np.arange(300) // 20, np.arange(300) % 20] = True
        path = write_label_png(tmp_path / "m.png", masks)
        assert cv2.imread(str(path), cv2.IMREAD_UNCHANGED).dtype == np.uint16
        np.testing.assert_array_equal(read_masks(path)[0], masks)

    def test_non_bool_masks_rejected(self, tmp_path: Path) -> None:
        with pytest.raises(ValueError, match="bool"):
            write_label_png(tmp_path / "m.png", np.zeros((1, 3, 3), np.int64))


class TestIdsPolygonsPalettes:
    def test_coco_ids_are_read_and_checked(self, tmp_path: Path) -> None:
        masks = _disjoint()
        annotations = [{"id": i, "segmentation": _compressed(m)} for i, m in zip((30, 4, 17), masks)]
        _, _, ids = read_masks(_write_json(tmp_path / "m.json", annotations))
        assert ids.tolist() == [30, 4, 17] and ids.dtype == np.int32
        for bad, message in (([4, 4, 5], "given to two masks"), ([1, "x", 2], "integers"), ([1, -2, 3], "non-negative")):
            for a, i in zip(annotations, bad):
                a["id"] = i
            with pytest.raises(InputError, match=message):
                read_masks(_write_json(tmp_path / "m.json", annotations))
        del annotations[1]["id"]
        with pytest.raises(InputError, match="some annotations have an 'id'") as info:
            read_masks(_write_json(tmp_path / "m.json", annotations))
        assert info.value.field == "annotations[1].id"

    def test_without_ids_masks_are_numbered_from_one(self, tmp_path: Path) -> None:
        np.savez(tmp_path / "m.npz", masks=_disjoint())
        assert read_masks(tmp_path / "m.npz")[2].tolist() == [1, 2, 3]
        np.savez(tmp_path / "m.npz", masks=_disjoint(), ids=np.array([9, 8, 7]))
        assert read_masks(tmp_path / "m.npz")[2].tolist() == [9, 8, 7]

    def test_polygons_are_rasterised_as_coco_does(self, tmp_path: Path) -> None:
        square = [[2.0, 2.0, 12.0, 2.0, 12.0, 8.0, 2.0, 8.0]]
        data = {"images": [{"height": 20, "width": 30}], "annotations": [{"segmentation": square, "id": 5}]}
        masks, _, ids = read_masks(_write_json(tmp_path / "m.json", data))
        with warnings.catch_warnings():  # pycocotools' decode warns under NumPy 2
            warnings.simplefilter("ignore", DeprecationWarning)
            reference = coco_mask.decode(coco_mask.merge(coco_mask.frPyObjects(square, 20, 30))).astype(bool)
        np.testing.assert_array_equal(masks[0], reference)
        assert ids.tolist() == [5] and masks[0].sum() == 60

    def test_polygons_need_a_size_and_numbers(self, tmp_path: Path) -> None:
        square = [[2, 2, 12, 2, 12, 8]]
        with pytest.raises(InputError, match="need the image size"):
            read_masks(_write_json(tmp_path / "m.json", [{"segmentation": square}]))
        assert read_masks(_write_json(tmp_path / "m.json", [{"segmentation": square}]), image_shape=(20, 30))[0].shape == (1, 20, 30)
        with pytest.raises(InputError, match="at least three x, y pairs"):
            read_masks(_write_json(tmp_path / "m.json", [{"segmentation": [[1, 2, 3]]}]), image_shape=(20, 30))

    def test_palette_png_labels_are_its_indices(self, tmp_path: Path, caplog) -> None:
        from PIL import Image

        labels = np.zeros((6, 8), np.uint8)
        labels[1:3, 1:4], labels[4:, 5:], labels[0, 7] = 3, 9, 255
        image = Image.fromarray(labels)
        image.putpalette([c for k in range(256) for c in (k, 255 - k, (7 * k) % 256)])
        image.save(tmp_path / "p.png")
        # 255 beside other labels of an 8-bit image is Pascal VOC's void as often as a mask: refused until the user says which
        with pytest.raises(
            InputError, match=r"label 255 \(1 px\) beside other labels.*ignore_labels: \[0, 255\] to leave it out, or \[0\]"
        ):
            read_masks(tmp_path / "p.png")
        assert read_masks(tmp_path / "p.png", ignore_labels=(0,))[2].tolist() == [3, 9, 255]
        masks, _, ids = read_masks(tmp_path / "p.png", ignore_labels=(0, 255))
        assert ids.tolist() == [3, 9]
        np.testing.assert_array_equal(masks, [labels == 3, labels == 9])

    def test_a_grey_label_image_with_a_void_border_is_not_read_as_a_branch(self, tmp_path: Path) -> None:
        """Pascal VOC's convention in a grayscale PNG: 0 background, objects 1.., 255 around them."""
        labels = np.zeros((20, 30), np.uint8)
        labels[4:10, 4:20] = 255
        labels[5:9, 5:19] = 1
        cv2.imwrite(str(tmp_path / "voc.png"), labels)
        with pytest.raises(InputError, match="Pascal VOC's void") as caught:
            read_masks(tmp_path / "voc.png")
        assert caught.value.field == "ignore_labels" and caught.value.file.endswith("voc.png")
        assert read_masks(tmp_path / "voc.png", ignore_labels=(0, 255))[2].tolist() == [1]
        # the project's own label PNGs never hold an 8-bit 255: id 255 is written in 16 bits
        write_label_png(tmp_path / "own.png", labels[None] == 1, ids=np.array([255]))
        assert read_masks(tmp_path / "own.png")[2].tolist() == [255]
        # a binary mask, 0 and 255 alone, is one object
        cv2.imwrite(str(tmp_path / "binary.png"), np.where(labels == 1, 255, 0).astype(np.uint8))
        assert read_masks(tmp_path / "binary.png")[2].tolist() == [255]
        # named by the field of the config that reads the file
        with pytest.raises(InputError) as caught:
            read_masks(tmp_path / "voc.png", labels_field="truth_ignore_labels")
        assert caught.value.field == "truth_ignore_labels" and "Set truth_ignore_labels: [0, 255]" in str(caught.value)

    def test_writers_keep_ids(self, tmp_path: Path) -> None:
        masks = _disjoint()
        write_coco_rle(tmp_path / "m.json", masks, np.float32([0.9, 0.8, 0.7]), np.array([12, 300, 4]))
        assert read_masks(tmp_path / "m.json")[2].tolist() == [12, 300, 4]
        write_label_png(tmp_path / "m.png", masks, ids=np.array([12, 300, 4]), scores=np.float32([0.9, 0.8, 0.7]))
        read, scores, ids = read_masks(tmp_path / "m.png")
        assert ids.tolist() == [4, 12, 300] and scores.tolist() == pytest.approx([0.7, 0.9, 0.8])
        np.testing.assert_array_equal(read, masks[[2, 0, 1]])
        with pytest.raises(ValueError, match=">= 1"):
            write_label_png(tmp_path / "z.png", masks, ids=np.array([0, 1, 2]))


def _png_declaring(path: Path, width: int, height: int, bit_depth: int = 8) -> Path:
    """A PNG whose header declares ``width`` x ``height`` grey pixels, with a few bytes of data (a bomb's shape)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, bit_depth, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b""))
    return path


class TestSizeBombs:
    """A file whose header declares a huge image is refused from the header, before anything is allocated."""

    def test_a_label_png(self, tmp_path: Path) -> None:
        with pytest.raises(InputError, match=r"60000x60000 px, more than the 200,000,000 pixels") as err:
            read_masks(_png_declaring(tmp_path / "labels.png", 60000, 60000))
        assert err.value.file == str(tmp_path / "labels.png")

    def test_truth_disparity_and_nonocclusion_pngs(self, tmp_path: Path) -> None:
        from stages.io._disparity_files import read_disparity_file, read_nonocc

        with pytest.raises(InputError, match="60000x60000 px") as err:
            read_disparity_file(_png_declaring(tmp_path / "disp.png", 60000, 60000, 16), field="truth_disparity")
        assert err.value.field == "truth_disparity"
        with pytest.raises(InputError, match="60000x60000 px"):
            read_nonocc(_png_declaring(tmp_path / "nocc.png", 60000, 60000), field="truth_nonocc")

    def test_a_coco_file_declaring_a_huge_image(self, tmp_path: Path) -> None:
        rle = {"size": [60000, 60000], "counts": "0"}
        path = tmp_path / "masks.json"
        path.write_text(json.dumps({"images": [{"height": 60000, "width": 60000}], "annotations": [{"segmentation": rle}]}))
        with pytest.raises(InputError, match="declares 60000x60000 px") as err:
            read_masks(path)
        assert err.value.field == "images[0]"

    def test_an_npz_whose_members_declare_gigabytes(self, tmp_path: Path) -> None:
        import io
        import zipfile

        member = io.BytesIO()
        np.lib.format.write_array_header_1_0(member, {"descr": "|b1", "fortran_order": False, "shape": (2000, 60000, 70)})
        member.write(b"\x00" * 1024)  # the data a reader would go on to expand
        path = tmp_path / "masks.npz"
        with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
            archive.writestr("masks.npy", member.getvalue())
        with pytest.raises(InputError, match=r"declares shape \(2000, 60000, 70\) of bool: more than a mask set holds"):
            read_masks(path)
        # a mask of more pixels than an image may have, however few masks
        one = io.BytesIO()
        np.lib.format.write_array_header_1_0(one, {"descr": "|b1", "fortran_order": False, "shape": (1, 60000, 60000)})
        with zipfile.ZipFile(path, "w") as archive:
            archive.writestr("masks.npy", one.getvalue())
        with pytest.raises(InputError, match="more pixels per mask than an input image may have"):
            read_masks(path)
        # a member of another kind first does not hide the bomb after it
        with zipfile.ZipFile(path, "w") as archive:
            archive.writestr("readme.txt", "hello")
            archive.writestr("masks.npy", one.getvalue())
        with pytest.raises(InputError, match="more pixels per mask than an input image may have"):
            read_masks(path)
