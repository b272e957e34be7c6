"""Reliability: bad inputs, killed runs, concurrent runs and corrupted caches.

Every bad input exits with status 2 (1 for a failure inside a stage), names
what is wrong and where, prints no traceback, and leaves the cache byte for
byte as it was.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from dagpipe.cli import main

ROOT = Path(__file__).resolve().parents[1]
V1 = ROOT / "graphs" / "v1.yaml"

GRAPH = f"""
extends: {V1}
name: files
nodes:
  stereo: {{stage: stereo_files, config: {{left: left.png, right: right.png, calibration: calib.yaml}}}}
  disparity: {{config: {{num_disparities: 16, speckle_window_size: 0}}}}
  segment: {{stage: masks_from_file, inputs: {{stereo: stereo.pair}}, config: {{path: masks.npz}}}}
"""


def make_inputs(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(7)
    texture = cv2.resize(rng.integers(0, 255, (30, 40, 3), dtype=np.uint8), (160, 120), interpolation=cv2.INTER_NEAREST)
    texture = cv2.GaussianBlur(texture, (3, 3), 0)
    cv2.imwrite(str(folder / "left.png"), texture)
    cv2.imwrite(str(folder / "right.png"), np.roll(texture, -4, axis=1))
    (folder / "calib.yaml").write_text("fx: 500\nfy: 500\ncx: 80\ncy: 60\nbaseline_mm: 60\n")
    masks = np.zeros((2, 120, 160), bool)
    masks[0, 30:60, 40:120] = True
    masks[1, 70:100, 30:130] = True
    np.savez(folder / "masks.npz", masks=masks, scores=np.array([0.9, 0.8]))
    (folder / "graph.yaml").write_text(GRAPH)
    return folder / "graph.yaml"


def snapshot(cache: Path) -> dict[str, str]:
    return {
        str(p.relative_to(cache)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(cache.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def warm(tmp_path_factory):
    base = tmp_path_factory.mktemp("warm")
    graph = make_inputs(base / "inputs")
    cache = base / "cache"
    assert main(["run", str(graph), "--cache", str(cache), "-q", "--out", str(base / "out")]) == 0
    return base / "inputs", cache


def _write_gray(folder: Path) -> list[str]:
    image = cv2.imread(str(folder / "left.png"))
    cv2.imwrite(str(folder / "left.png"), cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
    return []


def _replace(name: str, text: str):
    def mutate(folder: Path) -> list[str]:
        (folder / name).write_text(text)
        return []

    return mutate


def _graph(text: str):
    return _replace("graph.yaml", text)


def _npz(**arrays):
    def mutate(folder: Path) -> list[str]:
        np.savez(folder / "masks.npz", **arrays)
        return []

    return mutate


def _sets(*items: str):
    def mutate(folder: Path) -> list[str]:
        return [arg for item in items for arg in ("--set", item)]

    return mutate


def _left_dir(folder: Path) -> list[str]:
    (folder / "left.png").unlink()
    (folder / "left.png").mkdir()
    return []


def _right_size(folder: Path) -> list[str]:
    image = cv2.imread(str(folder / "right.png"))
    cv2.imwrite(str(folder / "right.png"), image[:100])
    return []


def _flat_pair(folder: Path) -> list[str]:
    flat = np.full((120, 160, 3), 128, np.uint8)
    cv2.imwrite(str(folder / "left.png"), flat)
    cv2.imwrite(str(folder / "right.png"), flat)
    return []


def _masks_json(text: str):
    def mutate(folder: Path) -> list[str]:
        (folder / "masks.json").write_text(text)
        return ["--set", f"segment.path={folder / 'masks.json'}"]

    return mutate


BAD = {
    "missing left file": (lambda f: (f / "left.png").unlink() or [], 2, ["node 'stereo'", "field 'left'", "left.png"]),
    "left is a directory": (_left_dir, 2, ["node 'stereo'", "left"]),
    "left is not an image": (_replace("left.png", "hello"), 2, ["field 'left'", "not an image"]),
    "left/right size mismatch": (_right_size, 2, ["node 'stereo'", "differ"]),
    "grayscale vs colour": (_write_gray, 2, ["field 'left'", "grayscale"]),
    "non-positive focal length": (_replace("calib.yaml", "fx: 0\nfy: 500\ncx: 80\ncy: 60\nbaseline_mm: 60\n"), 2, ["node 'stereo'", "'fx'", "calib.yaml"]),
    "non-positive baseline": (_sets("stereo.calibration=null", "stereo.fx=500", "stereo.cx=80", "stereo.cy=60", "stereo.baseline_mm=0"), 2, ["node 'stereo'", "field 'baseline_mm'"]),
    "NaN calibration": (_replace("calib.yaml", "fx: .nan\nfy: 500\ncx: 80\ncy: 60\nbaseline_mm: 60\n"), 2, ["'fx'", "finite"]),
    "calibration missing a key": (_replace("calib.yaml", "fx: 500\nfy: 500\ncx: 80\nbaseline_mm: 60\n"), 2, ["'cy'", "calib.yaml"]),
    "disparity all invalid": (_flat_pair, 2, ["node 'depth'", "no valid pixel"]),
    "masks of the wrong size": (_npz(masks=np.ones((1, 100, 160), bool)), 2, ["node 'segment'", "masks.npz"]),
    "empty mask set": (_npz(masks=np.zeros((0, 120, 160), bool)), 2, ["node 'segment'", "no mask"]),
    "masks not 3-D": (_npz(masks=np.ones((120, 160), bool)), 2, ["node 'segment'", "masks.npz"]),
    "scores out of [0, 1]": (_npz(masks=np.ones((1, 120, 160), bool), scores=np.array([1.5])), 2, ["node 'segment'", "score"]),
    "broken RLE": (_masks_json('[{"segmentation": {"size": [120, 160], "counts": "!!garbage"}, "score": 0.9}]'), 2, ["node 'segment'", "masks.json"]),
    "broken masks JSON": (_masks_json("{not json"), 2, ["node 'segment'", "masks.json"]),
    "missing masks file": (_sets("segment.path=nowhere.npz"), 2, ["node 'segment'", "field 'path'", "nowhere.npz"]),
    "invalid YAML": (_graph("nodes:\n  a: [unclosed\n"), 2, ["graph.yaml", "invalid YAML"]),
    "python tag in YAML": (_graph("nodes: !!python/object/apply:os.system ['echo hi']\n"), 2, ["graph.yaml", "tags"]),
    "unknown stage": (_graph(GRAPH + "  extra: {stage: no_such_stage}\n"), 2, ["node 'extra'", "unknown stage"]),
    "unknown port": (_graph(GRAPH + "  depth: {inputs: {disparty: disparity}}\n"), 2, ["node 'depth'", "inputs.disparty", "did you mean 'disparity'"]),
    "misspelled config field": (_graph(GRAPH + "  score_filter: {config: {treshold: 0.5}}\n"), 2, ["node 'score_filter'", "field 'treshold'", "did you mean 'threshold'"]),
    "value out of bounds": (_sets("score_filter.threshold=1.5"), 2, ["node 'score_filter'", "field 'threshold'"]),
    "type mismatch on an edge": (_graph(GRAPH + "  metrics: {inputs: {branch_depths: depth}}\n"), 2, ["node 'metrics'", "type mismatch"]),
    "cycle": (_graph(GRAPH + "  score_filter: {inputs: {masks: score_filter}}\n"), 2, ["cycle"]),
    "missing extends file": (_graph("extends: nowhere.yaml\n"), 2, ["graph.yaml", "'extends' file not found"]),
    "--set naming an unknown node": (_sets("scorefilter.threshold=0.5"), 2, ["--set", "node 'scorefilter'", "did you mean 'score_filter'"]),
    "malformed --set": (_sets("threshold"), 2, ["NODE.FIELD=VALUE"]),
    "unknown --target": (lambda f: ["--target", "metricz"], 2, ["--target", "metricz"]),
}


class TestBadInput:
    @pytest.mark.parametrize("case", sorted(BAD))
    def test_bad_input(self, case, warm, tmp_path, capsys):
        inputs, cache = warm
        folder = tmp_path / "inputs"
        shutil.copytree(inputs, folder)
        mutate, code, expected = BAD[case]
        extra = mutate(folder)
        before = snapshot(cache)
        status = main(["run", str(folder / "graph.yaml"), "--cache", str(cache), "-q", "--out", str(tmp_path / "out"), *extra])
        err = capsys.readouterr().err
        assert status == code, err
        assert "Traceback" not in err
        for text in expected:
            assert text in err, f"{text!r} not in {err!r}"
        assert snapshot(cache) == before

    def test_debug_shows_a_traceback(self, warm, tmp_path, capsys):
        inputs, cache = warm
        folder = tmp_path / "inputs"
        shutil.copytree(inputs, folder)
        (folder / "left.png").write_text("hello")
        assert main(["--debug", "run", str(folder / "graph.yaml"), "--cache", str(cache), "-q"]) == 2
        assert "Traceback" in capsys.readouterr().err


TOY = """
name: toy
nodes:
  make: {stage: toy_make, config: {n: 400000}}
  scale: {stage: toy_scale, inputs: {numbers: make}, config: {factor: 3, delay_s: 0.2}}
  clip: {stage: toy_clip, inputs: {numbers: scale}, config: {limit: 2.5}}
  summary: {stage: toy_summary, inputs: {numbers: clip}}
"""


def cli(*args: str, preexec=None) -> subprocess.Popen:
    env = {**os.environ, "DAGPIPE_PLUGINS": "tests.toy_stages", "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(
        [sys.executable, "-m", "dagpipe", *args], cwd=ROOT, env=env, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True, preexec_fn=preexec,
    )


@pytest.fixture
def toy(tmp_path) -> Path:
    path = tmp_path / "toy.yaml"
    path.write_text(TOY)
    return path


def outputs(graph: Path, cache: Path) -> dict[str, str]:
    import dagpipe
    from dagpipe.hashing import digest_value

    result = dagpipe.run(dagpipe.load_graph(graph), cache=cache)
    return {node: digest_value(result.output(node)) for node in result.status}


class TestKilledRuns:
    @pytest.mark.parametrize("delay", [0.15, 0.45, 0.75, 1.0, 1.3])
    def test_sigkill_at_any_moment(self, toy, tmp_path, delay):
        cache = tmp_path / "cache"
        proc = cli("run", str(toy), "--cache", str(cache), "-q")
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.communicate()
        resumed = cli("run", str(toy), "--cache", str(cache), "--json", "-q")
        out, err = resumed.communicate(timeout=120)
        assert resumed.returncode == 0, err
        assert main(["cache", "verify", "--cache", str(cache)]) == 0
        assert outputs(toy, cache) == outputs(toy, tmp_path / "clean")


class TestConcurrentRuns:
    def test_same_and_overlapping_graphs_on_one_cache(self, toy, tmp_path):
        cache = tmp_path / "cache"
        variant = tmp_path / "variant.yaml"
        variant.write_text(f"extends: {toy}\nname: variant\nnodes:\n  clip: {{config: {{limit: 1.5}}}}\n")
        procs = [cli("run", str(g), "--cache", str(cache), "-q") for g in (toy, toy, variant)]
        for p in procs:
            _, err = p.communicate(timeout=120)
            assert p.returncode == 0, err
        assert main(["cache", "verify", "--cache", str(cache)]) == 0
        assert outputs(toy, cache) == outputs(toy, tmp_path / "clean")

    def test_stale_partials_never_block(self, toy, tmp_path):
        cache = tmp_path / "cache"
        import dagpipe

        keys = dagpipe.run(dagpipe.load_graph(toy), cache=tmp_path / "probe").keys
        stale = cache / "tmp" / f"{keys['make']}.999999.deadbeef.partial"
        stale.mkdir(parents=True)
        (stale / "zarr.json").write_text("{half")
        result = dagpipe.run(dagpipe.load_graph(toy), cache=cache)
        assert result.status["make"] == "ran"
        assert dagpipe.open_store(cache).gc(partial_age_s=0)[1] > 0
        assert not stale.exists()


class TestCorruption:
    """Each kind of damage is reported with entry and node, discarded and recomputed."""

    def damage(self, entry: Path, kind: str) -> None:
        chunk = next(p for p in sorted(entry.rglob("c/*")) if p.is_file())
        if kind == "altered chunk":
            data = bytearray(chunk.read_bytes())
            data[len(data) // 2] ^= 0xFF
            chunk.write_bytes(bytes(data))
        elif kind == "truncated chunk":
            chunk.write_bytes(chunk.read_bytes()[:-7])
        elif kind == "missing array":
            shutil.rmtree(chunk.parents[1])
        elif kind == "broken metadata":
            (entry / "zarr.json").write_text('{"attributes": {"dagpipe": ')

    @pytest.mark.parametrize("kind", ["altered chunk", "truncated chunk", "missing array", "broken metadata"])
    def test_detected_reported_recomputed(self, toy, tmp_path, kind, caplog):
        import dagpipe

        cache = tmp_path / "cache"
        first = dagpipe.run(dagpipe.load_graph(toy), cache=cache)
        expected = outputs(toy, cache)
        key = first.keys["scale"]
        self.damage(dagpipe.open_store(cache).lookup(key).path, kind)
        with caplog.at_level("WARNING", logger="dagpipe"):
            again = dagpipe.run(dagpipe.load_graph(toy, {"clip.limit": 2.0}), cache=cache)
        assert again.status["scale"] == "ran"
        assert any(key in r.getMessage() and "node 'scale'" in r.getMessage() for r in caplog.records)
        assert outputs(toy, cache) == expected

    def test_cache_verify_finds_every_damaged_entry(self, toy, tmp_path, capsys):
        import dagpipe

        cache = tmp_path / "cache"
        keys = dagpipe.run(dagpipe.load_graph(toy), cache=cache).keys
        store = dagpipe.open_store(cache)
        self.damage(store.lookup(keys["make"]).path, "altered chunk")
        self.damage(store.lookup(keys["clip"]).path, "truncated chunk")
        assert main(["cache", "verify", "--cache", str(cache), "--json"]) == 1
        report = json.loads(capsys.readouterr().out)
        assert sorted(b["node"] for b in report["corrupt"]) == ["clip", "make"]
        assert main(["cache", "verify", "--cache", str(cache)]) == 0


import contextlib


@contextlib.contextmanager
def read_only(path: Path):
    """``path`` as a read-only bind mount of itself (needs root); skips the test otherwise."""
    path.mkdir(parents=True, exist_ok=True)
    mounted = subprocess.run(["mount", "--bind", str(path), str(path)], capture_output=True).returncode == 0
    if mounted and subprocess.run(["mount", "-o", "remount,ro,bind", str(path)], capture_output=True).returncode != 0:
        subprocess.run(["umount", str(path)], capture_output=True)
        mounted = False
    if not mounted:
        pytest.skip("cannot make a read-only bind mount here (needs root)")
    try:
        yield path
    finally:
        subprocess.run(["umount", str(path)], check=True)


class TestResources:
    def test_full_disk_is_a_clear_error_and_keeps_what_was_stored(self, toy, tmp_path):
        import resource

        cache = tmp_path / "cache"
        import dagpipe

        dagpipe.run(dagpipe.load_graph(toy), cache=cache, targets=["make"])

        def limit() -> None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))

        proc = cli("run", str(toy), "--cache", str(cache), "-q", "--set", "make.seed=1", preexec=limit)
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 1
        assert "no space left" in err and str(cache) in err and "Traceback" not in err
        assert not list((cache / "tmp").glob("*.partial"))
        assert main(["cache", "verify", "--cache", str(cache)]) == 0

    def test_read_only_cache_and_out_dir(self, toy, tmp_path):
        import dagpipe

        cache = tmp_path / "cache"
        dagpipe.run(dagpipe.load_graph(toy), cache=cache)
        before = snapshot(cache)
        with read_only(cache):
            cached = cli("run", str(toy), "--cache", str(cache), "-q", "--out", str(tmp_path / "o1"))
            _, err = cached.communicate(timeout=120)
            assert cached.returncode == 0, err  # reading a read-only cache works
            proc = cli("run", str(toy), "--cache", str(cache), "-q", "--set", "make.seed=3")
            _, err = proc.communicate(timeout=120)
            assert proc.returncode == 1 and "not writable" in err and str(cache) in err, err
            assert "Traceback" not in err
        assert snapshot(cache) == before
        out = tmp_path / "out"
        with read_only(out):
            proc = cli("run", str(toy), "--cache", str(cache), "-q", "--out", str(out))
            _, err = proc.communicate(timeout=120)
            assert proc.returncode == 1 and str(out) in err and "Traceback" not in err, err


class TestSecurity:
    def test_node_ids_cannot_escape_the_out_dir(self, tmp_path):
        path = tmp_path / "g.yaml"
        path.write_text("nodes:\n  ../../evil: {stage: toy_make}\n")
        assert main(["validate", str(path)]) == 2

    def test_keys_must_be_hex_digests(self, tmp_path):
        from dagpipe.store import LocalZarrStore

        with pytest.raises(ValueError):
            LocalZarrStore(tmp_path).lookup("../../../etc/passwd")
