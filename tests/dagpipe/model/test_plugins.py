"""A third-party stage package, installed as a user would (pip) and found through the entry-point group."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]
PLUGIN = ROOT / "tests" / "plugin_example"


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """``pip install`` of tests/plugin_example into a folder of its own (put on PYTHONPATH below)."""
    base = tmp_path_factory.mktemp("plugin")
    source = base / "source"
    shutil.copytree(PLUGIN, source)  # setuptools writes build files beside the sources
    target = base / "site"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "--no-index",
            "--target",
            str(target),
            str(source),
        ],
        check=True,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert list(target.glob("dagpipe_clamp-*.dist-info/entry_points.txt"))
    return target


def dagpipe_cli(site: Path, *args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "DAGPIPE_PLUGINS"}  # only the entry point finds it
    env["PYTHONPATH"] = os.pathsep.join([str(site), str(ROOT)])
    return subprocess.run([sys.executable, "-m", "dagpipe", *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_an_installed_plugin_is_a_stage_like_any_other(site, tmp_path):
    listed = dagpipe_cli(site, "stages", "--json")
    assert listed.returncode == 0, listed.stderr
    clamp = next(s for s in json.loads(listed.stdout)["stages"] if s["name"] == "clamp_depth")
    assert [f["name"] for f in clamp["config"]] == ["min_mm", "max_mm"]

    graph = tmp_path / "clamped.yaml"
    graph.write_text(
        f"extends: {ROOT / 'graphs' / 'v1.yaml'}\nname: clamped\n"
        "nodes:\n  clamp: {stage: clamp_depth, after: branch_depth, config: {max_mm: 2500}}\n"
    )
    small = ["--set", "stereo.scale=0.25", "--target", "clamp"]
    assert dagpipe_cli(site, "validate", str(graph)).returncode == 0
    bad = dagpipe_cli(site, "validate", str(graph), "--set", "clamp.min_mm=3000")
    assert bad.returncode == 2 and "min_mm (3000.0) must be below max_mm (2500.0)" in bad.stderr

    ran = dagpipe_cli(site, "run", str(graph), *small, "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "out"), "--json", "-q")
    assert ran.returncode == 0, ran.stderr
    stages = {s["id"]: s for s in json.loads(ran.stdout)["stages"]}
    assert stages["clamp"]["stage"] == "clamp_depth" and stages["clamp"]["status"] == "ran"
    import numpy as np

    depth = np.load(tmp_path / "out" / "clamp.npz")["depth"]
    assert np.nanmax(depth) <= 2500 and np.isfinite(depth).sum() > 1000
    # the plugin's code is part of the key, as a built-in stage's is
    again = dagpipe_cli(site, "run", str(graph), *small, "--cache", str(tmp_path / "cache"), "--json", "-q")
    assert {s["id"]: s["status"] for s in json.loads(again.stdout)["stages"]}["clamp"] == "cached"


def test_a_plugin_that_fails_to_import_fails_every_lookup(monkeypatch):
    from dagpipe.errors import DagpipeError
    from dagpipe.model import registry as registry_module

    monkeypatch.setattr(registry_module, "_loaded", False)
    monkeypatch.setenv("DAGPIPE_PLUGINS", "tests.toy_stages,tests.no_such_stage_module")
    for _ in range(2):  # not marked loaded after the first failure: the registry is never half-filled in silence
        with pytest.raises(DagpipeError, match="no_such_stage_module"):
            registry_module.registry()
    monkeypatch.setenv("DAGPIPE_PLUGINS", "tests.toy_stages")
    assert "toy_make" in registry_module.registry() and registry_module._loaded


def test_stages_in_public_subpackages_are_found_private_ones_never_imported(tmp_path, monkeypatch):
    from dagpipe.model import registry as registry_module

    package = tmp_path / "nested_plugin"
    (package / "steps").mkdir(parents=True)
    (package / "_heavy").mkdir()
    (package / "__init__.py").write_text("")
    (package / "steps" / "__init__.py").write_text("")
    (package / "steps" / "double.py").write_text(
        "from dagpipe import Config, stage\nfrom tests.toy_stages import Numbers\n\n"
        "@stage('nested_double', outputs={'numbers': Numbers})\n"
        "def nested_double(config: Config, numbers: Numbers) -> Numbers:\n"
        "    '''Twice the numbers.'''\n    return Numbers(numbers.values * 2)\n"
    )
    (package / "_heavy" / "__init__.py").write_text("raise ImportError('a private package must not be imported by the registry')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(registry_module, "_loaded", False)
    monkeypatch.setenv("DAGPIPE_PLUGINS", "tests.toy_stages,nested_plugin")
    assert "nested_double" in registry_module.registry()
