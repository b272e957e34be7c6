"""The HTML report in a real headless browser (Debian's chromium): the interactive 3-D view renders."""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest

import dagpipe
from dagpipe.report import write_report
from tests.conftest import ROOT

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (scripts/setup.sh installs it)")
def test_report_3d_view_renders_in_headless_chromium(tmp_path):
    overrides = {"stereo.scale": 0.25, "disparity.num_disparities": 48, "figures.cloud_size": [320, 240]}
    graph = dagpipe.load_graph(ROOT / "graphs" / "v6.yaml", overrides)
    result = dagpipe.run(graph, cache=tmp_path / "cache", out_dir=tmp_path / "out" / "v6")
    branches = len(result.output("point_cloud").ids)
    assert (tmp_path / "out" / "v6" / "figures_clouds_3d.plotly.json").is_file()
    page = write_report(tmp_path / "out")
    proc = subprocess.run(
        [CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
         "--enable-unsafe-swiftshader", "--virtual-time-budget=20000", "--dump-dom", page.as_uri()],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    dom = proc.stdout
    assert 'class="plot-container plotly"' in dom, "plotly did not draw the view"
    assert re.search(r'class="gl-container"[^>]*>.*?<canvas', dom, re.S), "the WebGL scene has no canvas"
    assert 'class="no-webgl"' not in dom
    # one legend entry per branch: each can be toggled
    assert dom.count('class="legendtoggle"') == branches
    assert "<script src=" not in dom.split("<body", 1)[1], "the page loads nothing from outside"
