"""The SAM3 backend of the segment node, on tiny randomly initialised SAM3 models."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

import dagpipe  # noqa: E402
from dagpipe.errors import InputError  # noqa: E402
from stages.io._mask_files import read_masks, write_coco_rle, write_label_png  # noqa: E402
from stages.masks.sam3 import Sam3SegmentConfig, _pixel_values, _preprocessing, sam3  # noqa: E402
from stages.types import Calibration, StereoPair  # noqa: E402

ROOT = Path(__file__).resolve().parents[3]
GRAPH = ROOT / "graphs" / "v6_sam3.yaml"
QUERIES = 8
# Zeroed projections with bias 2 give a query logit 4*32/sqrt(32) > 12, clamped to 12;
# the presence logit is clamped to +-10.
SCORE_YES = float(torch.sigmoid(torch.tensor(12.0)) * torch.sigmoid(torch.tensor(10.0)))
SCORE_NONE = float(torch.sigmoid(torch.tensor(12.0)) * torch.sigmoid(torch.tensor(-10.0)))


def _tokenizer(folder: Path):
    """A byte-level CLIP tokenizer with no merges: one token per character."""
    from tokenizers.pre_tokenizers import ByteLevel
    from transformers import CLIPTokenizer

    chars = sorted(ByteLevel.alphabet())
    vocab = {c: i for i, c in enumerate(chars)}
    vocab.update({c + "</w>": len(chars) + i for i, c in enumerate(chars)})
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    return CLIPTokenizer(str(folder / "vocab.json"), str(folder / "merges.txt")), len(vocab)


def _tiny_sam3(folder: Path, presence_bias: float) -> Path:
    from transformers import Sam3Config, Sam3Model

    folder.mkdir()
    tokenizer, vocab_size = _tokenizer(folder)
    small = {"hidden_size": 32, "num_attention_heads": 2, "intermediate_size": 64}
    config = Sam3Config(
        vision_config={
            "backbone_config": {
                "model_type": "sam3_vit_model",
                **small,
                "num_hidden_layers": 2,
                "image_size": 128,
                "patch_size": 16,
                "window_size": 4,
                "global_attn_indexes": [1],
                "pretrain_image_size": 128,
            },
            "fpn_hidden_size": 32,
            "backbone_feature_sizes": [[32, 32], [16, 16], [8, 8]],
        },
        text_config={
            **small,
            "vocab_size": vocab_size,
            "projection_dim": 32,
            "num_hidden_layers": 1,
            "max_position_embeddings": 32,
            "bos_token_id": vocab_size - 2,
            "eos_token_id": vocab_size - 1,
            "pad_token_id": vocab_size - 1,
        },
        geometry_encoder_config={**small, "num_layers": 1},
        detr_encoder_config={**small, "num_layers": 1},
        detr_decoder_config={**small, "num_layers": 1, "num_queries": QUERIES},
        mask_decoder_config={"hidden_size": 32, "num_attention_heads": 2},
    )
    torch.manual_seed(0)
    model = Sam3Model(config).eval()
    scoring = model.dot_product_scoring
    presence = model.detr_decoder.presence_head.layer3
    with torch.no_grad():
        for layer in (scoring.query_proj, scoring.text_proj):
            layer.weight.zero_()
            layer.bias.fill_(2.0)
        presence.weight.zero_()
        presence.bias.fill_(presence_bias)
    model.save_pretrained(folder)
    tokenizer.save_pretrained(folder)
    for name in ("vocab.json", "merges.txt"):
        (folder / name).unlink(missing_ok=True)
    return folder


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, Path]:
    torch.set_num_threads(1)
    folder = tmp_path_factory.mktemp("sam3")
    other = folder / "not_sam3"
    other.mkdir()
    (other / "config.json").write_text(json.dumps({"model_type": "clip_text_model"}))
    (folder / "empty").mkdir()
    return {
        "yes": _tiny_sam3(folder / "yes", 50.0),
        "none": _tiny_sam3(folder / "none", -50.0),
        "not_sam3": other,
        "empty": folder / "empty",
    }


@pytest.fixture(scope="module")
def stereo() -> StereoPair:
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (45, 70, 3), dtype=np.uint8)
    return StereoPair(left, left.copy(), Calibration(100.0, 100.0, 35.0, 22.0, 50.0))


@pytest.mark.slow
class TestSam3Stage:
    @pytest.mark.slow
    def test_confident_model_keeps_every_query_at_full_resolution(self, models, stereo):
        left = stereo.left.copy()
        result = sam3(Sam3SegmentConfig(model_path=str(models["yes"]), device="cpu"), stereo)
        assert result.masks.shape == (QUERIES, 45, 70) and result.masks.dtype == bool
        assert result.scores.dtype == np.float32 and result.ids.dtype == np.int32
        np.testing.assert_allclose(result.scores, SCORE_YES, rtol=1e-6)
        np.testing.assert_array_equal(result.ids, np.arange(1, QUERIES + 1))
        assert result.prompt == "tree branch"
        assert result.masks.any(axis=(1, 2)).all() and not result.masks.all(axis=(1, 2)).any()
        np.testing.assert_array_equal(stereo.left, left)

    def test_mask_threshold_orders_masks(self, models, stereo):
        loose = sam3(Sam3SegmentConfig(model_path=str(models["yes"]), mask_threshold=0.2), stereo)
        strict = sam3(Sam3SegmentConfig(model_path=str(models["yes"]), mask_threshold=0.8), stereo)
        assert (strict.masks <= loose.masks).all() and strict.masks.sum() < loose.masks.sum()

    def test_absent_concept_gives_an_empty_set_with_a_warning(self, models, stereo, caplog):
        with caplog.at_level("WARNING", logger="stages.masks.sam3"):
            result = sam3(Sam3SegmentConfig(model_path=str(models["none"])), stereo)
        assert result.masks.shape == (0, 45, 70) and result.scores.shape == (0,) and result.ids.shape == (0,)
        assert "no mask" in caplog.text

    def test_threshold_zero_leaves_filtering_to_score_filter(self, models, stereo):
        result = sam3(Sam3SegmentConfig(model_path=str(models["none"]), score_threshold=0.0), stereo)
        assert len(result) == QUERIES
        np.testing.assert_allclose(result.scores, SCORE_NONE, rtol=1e-4)

    def test_several_prompts_are_merged(self, models, stereo):
        one = sam3(Sam3SegmentConfig(model_path=str(models["yes"]), prompt="twig"), stereo)
        both = sam3(Sam3SegmentConfig(model_path=str(models["yes"]), prompt=["tree branch", "twig"]), stereo)
        assert len(both) == 2 * QUERIES and both.prompt == "tree branch, twig"
        np.testing.assert_array_equal(both.ids, np.arange(1, 2 * QUERIES + 1))
        np.testing.assert_array_equal(both.masks[QUERIES:], one.masks)

    @pytest.mark.parametrize("name", ["empty", "not_sam3"])
    def test_bad_model_path(self, models, stereo, name):
        with pytest.raises(InputError) as info:
            sam3(Sam3SegmentConfig(model_path=str(models[name])), stereo)
        assert info.value.field == "model_path" and info.value.file == str(models[name])

    def test_missing_model_path(self, stereo, tmp_path):
        with pytest.raises(InputError) as info:
            sam3(Sam3SegmentConfig(model_path=str(tmp_path / "nope")), stereo)
        assert info.value.field == "model_path" and "nope" in info.value.file
        with pytest.raises(InputError) as info:
            sam3(Sam3SegmentConfig(), stereo)
        assert info.value.field == "model_path"

    def test_bad_options(self):
        for options in ({"prompt": ""}, {"prompt": []}, {"score_threshold": 1.5}, {"mask_threshold": -0.1}, {"device": "tpu"}):
            with pytest.raises(ValueError, match=next(iter(options))):
                Sam3SegmentConfig(**options)

    def test_masks_round_trip_through_files(self, models, stereo, tmp_path):
        result = sam3(Sam3SegmentConfig(model_path=str(models["yes"])), stereo)
        write_coco_rle(tmp_path / "m.json", result.masks, result.scores)
        masks, scores, _ = read_masks(tmp_path / "m.json", image_shape=stereo.shape)
        np.testing.assert_array_equal(masks, result.masks)
        np.testing.assert_array_equal(scores, result.scores)
        # A label image holds one mask per pixel: give each pixel to its first mask.
        first = np.argmax(result.masks, axis=0)
        disjoint = result.masks & (np.arange(len(result))[:, None, None] == first)
        disjoint = disjoint[disjoint.any(axis=(1, 2))]
        write_label_png(tmp_path / "m.png", disjoint)
        masks, _, _ = read_masks(tmp_path / "m.png", image_shape=stereo.shape)
        np.testing.assert_array_equal(masks, disjoint)


class TestPixelValues:
    def test_size_and_normalisation(self):
        image = np.zeros((5, 9, 3), dtype=np.uint8)
        image[..., 0] = 255
        pixels = _pixel_values(image, (16, 12), (0.5, 0.5, 0.5), (0.25, 0.5, 0.5), "cpu")
        assert pixels.shape == (1, 3, 16, 12) and pixels.dtype == torch.float32
        np.testing.assert_allclose(pixels[0, 0].numpy(), 2.0, rtol=1e-6)
        np.testing.assert_allclose(pixels[0, 1:].numpy(), -1.0, rtol=1e-6)


class TestPreprocessing:
    def test_from_the_preprocessor_config_else_the_model(self, models, tmp_path):
        from transformers import AutoConfig

        config = AutoConfig.from_pretrained(models["yes"], local_files_only=True)
        assert _preprocessing(str(models["yes"]), config) == ((128, 128), (0.5, 0.5, 0.5), (0.5, 0.5, 0.5))
        pre = {"size": {"height": 64, "width": 96}, "image_mean": [0.4, 0.5, 0.6], "image_std": [0.2, 0.3, 0.4]}
        (tmp_path / "preprocessor_config.json").write_text(json.dumps(pre))
        assert _preprocessing(str(tmp_path), config) == ((64, 96), (0.4, 0.5, 0.6), (0.2, 0.3, 0.4))
        (tmp_path / "preprocessor_config.json").write_text("{broken")
        with pytest.raises(InputError) as info:
            _preprocessing(str(tmp_path), config)
        assert info.value.field == "model_path"


class TestGraph:
    @pytest.mark.slow
    def test_v6_sam3_runs_end_to_end_with_both_models(self, models, tmp_path):
        cache = tmp_path / "cache"
        for name in ("yes", "none"):
            graph = dagpipe.load_graph(GRAPH, {"segment.model_path": str(models[name]), "stereo.scale": 0.1})
            result = dagpipe.run(graph, cache=cache)
            segment = result.output("segment")
            if name == "yes":
                assert len(segment) == QUERIES and (segment.scores > 0.7).all()
                assert result.metrics["branches_in"] == QUERIES
            else:
                assert len(segment) == 0 and result.metrics["branches_in"] == 0
                assert result.status["stereo"] == "cached" and result.status["segment"] == "ran"


def test_importing_the_stage_does_not_import_torch():
    code = "import sys, stages.masks.sam3; assert 'torch' not in sys.modules and 'transformers' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)
