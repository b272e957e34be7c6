"""Reliability: bad inputs, killed runs, concurrent runs and corrupted caches.

Every bad input exits with status 2 (1 for a failure inside a stage), names
what is wrong and where, prints no traceback, and leaves the cache byte for
byte as it was.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

import dagpipe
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
    """Every file of the cache with its digest, the run records apart (a failed run adds its own: see
    :func:`only_failed_runs_added`)."""
    return {
        str(p.relative_to(cache)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(cache.rglob("*"))
        if p.is_file() and p.relative_to(cache).parts[0] != "runs"
    }


def records(cache: Path) -> dict[str, dict]:
    return {p.stem: json.loads(p.read_text()) for p in sorted((cache / "runs").glob("*.json"))}


def only_failed_runs_added(cache: Path, before: dict[str, dict]) -> None:
    """The records a refused run left: none, or its own, saying it failed; those there before unchanged."""
    after = records(cache)
    assert {k: after[k] for k in before} == before
    assert all(r["status"] == "failed" and r["error"] for k, r in after.items() if k not in before)


@pytest.fixture(scope="module")
def warm(tmp_path_factory):
    base = tmp_path_factory.mktemp("warm")
    graph = make_inputs(base / "inputs")
    cache = base / "cache"
    assert main(["run", str(graph), "--cache", str(cache), "-q", "--out", str(base / "out")]) == 0
    return base / "inputs", cache


def fresh_inputs(warm, tmp_path: Path) -> tuple[Path, Path]:
    """A copy of the warm inputs to change, and the warm cache (which a bad run must leave as it was)."""
    inputs, cache = warm
    folder = tmp_path / "inputs"
    shutil.copytree(inputs, folder)
    return folder, cache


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
    "non-positive focal length": (
        _replace("calib.yaml", "fx: 0\nfy: 500\ncx: 80\ncy: 60\nbaseline_mm: 60\n"),
        2,
        ["node 'stereo'", "'fx'", "calib.yaml"],
    ),
    "non-positive baseline": (
        _sets("stereo.calibration=null", "stereo.fx=500", "stereo.cx=80", "stereo.cy=60", "stereo.baseline_mm=0"),
        2,
        ["node 'stereo'", "field 'baseline_mm'"],
    ),
    "NaN calibration": (_replace("calib.yaml", "fx: .nan\nfy: 500\ncx: 80\ncy: 60\nbaseline_mm: 60\n"), 2, ["'fx'", "finite"]),
    "calibration missing a key": (_replace("calib.yaml", "fx: 500\nfy: 500\ncx: 80\nbaseline_mm: 60\n"), 2, ["'cy'", "calib.yaml"]),
    "disparity all invalid": (_flat_pair, 2, ["node 'depth'", "no valid pixel"]),
    "masks of the wrong size": (_npz(masks=np.ones((1, 100, 160), bool)), 2, ["node 'segment'", "masks.npz"]),
    "empty mask set": (_npz(masks=np.zeros((0, 120, 160), bool)), 2, ["node 'segment'", "no mask"]),
    "masks not 3-D": (_npz(masks=np.ones((120, 160), bool)), 2, ["node 'segment'", "masks.npz"]),
    "scores out of [0, 1]": (_npz(masks=np.ones((1, 120, 160), bool), scores=np.array([1.5])), 2, ["node 'segment'", "score"]),
    "broken RLE": (
        _masks_json('[{"segmentation": {"size": [120, 160], "counts": "!!garbage"}, "score": 0.9}]'),
        2,
        ["node 'segment'", "masks.json"],
    ),
    "broken masks JSON": (_masks_json("{not json"), 2, ["node 'segment'", "masks.json"]),
    "missing masks file": (_sets("segment.path=nowhere.npz"), 2, ["node 'segment'", "field 'path'", "nowhere.npz"]),
    "invalid YAML": (_graph("nodes:\n  a: [unclosed\n"), 2, ["graph.yaml", "invalid YAML"]),
    "python tag in YAML": (_graph("nodes: !!python/object/apply:os.system ['echo hi']\n"), 2, ["graph.yaml", "tags"]),
    "unknown stage": (_graph(GRAPH + "  extra: {stage: no_such_stage}\n"), 2, ["node 'extra'", "unknown stage"]),
    "unknown port": (
        _graph(GRAPH + "  depth: {inputs: {disparty: disparity}}\n"),
        2,
        ["node 'depth'", "inputs.disparty", "did you mean 'disparity'"],
    ),
    "misspelled config field": (
        _graph(GRAPH + "  score_filter: {config: {treshold: 0.5}}\n"),
        2,
        ["node 'score_filter'", "field 'treshold'", "did you mean 'threshold'"],
    ),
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
        folder, cache = fresh_inputs(warm, tmp_path)
        mutate, code, expected = BAD[case]
        extra = mutate(folder)
        before, runs = snapshot(cache), records(cache)
        status = main(["run", str(folder / "graph.yaml"), "--cache", str(cache), "-q", "--out", str(tmp_path / "out"), *extra])
        err = capsys.readouterr().err
        assert status == code, err
        assert "Traceback" not in err
        for text in expected:
            assert text in err, f"{text!r} not in {err!r}"
        assert snapshot(cache) == before
        only_failed_runs_added(cache, runs)

    def test_debug_shows_a_traceback(self, warm, tmp_path, capsys):
        folder, cache = fresh_inputs(warm, tmp_path)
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
        [sys.executable, "-m", "dagpipe", *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=preexec,
    )


@pytest.fixture
def toy(tmp_path) -> Path:
    path = tmp_path / "toy.yaml"
    path.write_text(TOY)
    return path


def outputs(graph: Path, cache: Path) -> dict[str, str]:
    import dagpipe
    from dagpipe.model.hashing import digest_value

    result = dagpipe.run(dagpipe.load_graph(graph), cache=cache)
    return {node: digest_value(result.output(node)) for node in result.status}


class TestKilledRuns:
    @pytest.mark.slow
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
    @pytest.mark.slow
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

    @pytest.mark.slow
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

    @pytest.mark.slow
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

    def test_cache_verify_names_an_entry_whose_node_it_cannot_read(self, toy, tmp_path, capsys):
        import dagpipe

        cache = tmp_path / "cache"
        keys = dagpipe.run(dagpipe.load_graph(toy), cache=cache).keys
        self.damage(dagpipe.open_store(cache).lookup(keys["make"]).path, "broken metadata")
        capsys.readouterr()
        assert main(["cache", "verify", "--cache", str(cache)]) == 1
        out = capsys.readouterr().out
        assert keys["make"] in out and "its node unknown (metadata unreadable)" in out and "'None'" not in out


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
    @pytest.mark.slow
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

    @pytest.mark.slow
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
        from dagpipe.cache.local import LocalZarrStore

        with pytest.raises(ValueError):
            LocalZarrStore(tmp_path).lookup("../../../etc/passwd")


# --- Hostile input: each case below broke a promise once (issue 16) --------------------------------

V6 = ROOT / "graphs" / "v6.yaml"
MEMORY_CAP = 8 << 30  # a value that grows without bound fails fast instead of swapping the machine


def dagpipe_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """``python -m dagpipe ARGS`` under a memory cap and a timeout: a hang or a bomb fails the test."""
    import resource

    def cap() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (MEMORY_CAP, MEMORY_CAP))

    env = {**os.environ, "DAGPIPE_PLUGINS": "tests.toy_stages", "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-m", "dagpipe", *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout, preexec_fn=cap
    )


def _billion_laughs(where: str) -> str:
    levels = ["a0: &a0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    levels += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]" for i in range(1, 10)]
    anchors = "\n".join(f"        {line}" for line in levels)
    if where == "description":
        return f"extends: graph.yaml\nnodes:\n  score_filter:\n    config:\n      _anchors:\n{anchors}\ndescription: *a9\n"
    return f"extends: graph.yaml\nnodes:\n  figures:\n    config:\n      _anchors:\n{anchors}\n      cloud_size: *a9\n"


def _write(name: str, text: str):
    def case(folder: Path) -> list[str]:
        (folder / name).write_text(text)
        return ["run", str(folder / name)]

    return case


def _special(name: str, make) -> Any:
    def case(folder: Path) -> list[str]:
        (folder / name).unlink(missing_ok=True)
        make(folder / name)
        return ["run", str(folder / ("graph.yaml" if name != "graph.yaml" else name))]

    return case


def _huge_png(path: Path) -> None:
    """A PNG header that declares 60000x60000 pixels (the data is a few bytes)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", 60000, 60000, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b""))


def _args(*extra: str):
    return lambda folder: ["run", str(folder / "graph.yaml"), *extra]


HOSTILE = {
    "alias bomb in a config value": (_write("bomb.yaml", _billion_laughs("config")), 2, ["bomb.yaml", "aliases"]),
    "alias bomb in the description": (_write("bomb.yaml", _billion_laughs("description")), 2, ["bomb.yaml", "aliases"]),
    "100000 nested lists": (_write("deep.yaml", "nodes: " + "[" * 100_000 + "]" * 100_000 + "\n"), 2, ["deep.yaml", "nest"]),
    "5000 nested maps": (_write("deep.yaml", "nodes: " + "{a: " * 5000 + "1" + "}" * 5000 + "\n"), 2, ["deep.yaml", "nest"]),
    "empty graph file": (_write("empty.yaml", ""), 2, ["empty.yaml", "empty"]),
    "duplicate YAML keys": (
        _write("twice.yaml", "extends: graph.yaml\nnodes:\n  depth: {config: {min_disparity: 1}}\n  depth: {config: {min_disparity: 2}}\n"),
        2,
        ["twice.yaml", "duplicate key 'depth'", "line 4"],
    ),
    "300-character node id": (
        _write("long.yaml", f"extends: graph.yaml\nnodes:\n  {'n' * 300}: {{stage: depth}}\n"),
        2,
        ["long.yaml", "at most 64 characters", "(300 characters)"],
    ),
    "left image is a FIFO": (_special("left.png", os.mkfifo), 2, ["node 'stereo'", "field 'left'", "not a regular file"]),
    "left image links to /dev/zero": (
        _special("left.png", lambda p: p.symlink_to("/dev/zero")),
        2,
        ["node 'stereo'", "field 'left'", "not a regular file"],
    ),
    "calibration is a FIFO": (_special("calib.yaml", os.mkfifo), 2, ["node 'stereo'", "field 'calibration'", "not a regular file"]),
    "masks file links to /dev/zero": (
        _special("masks.npz", lambda p: p.symlink_to("/dev/zero")),
        2,
        ["node 'segment'", "masks.npz", "not a regular file"],
    ),
    "graph file is a FIFO": (_special("graph.yaml", os.mkfifo), 2, ["graph.yaml", "not a regular file"]),
    "60000x60000 PNG header": (_special("left.png", _huge_png), 2, ["field 'left'", "left.png", "60000x60000", "200,000,000 pixels"]),
    "nested --set into a scalar": (
        _args("--set", "disparity.num_disparities.x=1"),
        2,
        ["--set", "node 'disparity'", "no item 'x'", "set the whole field"],
    ),
    "--set list index out of range": (
        _args("--set", "figures.cloud_size.5=1"),
        2,
        ["--set", "field 'cloud_size.5'", "not an index", "0 to 1"],
    ),
    "infinite number": (_args("--set", "depth.min_disparity=1e400"), 2, ["--set", "node 'depth'", "finite"]),
    "boolean for a number": (_args("--set", "figures.bins=true"), 2, ["--set", "field 'bins'", "a number is expected, got true"]),
    "--cache is a regular file": (
        lambda f: ["run", str(f / "graph.yaml"), "--cache", str(f / "left.png")],
        2,
        ["field 'cache'", "left.png"],
    ),
    "--out is the root directory": (_args("--out", "/"), 2, ["field 'out'", "root"]),
    "a long string repeated by aliases": (
        _write("bomb.yaml", "extends: graph.yaml\ndescription: [&s " + "x" * 400_000 + ", " + ", ".join(["*s"] * 100) + "]\n"),
        2,
        ["bomb.yaml", "10,000,000 characters"],
    ),
    "a 30000x30000 Radiance header": (
        _special("left.png", lambda p: p.write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 30000 +X 30000\n" + bytes(64))),
        2,
        ["field 'left'", "cannot decode"],
    ),
    "a graph with no nodes": (_write("none.yaml", "name: none\nnodes:\n"), 2, ["none.yaml", "the graph has no nodes"]),
    "a graph name that is a path": (
        _write("escape.yaml", "extends: graph.yaml\nname: ../../escaped\n"),
        2,
        ["escape.yaml", "field 'name'", "without '/'"],
    ),
    "a file path too long for the file system": (
        _args("--set", f"stereo.left=/tmp/{'a' * 300}"),
        2,
        ["--set", "field 'left'", "File name too long"],
    ),
    "p1 above the default p2": (_args("--set", "disparity.p1=99999"), 2, ["--set", "node 'disparity'", "set p2 above p1"]),
    "a NUL character in a file name": (
        _write("nul.yaml", 'extends: graph.yaml\nnodes:\n  stereo: {config: {left: "le\\0ft.png"}}\n'),
        2,
        ["nul.yaml", "field 'left'", "NUL character"],
    ),
    "a number OpenCV cannot take": (
        _args("--set", "disparity.speckle_window_size=99999999999"),
        2,
        ["--set", "field 'speckle_window_size'"],
    ),
}


class TestHostileInput:
    """Exit 2 with a message naming the file, node and field; no hang, no bomb, the cache unchanged."""

    @pytest.mark.slow
    @pytest.mark.parametrize("case", sorted(HOSTILE))
    def test_hostile_input(self, case, warm, tmp_path):
        folder, cache = fresh_inputs(warm, tmp_path)
        make, code, expected = HOSTILE[case]
        args = make(folder)
        before, runs = snapshot(cache), records(cache)
        if "--cache" not in args:
            args += ["--cache", str(cache)]
        if "--out" not in args:
            args += ["--out", str(tmp_path / "out")]
        proc = dagpipe_cli(*args, "-q")
        assert proc.returncode == code, proc.stderr
        assert "Traceback" not in proc.stderr and "internal error" not in proc.stderr and "[ERROR" not in proc.stderr
        for text in expected:
            assert text in proc.stderr, f"{text!r} not in {proc.stderr!r}"
        assert len(proc.stderr) < 4000, "a message quotes what was given, never an expansion of it"
        assert snapshot(cache) == before
        only_failed_runs_added(cache, runs)
        assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())

    @pytest.mark.slow
    def test_an_out_dir_inside_the_cache_is_refused(self, warm, tmp_path):
        inputs, cache = warm
        before = snapshot(cache)
        for out in (cache, cache / "entries" / "mine"):
            proc = dagpipe_cli("run", str(inputs / "graph.yaml"), "--cache", str(cache), "--out", str(out), "-q")
            assert proc.returncode == 2 and "inside the cache" in proc.stderr, proc.stderr
        assert snapshot(cache) == before

    @pytest.mark.slow
    def test_validate_catches_what_a_stage_would_reject(self, capsys):
        """Values the schema took and the stage then refused (exit 1 after the work) now fail validation."""
        cases = {
            "stereo.stage=nostage": "--stage: node 'stereo': field 'stage': unknown stage 'nostage'",
            "mad_global.tau_mad=1e400": "finite",
            "guided_filter.weights=[.nan, 0.3, 0.15, 0.15]": "finite",
            "guided_filter.weights=[-1, 1, 1, 1]": "non-negative",
            "guided_filter.weights=[0, 0, 0, 0]": "positive sum",
            "mad_global.max_rounds=true": "a number is expected, got true",
            "stereo.supersample=2": "odd window",
            "stereo.scale.x=1": "set the whole field",
            "guided_filter.weights=[true, true, false, false]": "a number is expected",
        }
        for setting, message in cases.items():
            assert main(["validate", str(V6), "--set", setting]) == 2, setting
            err = capsys.readouterr().err
            assert message in err and ("--set" in err or "--stage" in err), (setting, err)
            assert "graphs/v6.yaml" not in err and "v1.yaml" not in err, "the value came from --set, not the graph file"
        assert main(["validate", str(V6), "--set", "guided_filter.weights.0=0.5"]) == 0  # a list item can be set
        graph = dagpipe.load_graph(V6, {"guided_filter.weights.0": 0.5})
        assert graph.nodes["guided_filter"].config.weights == (0.5, 0.3, 0.15, 0.15)

    def test_a_bad_after_blames_the_file_that_wrote_it(self, tmp_path, capsys):
        base = tmp_path / "base.yaml"
        base.write_text(f"extends: {V6}\nname: base\n")
        child = tmp_path / "child.yaml"
        child.write_text("extends: base.yaml\nnodes:\n  extra: {stage: mad_global, after: nosuch_node}\n")
        assert main(["validate", str(child)]) == 2
        err = capsys.readouterr().err
        problems = [line for line in err.splitlines() if line.startswith("  - ")]
        assert len(problems) == 1 and "child.yaml" in problems[0], err  # its unwired ports are that problem, not more
        assert "'after' names an unknown node" in err and "base.yaml" not in err

    def test_an_override_an_ablation_base_refuses_is_one_problem(self, capsys):
        assert main(["validate", str(ROOT / "graphs" / "ablation_v6.yaml"), "--set", "adaptive_bilateral.alpha_d=-1"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: 1 problem:") and "--set: node 'adaptive_bilateral': field 'alpha_d'" in err, err

    @pytest.mark.slow
    def test_command_line_files_that_cannot_be_written(self, warm, tmp_path):
        inputs, cache = warm
        victim = tmp_path / "victim.png"
        victim.write_text("precious")
        (tmp_path / "graph.png").symlink_to(victim)
        cases = [
            (["show", str(inputs / "graph.yaml"), "-o", str(tmp_path / "no" / "such" / "g.png")], "field '--output'"),
            (["show", str(inputs / "graph.yaml"), "--format", "dot", "-o", str(tmp_path)], "field '--output'"),
            (["compare", str(inputs / "graph.yaml"), "--markdown", str(tmp_path)], "field '--markdown'"),
        ]
        for args, message in cases:
            proc = dagpipe_cli(*args, "--cache", str(cache))
            assert proc.returncode == 2 and message in proc.stderr and "internal error" not in proc.stderr, proc.stderr
        proc = dagpipe_cli("show", str(inputs / "graph.yaml"), "--cache", str(cache), "-o", str(tmp_path / "graph.png"))
        assert proc.returncode == 0, proc.stderr
        assert victim.read_text() == "precious" and not (tmp_path / "graph.png").is_symlink()


class TestHostileCache:
    """The cache is read bounded and never through a link; outputs replace links, never follow them."""

    @pytest.mark.slow
    def test_a_chunk_replaced_by_a_link_to_dev_zero(self, toy, tmp_path):
        cache = tmp_path / "cache"
        small = {"make.n": 200}  # a chunk of ~1 kB: a link's target can be that long
        key = dagpipe.run(dagpipe.load_graph(toy, small), cache=cache).keys["make"]
        entry = dagpipe.open_store(cache).lookup(key).path
        chunk = next(p for p in sorted(entry.rglob("c/*")) if p.is_file())
        size = chunk.stat().st_size
        chunk.unlink()
        # the link's own size (its target's length) equals the chunk's, so a size check alone passes
        assert len("/dev/zero") < size < 4000
        chunk.symlink_to("/" * (size - len("dev/zero")) + "dev/zero")
        assert chunk.lstat().st_size == size
        proc = dagpipe_cli("cache", "verify", "--cache", str(cache), "--json", timeout=60)
        assert proc.returncode == 1, proc.stderr
        [bad] = json.loads(proc.stdout)["corrupt"]
        assert bad["key"] == key and "not a regular file" in bad["problem"]
        assert not os.path.lexists(entry)  # discarded: the link, not /dev/zero
        again = dagpipe.run(dagpipe.load_graph(toy, small), cache=cache)
        assert again.status["make"] == "ran"

    @pytest.mark.slow
    @pytest.mark.parametrize("where", ["run record", "file digest memo", "code memo", "entry metadata"])
    @pytest.mark.parametrize("what", ["FIFO", "link to /dev/zero", "deep JSON"])
    def test_files_the_cache_reads_back_are_bounded(self, toy, tmp_path, where, what):
        cache = tmp_path / "cache"
        assert dagpipe_cli("run", str(toy), "--cache", str(cache), "-q").returncode == 0  # a fresh process writes the memos
        keys = dagpipe.run(dagpipe.load_graph(toy), cache=cache).keys
        target = {
            "run record": lambda: cache / "nodes" / "toy" / "scale.json",
            "file digest memo": lambda: next((cache / "files").glob("*.json"), cache / "files" / "0.json"),
            "code memo": lambda: next((cache / "code").glob("*.json")),
            "entry metadata": lambda: dagpipe.open_store(cache).lookup(keys["scale"]).path / "zarr.json",
        }[where]()
        target.parent.mkdir(parents=True, exist_ok=True)
        target.unlink(missing_ok=True)
        if what == "FIFO":
            os.mkfifo(target)
        elif what == "link to /dev/zero":
            target.symlink_to("/dev/zero")
        else:
            target.write_text("[" * 100_000 + "]" * 100_000)
        for args in (["plan", str(toy)], ["run", str(toy), "--set", "clip.limit=1.5", "-q"], ["cache", "verify", "--keep"]):
            proc = dagpipe_cli(*args, "--cache", str(cache), timeout=90)
            assert proc.returncode in (0, 1) and "internal error" not in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
            assert proc.returncode == 0 or (args[0] == "cache" and where == "entry metadata"), proc.stderr

    @pytest.mark.slow
    def test_links_above_the_files_of_an_entry_are_not_followed(self, toy, tmp_path):
        cache = tmp_path / "cache"
        keys = dagpipe.run(dagpipe.load_graph(toy), cache=cache).keys
        store = dagpipe.open_store(cache)
        entry = store.lookup(keys["make"]).path
        # a directory inside the entry swapped for a link to a copy of itself
        elsewhere = tmp_path / "copy_of_numbers"
        shutil.move(entry / "numbers", elsewhere)
        (entry / "numbers").symlink_to(elsewhere, target_is_directory=True)
        assert "symbolic link" in store.verify(keys["make"])
        # a whole shard swapped for a link
        shard = store.lookup(keys["scale"]).path.parent
        moved = tmp_path / "shard"
        shutil.move(shard, moved)
        shard.symlink_to(moved, target_is_directory=True)
        proc = dagpipe_cli("cache", "verify", "--cache", str(cache), "--json")
        found = {b["key"]: b["problem"] for b in json.loads(proc.stdout)["corrupt"]}
        assert proc.returncode == 1 and keys["scale"] in found and "shard" in found[keys["scale"]], proc.stdout
        assert not os.path.lexists(shard) and any(moved.iterdir())  # the link went, not what it pointed to
        again = dagpipe.run(dagpipe.load_graph(toy), cache=cache)
        assert again.status["make"] == "ran" and again.status["scale"] == "ran"

    @pytest.mark.slow
    def test_an_entry_that_is_a_link_is_reported_and_only_the_link_removed(self, toy, tmp_path):
        cache = tmp_path / "cache"
        key = dagpipe.run(dagpipe.load_graph(toy), cache=cache).keys["scale"]
        entry = dagpipe.open_store(cache).lookup(key).path
        elsewhere = tmp_path / "elsewhere"
        shutil.move(entry, elsewhere)
        entry.symlink_to(elsewhere, target_is_directory=True)
        proc = dagpipe_cli("cache", "verify", "--cache", str(cache), "--json")
        assert proc.returncode == 1
        assert [b["key"] for b in json.loads(proc.stdout)["corrupt"]] == [key]
        assert not os.path.lexists(entry) and (elsewhere / "zarr.json").is_file()
        entry.symlink_to(elsewhere, target_is_directory=True)
        proc = dagpipe_cli("cache", "gc", "--cache", str(cache), "--max-age", "0s", "--json")
        assert proc.returncode == 0, proc.stderr
        assert not os.path.lexists(entry) and (elsewhere / "zarr.json").is_file()

    def test_leftovers_of_a_killed_gc_go_at_the_next_gc(self, toy, tmp_path):
        cache = tmp_path / "cache"
        keys = dagpipe.run(dagpipe.load_graph(toy), cache=cache).keys
        store = dagpipe.open_store(cache)
        # what a gc killed between its rename and its removal leaves
        trash = cache / "tmp" / f"{keys['clip']}.4242.deadbeef.discarded.partial"
        os.rename(store.lookup(keys["clip"]).path, trash)
        assert main(["cache", "gc", "--cache", str(cache), "--max-size", "10G"]) == 0
        assert not trash.exists()

    def test_a_link_planted_in_the_out_dir_is_replaced_not_written_through(self, toy, tmp_path):
        cache, out = tmp_path / "cache", tmp_path / "out"
        victim = tmp_path / "victim.txt"
        victim.write_text("precious")
        out.mkdir()
        (out / "run.json").symlink_to(victim)
        assert main(["run", str(toy), "--cache", str(cache), "--out", str(out), "-q"]) == 0
        assert victim.read_text() == "precious"
        assert not (out / "run.json").is_symlink() and json.loads((out / "run.json").read_text())["graph"] == "toy"
        # an output file an earlier run exported, swapped for a link: the cached re-run writes it again
        summary = next(out.glob("summary.json"))
        expected = summary.read_bytes()
        summary.unlink()
        summary.symlink_to(victim)
        assert main(["run", str(toy), "--cache", str(cache), "--out", str(out), "-q"]) == 0
        assert victim.read_text() == "precious" and not summary.is_symlink() and summary.read_bytes() == expected

    @pytest.mark.slow
    def test_outputs_are_all_or_nothing(self, toy, tmp_path):
        import resource

        cache, out = tmp_path / "cache", tmp_path / "out"
        toy = tmp_path / "exports.yaml"  # the numbers (1.6 MB) are an output too
        toy.write_text(TOY + "outputs: [make, summary]\n")
        assert main(["run", str(toy), "--cache", str(cache), "--out", str(out), "-q"]) == 0
        before = {p.name: p.read_bytes() for p in out.iterdir()}
        dagpipe.run(dagpipe.load_graph(toy, {"make.seed": 5}), cache=cache)  # cached: the next run only exports

        def limit() -> None:  # the large export fails, the small files would fit
            resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000))

        proc = cli("run", str(toy), "--cache", str(cache), "--out", str(out), "-q", "--set", "make.seed=5", preexec=limit)
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 1 and "cannot write the outputs" in err and "Traceback" not in err, err
        assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # as it was: no half-written out dir

    @pytest.mark.slow
    def test_a_directory_in_the_way_of_an_output_leaves_the_out_dir_as_it_was(self, toy, tmp_path):
        cache, out = tmp_path / "cache", tmp_path / "out"
        toy = tmp_path / "exports.yaml"
        toy.write_text(TOY + "outputs: [make, summary]\n")
        assert main(["run", str(toy), "--cache", str(cache), "--out", str(out), "-q"]) == 0
        (out / "make.npz").unlink()
        (out / "make.npz").mkdir()
        before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
        proc = cli("run", str(toy), "--cache", str(cache), "--out", str(out), "-q", "--set", "make.seed=9")
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 1 and "make.npz" in err and "as it was" in err, err
        assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
        (out / "make.npz").rmdir()
        assert main(["run", str(toy), "--cache", str(cache), "--out", str(out), "-q", "--set", "make.seed=9"]) == 0
        fresh = tmp_path / "fresh"
        assert main(["run", str(toy), "--cache", str(cache), "--out", str(fresh), "-q", "--set", "make.seed=9"]) == 0
        exported = {p.name: p.read_bytes() for p in out.iterdir() if p.name != "run.json"}  # run.json names its out dir
        assert exported == {p.name: p.read_bytes() for p in fresh.iterdir() if p.name != "run.json"}


class TestEmptyBranches:
    """A branch with no pixels, or no branch at all, is a normal result of every stage, export and report."""

    GRAPH6 = f"""
extends: {V6}
name: files6
nodes:
  stereo: {{stage: stereo_files, config: {{left: left.png, right: right.png, calibration: calib.yaml}}}}
  disparity: {{config: {{num_disparities: 16, speckle_window_size: 0}}}}
  segment: {{stage: masks_from_file, inputs: {{stereo: stereo.pair}}, config: {{path: masks.npz, allow_empty: true}}}}
"""

    @pytest.fixture
    def folder(self, warm, tmp_path):
        folder, _ = fresh_inputs(warm, tmp_path)
        (folder / "v6.yaml").write_text(self.GRAPH6)
        return folder

    @pytest.mark.slow
    @pytest.mark.parametrize("masks", ["all zero", "none", "one vanishes"])
    def test_v6_runs_and_exports_everything(self, folder, warm, tmp_path, masks):
        stack = np.zeros((0 if masks == "none" else 2, 120, 160), bool)
        if masks == "one vanishes":  # a 2-pixel sliver no erosion, colour model or filter keeps
            stack[0, 30:60, 40:120] = True
            stack[1, 100, 10:12] = True
        np.savez(folder / "masks.npz", masks=stack, scores=np.full(len(stack), 0.9))
        out = tmp_path / "out"
        assert main(["run", str(folder / "v6.yaml"), "--cache", str(warm[1]), "--out", str(out), "-q"]) == 0
        metrics = json.loads((out / "metrics.json").read_text())
        assert json.loads((out / "run.json").read_text())["graph"] == "files6"
        assert metrics["branches_in"] == len(stack)
        for ply in out.glob("*.ply"):
            header = ply.read_bytes().split(b"end_header")[0].decode()
            assert header.startswith("ply") and "element vertex" in header
        empty = [p for p in out.glob("point_cloud_branch*.ply") if b"element vertex 0\n" in p.read_bytes()]
        assert len(empty) == (2 if masks == "all zero" else 1 if masks == "one vanishes" else 0)
        assert list(out.glob("figures_*.png")) and (out / "branch_geometry.json").is_file()
        assert main(["report", str(out)]) == 0 and (out / "report.html").stat().st_size > 0

    def test_ablation_goes_on_past_an_empty_variant(self, folder, warm, tmp_path, capsys):
        np.savez(folder / "masks.npz", masks=np.zeros((2, 120, 160), bool), scores=np.array([0.9, 0.8]))
        spec = folder / "spec.yaml"
        spec.write_text("name: empty\nbase: v6.yaml\nvariants:\n  - {name: no_mad, drop: [mad_global]}\n")
        out = tmp_path / "ablation"
        assert main(["ablate", str(spec), "--cache", str(warm[1]), "--out", str(out), "--json", "-q"]) == 0
        rows = json.loads(capsys.readouterr().out)["variants"]
        assert [r["name"] for r in rows] == ["base", "no_mad"]
        assert all((out / r["dir"] / "metrics.json").is_file() for r in rows)
        assert main(["report", str(out)]) == 0
