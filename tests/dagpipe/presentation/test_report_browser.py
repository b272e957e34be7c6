"""The HTML report in a real headless browser (Debian's chromium): the page fits a 1400 px window, its
table of contents lands, a click sorts a table, and the interactive 3-D view renders."""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import pytest

import dagpipe
from dagpipe.cli import main
from dagpipe.presentation.report import write_report
from tests.conftest import ROOT

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (scripts/setup.sh installs it)")

SMALL = ["--set", "stereo.scale=0.25", "--set", "disparity.num_disparities=48", "--set", "figures.cloud_size=[320,240]"]

# Run in the page once it has loaded; the verdicts land in an attribute that --dump-dom prints.
CHECKS = """
<script>
window.addEventListener('load', function(){
  var found = {};
  found.overflow = document.documentElement.scrollWidth - document.documentElement.clientWidth;
  found.dangling = Array.prototype.filter.call(document.querySelectorAll('a[href^="#"]'), function(a){
    return !document.getElementById(a.getAttribute('href').slice(1));}).length;
  var table = document.querySelector('#runs table'), heads = table.tHead.rows[0].cells, column = -1;
  for (var i = 0; i < heads.length; i++) if (heads[i].textContent === 'avg_sigma_z_mm') column = i;
  function values(){ return Array.prototype.map.call(table.tBodies[0].rows, function(r){
    return parseFloat(r.cells[column].getAttribute('data-value')); }); }
  found.before = values();
  heads[column].click(); found.ascending = values(); found.sort = heads[column].getAttribute('aria-sort');
  heads[column].click(); found.descending = values();
  // a Markdown table's numbers sort as numbers, not as text (10 after 9)
  var md = document.querySelector('#table-table table');
  if (md) { var mh = md.tHead.rows[0].cells; mh[1].click();
    found.markdown = Array.prototype.map.call(md.tBodies[0].rows, function(r){ return parseFloat(r.cells[1].textContent); }); }
  document.body.setAttribute('data-checks', JSON.stringify(found));
});
</script>
"""


def _dom(page, *flags: str) -> str:
    proc = subprocess.run(
        [
            CHROMIUM,
            "--headless=new",
            "--no-sandbox",
            "--disable-gpu",
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--virtual-time-budget=20000",
            *flags,
            "--dump-dom",
            page.as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


@pytest.fixture(scope="module")
def ablation(tmp_path_factory):
    out = tmp_path_factory.mktemp("ablation") / "out"
    cache = out.parent / "cache"
    assert main(["ablate", str(ROOT / "graphs" / "ablation_v6.yaml"), *SMALL, "--cache", str(cache), "--out", str(out), "-q"]) == 0
    # a Markdown table beside the runs, numbers that sort wrongly as text
    (out / "table.md").write_text("| run | n |\n|---|---:|\n| a | 10 |\n| b | 9 |\n| c | 100 |\n")
    assert main(["report", str(out)]) == 0
    return out


@pytest.mark.slow
def test_ablation_page_fits_links_and_sorts(ablation):
    page = ablation / "report.html"
    probe = ablation / "probe.html"
    probe.write_text(page.read_text().replace("</body>", CHECKS + "</body>"))
    dom = _dom(probe, "--window-size=1400,900")
    found = json.loads(re.search(r'data-checks="([^"]*)"', dom).group(1).replace("&quot;", '"'))
    assert found["overflow"] <= 0, "the page is wider than a 1400 px window"
    assert found["dangling"] == 0, "a link of the page lands nowhere"
    assert found["sort"] == "ascending" and found["ascending"] == sorted(found["before"])
    assert found["descending"] == sorted(found["before"], reverse=True)
    assert found["markdown"] == [9, 10, 100]


def test_ablation_page_shows_shared_figures_once_within_budget(ablation):
    text = (ablation / "report.html").read_text()
    variants = len(json.loads((ablation / "ablation.json").read_text())["variants"])
    assert variants == 13
    # the depth stages' variants share their masks and depth map: drawn once, "same as" for the other 12
    for figure in ("figures_masks", "figures_depth"):
        assert len(re.findall(rf'alt="[^"]*: {figure}.png"', text)) == 1
        assert len(re.findall(rf'id="[^"]*-{figure.replace("_", "__")}" class="same"', text)) == variants - 1
    # at a quarter of the scene's size (the suite's budget of time): 2.1 MB here, 3.5 MB at full size (README)
    assert (ablation / "report.html").stat().st_size < 5_000_000
    assert "plotly" not in text.lower().split("interactive 3-d views")[0], "plotly.js belongs to the 3-D page"


@pytest.mark.slow
def test_report_3d_view_renders_in_headless_chromium(tmp_path):
    overrides = {"stereo.scale": 0.25, "disparity.num_disparities": 48, "figures.cloud_size": [320, 240]}
    graph = dagpipe.load_graph(ROOT / "graphs" / "v6.yaml", overrides)
    result = dagpipe.run(graph, cache=tmp_path / "cache", out_dir=tmp_path / "out" / "v6")
    branches = len(result.output("point_cloud").ids)
    assert (tmp_path / "out" / "v6" / "figures_clouds_3d.plotly.json").is_file()
    write_report(tmp_path / "out")
    views = tmp_path / "out" / "report_3d.html"
    assert 'href="report_3d.html"' in (tmp_path / "out" / "report.html").read_text()
    dom = _dom(views)
    assert 'class="plot-container plotly"' in dom, "plotly did not draw the view"
    assert re.search(r'class="gl-container"[^>]*>.*?<canvas', dom, re.S), "the WebGL scene has no canvas"
    assert 'class="no-webgl"' not in dom
    # one legend entry per branch: each can be toggled
    assert dom.count('class="legendtoggle"') == branches
    assert "<script src=" not in dom.split("<body", 1)[1], "the page loads nothing from outside"
