"""dagpipe report: one self-contained HTML page from runs' out directories."""

from __future__ import annotations

import base64
import re
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest

from dagpipe.cli import main
from tests.conftest import ROOT, write

GRAPH = """
name: plotted
nodes:
  make: {stage: toy_make, config: {n: 200}}
  scale: {stage: toy_scale, inputs: {numbers: make}, config: {factor: 3}}
  plot: {stage: toy_plot, inputs: {numbers: scale}}
  metrics: {stage: toy_boxes, inputs: {numbers: scale}}
outputs: [plot, metrics]
"""

SPEC = """
name: plotted_ablation
base: plotted.yaml
sweeps:
  - {scale.factor: [2, 5]}
"""


class Page(HTMLParser):
    """The parts of the page the tests look at; fails on unbalanced tags."""

    VOID = {"meta", "img", "br", "hr", "link", "input", "wbr"}

    def __init__(self) -> None:
        super().__init__()
        self.stack: list[str] = []
        self.images: list[dict[str, str]] = []
        self.headings: list[str] = []
        self.tables = 0
        self._heading = False

    def handle_starttag(self, tag, attrs):
        if tag == "img":
            self.images.append(dict(attrs))
        if tag == "table":
            self.tables += 1
        if tag in ("h2", "h3"):
            self._heading = True
            self.headings.append("")
        if tag not in self.VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        assert self.stack and self.stack[-1] == tag, f"unbalanced </{tag}> after {self.stack[-3:]}"
        self.stack.pop()
        if tag in ("h2", "h3"):
            self._heading = False

    def handle_data(self, data):
        if self._heading:
            self.headings[-1] += data


def parse(path: Path) -> Page:
    text = path.read_text(encoding="utf-8")
    assert text.startswith("<!DOCTYPE html>")
    page = Page()
    page.feed(text)
    page.close()
    assert page.stack == []
    return page


def decode_png(image: dict[str, str]) -> np.ndarray:
    prefix = "data:image/png;base64,"
    assert image["src"].startswith(prefix), "images are embedded, never linked"
    data = base64.b64decode(image["src"][len(prefix) :])
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pixels = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert pixels is not None and pixels.shape[0] > 20 and pixels.shape[1] > 20
    return pixels


class TestReport:
    @pytest.mark.slow
    def test_ablation_report(self, tmp_path, capsys):
        write(tmp_path / "plotted.yaml", GRAPH)
        spec = write(tmp_path / "spec.yaml", SPEC)
        out = tmp_path / "out"
        assert main(["ablate", str(spec), "--cache", str(tmp_path / "cache"), "--out", str(out), "-q"]) == 0
        assert sorted(p.name for p in out.iterdir()) == [
            "ablation.csv",
            "ablation.json",
            "ablation.md",
            "base",
            "factor=2",
            "factor=5",
        ]  # before the report
        assert (out / "factor=5" / "plot_hist.png").read_bytes()[:4] == b"\x89PNG"
        # ablation.md says what changed as `dagpipe diff` says it
        assert "| scale.factor: 3 -> 2 |" in (out / "ablation.md").read_text()
        assert main(["report", str(out)]) == 0
        text = (out / "report.html").read_text()
        page = parse(out / "report.html")
        # the runs table holds ablation.md's rows: one table, not two
        assert page.tables == 1
        assert page.headings[:2] == ["Runs", "What changed (against base)"]
        assert "Metrics across runs" in page.headings and "plot_hist" in page.headings
        assert "box per part" in page.headings  # the box statistic's title in words: field "box" of "parts"
        # what changed, in the table and run by run: the config field with both values
        assert text.count("scale.factor: 3 -&gt; 2") == 2 and text.count("scale.factor: 3 -&gt; 5") == 2
        # every link of the table of contents lands on an element of the page
        ids = set(re.findall(r'id="([^"]+)"', text))
        assert all(target in ids for target in re.findall(r'href="#([^"]+)"', text))
        alts = [image["alt"] for image in page.images]
        # one chart per metric that differs ('mean'), the box plots, then each run's figure in the spec's order
        assert alts == ["mean", "box per part", "base: plot_hist.png", "factor=2: plot_hist.png", "factor=5: plot_hist.png"]
        for image in page.images:
            decode_png(image)
        # the charts are PNG files beside the page too
        prefix = "data:image/png;base64,"
        assert (out / "report_metric_mean.png").read_bytes() == base64.b64decode(page.images[0]["src"][len(prefix) :])
        assert (out / "report_parts_box.png").read_bytes()[:4] == b"\x89PNG"
        # the embedded figure is the exported file
        assert base64.b64decode(page.images[-1]["src"][len(prefix) :]) == (out / "factor=5" / "plot_hist.png").read_bytes()

    def test_single_run_and_custom_output(self, tmp_path):
        graph = write(tmp_path / "plotted.yaml", GRAPH)
        run_dir = tmp_path / "run"
        assert main(["run", str(graph), "--cache", str(tmp_path / "cache"), "--out", str(run_dir), "-q"]) == 0
        target = tmp_path / "pages" / "one.html"
        assert main(["report", str(run_dir), "-o", str(target), "--metrics", "mean", "--title", "one run"]) == 0
        page = parse(target)
        # one run: its values listed, not charted; the box plots and the figure
        assert page.tables == 1 and len(page.images) == 2
        assert "<title>one run</title>" in target.read_text() and "Values: mean = " in target.read_text()

    def test_a_metric_no_run_reports_is_named(self, tmp_path, capsys):
        graph = write(tmp_path / "plotted.yaml", GRAPH)
        run_dir = tmp_path / "run"
        assert main(["run", str(graph), "--cache", str(tmp_path / "cache"), "--out", str(run_dir), "-q"]) == 0
        capsys.readouterr()
        assert main(["report", str(run_dir), "-o", str(tmp_path / "r.html"), "--metrics", "maen"]) == 2
        err = capsys.readouterr().err
        assert "no run reports the metric 'maen'" in err and "mean" in err and not (tmp_path / "r.html").exists()

    @pytest.mark.slow
    def test_identical_figures_are_shown_once(self, tmp_path):
        graph = write(tmp_path / "plotted.yaml", GRAPH)
        for name, factor in (("a", 3), ("b", 3), ("c", 4)):
            assert (
                main(
                    [
                        "run",
                        str(graph),
                        "--cache",
                        str(tmp_path / "cache"),
                        "--out",
                        str(tmp_path / "out" / name),
                        "-q",
                        "--set",
                        f"scale.factor={factor}",
                    ]
                )
                == 0
            )
        assert main(["report", str(tmp_path / "out")]) == 0
        text = (tmp_path / "out" / "report.html").read_text()
        alts = [i["alt"] for i in parse(tmp_path / "out" / "report.html").images]
        assert [a for a in alts if a.endswith("plot_hist.png")] == ["a: plot_hist.png", "c: plot_hist.png"]
        assert 'id="b-plot__hist" class="same"' in text and 'same as <a href="#a-plot__hist">a</a>' in text
        assert "the same graph" in text  # b against a

    def test_markdown_is_escaped_and_numbers_sort_as_numbers(self, tmp_path):
        graph = write(tmp_path / "plotted.yaml", GRAPH)
        out = tmp_path / "out"
        assert main(["run", str(graph), "--cache", str(tmp_path / "cache"), "--out", str(out / "a"), "-q"]) == 0
        (out / "notes.md").write_text("| what | n |\n|---|---:|\n| <img src=x onerror=alert(1)> | 10 |\n| a \\| b | 9 |\n")
        assert main(["report", str(out)]) == 0
        text = (out / "report.html").read_text()
        assert "<img src=x" not in text and "&lt;img src=x onerror=alert(1)&gt;" in text
        assert '<td data-value="10.0">10</td>' in text and "<td>a | b</td>" in text

    def test_a_block_the_templates_do_not_know_is_an_error_not_a_gap(self):
        """Sections are lists of blocks drawn by templates/blocks.html.j2; a block of another kind (a new
        section's builder out of step with the templates) must fail the report, not vanish from it."""
        import jinja2

        from dagpipe.presentation.report import _render

        sections = [{"id": "s", "heading": "S", "blocks": [{"kind": "chart_of_the_future"}]}]
        with pytest.raises(jinja2.UndefinedError, match="not_a_known_kind"):
            _render("report.html.j2", title="t", sections=sections)

    def test_the_tables_dagpipe_wrote_come_from_their_json_not_their_markdown(self, tmp_path, capsys):
        """compare --markdown writes the table as JSON beside it; the report reads that (the values, printed as the
        tables print them, sorting by the value), never the Markdown back; statistics and tuning from their JSON."""
        import json

        from dagpipe.studies.benchmark import Statistics

        graph = write(tmp_path / "plotted.yaml", GRAPH)
        out = tmp_path / "out"
        assert main(["run", str(graph), "--cache", str(tmp_path / "cache"), "--out", str(out / "a"), "-q"]) == 0
        command = [
            "compare",
            str(graph),
            "--cache",
            str(tmp_path / "cache"),
            "--markdown",
            str(out / "table.md"),
            "--columns",
            "mean",
            "-q",
        ]
        assert main(command) == 0
        capsys.readouterr()
        table = json.loads((out / "table.json").read_text())
        assert table["format"] == "dagpipe-table/1" and table["columns"] == ["graph", "mean"]
        (out / "table.md").write_text("| graph | mean |\n|---|---:|\n| edited by hand | 0 |\n")  # not what the report reads
        row = {
            "variant": "v1",
            "condition": "all",
            "metric": "mean",
            "mean": 1.5,
            "low": 1.0,
            "high": 2.0,
            "units": 3,
            "scenes": 3,
            "seeds": 3,
        }
        Statistics(("mean",), [row], []).write(out)
        (out / "statistics.md").unlink()
        assert main(["report", str(out)]) == 0
        text = (out / "report.html").read_text()
        mean = table["rows"][0]["mean"]
        assert f'<td data-value="{mean!r}">' in text and "edited by hand" not in text
        assert "1.5 [1, 2]" in text  # the statistics' table, drawn from statistics.json alone

    def test_a_markdown_file_named_json_is_refused_before_anything_runs(self, tmp_path, capsys):
        graph = write(tmp_path / "plotted.yaml", GRAPH)
        assert main(["compare", str(graph), "--cache", str(tmp_path / "cache"), "--markdown", str(tmp_path / "table.json"), "-q"]) == 2
        assert "its JSON goes beside it as table.json" in capsys.readouterr().err
        assert not (tmp_path / "cache").exists() and not (tmp_path / "table.json").exists()

    def test_anchors_never_collide(self):
        from dagpipe.presentation.report import anchor

        names = [("a.b",), ("a_b",), ("a-b", "c"), ("a", "b-c"), ("a b",), ("ab",)]
        ids = [anchor(*n) for n in names]
        assert len(set(ids)) == len(ids) and all(__import__("re").fullmatch(r"[A-Za-z0-9_-]+", i) for i in ids)

    def test_a_metric_that_became_nan_is_a_change(self, tmp_path):
        import json

        from dagpipe.studies.diff import diff, side_of_run

        graph = write(tmp_path / "plotted.yaml", GRAPH)
        out = tmp_path / "out"
        for name in ("a", "b"):
            assert main(["run", str(graph), "--cache", str(tmp_path / "cache"), "--out", str(out / name), "-q"]) == 0
        summary = json.loads((out / "b" / "run.json").read_text())
        summary["metrics"]["mean"] = float("nan")
        (out / "b" / "run.json").write_text(json.dumps(summary, allow_nan=True))
        moved = diff(side_of_run(out / "a"), side_of_run(out / "b")).metrics
        assert [m for m, _, _ in moved] == ["mean"]
        assert main(["report", str(out)]) == 0
        text = (out / "report.html").read_text()
        assert ">nan</td>" in text and 'alt="mean"' in text  # in the table and charted, not dropped

    @pytest.mark.slow
    def test_an_older_run_json_keeps_its_stage_differences(self, tmp_path):
        import json

        other = GRAPH.replace(
            "  metrics: {stage: toy_boxes, inputs: {numbers: scale}}",
            "  again: {stage: toy_scale, inputs: {numbers: scale}}\n  metrics: {stage: toy_boxes, inputs: {numbers: again}}",
        )
        out = tmp_path / "out"
        for name, text in (("a", GRAPH), ("b", other)):
            graph = write(tmp_path / f"{name}.yaml", text)
            assert main(["run", str(graph), "--cache", str(tmp_path / "cache"), "--out", str(out / name), "-q"]) == 0
            summary = json.loads((out / name / "run.json").read_text())
            for stage in summary["stages"]:  # as dagpipe wrote it before configs were recorded
                stage.pop("config"), stage.pop("inputs")
            (out / name / "run.json").write_text(json.dumps(summary))
        assert main(["report", str(out)]) == 0
        text = (out / "report.html").read_text()
        assert "added again (toy_scale)" in text and "not recorded in an older run.json" in text

    def test_units_and_titles_from_names(self):
        from dagpipe.presentation.report import box_title, unit_of

        assert unit_of("avg_range_mm", [1.5]) == "mm" and unit_of("width_px", [3.0]) == "px"
        assert unit_of("thin_branches", [0, 2]) == "count" and unit_of("avg_recall", [0.5, 1.0]) == "fraction"
        assert unit_of("score", [0.5, 3.0]) == ""
        assert box_title("branches", "depth_box_mm") == "depth per branch (mm)"

    @pytest.mark.slow
    def test_an_ablations_report_holds_its_variants_not_folders_left_by_an_earlier_one(self, tmp_path):
        graph = write(tmp_path / "plotted.yaml", GRAPH)
        out = tmp_path / "out"
        assert main(["run", str(graph), "--cache", str(tmp_path / "cache"), "--out", str(out / "leftover"), "-q"]) == 0
        write(tmp_path / "spec.yaml", SPEC)
        assert main(["ablate", str(tmp_path / "spec.yaml"), "--cache", str(tmp_path / "cache"), "--out", str(out), "-q"]) == 0
        from dagpipe.presentation.report import find_runs

        assert [r.name for r in find_runs(out)] == ["base", "factor=2", "factor=5"]

    @pytest.mark.slow
    def test_runs_in_natural_order(self, tmp_path):
        graph = write(tmp_path / "plotted.yaml", GRAPH)
        for name in ("v10", "v2", "v1"):
            assert main(["run", str(graph), "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "out" / name), "-q"]) == 0
        assert main(["report", str(tmp_path / "out")]) == 0
        text = (tmp_path / "out" / "report.html").read_text()
        order = [text.index(f'id="{name}-plot__hist"') for name in ("v1", "v2", "v10")]
        assert order == sorted(order)

    @pytest.mark.slow
    @pytest.mark.parametrize("case", ["missing", "empty", "broken"])
    def test_bad_directory_is_one_clear_error(self, tmp_path, case):
        target = tmp_path / "out"
        if case != "missing":
            target.mkdir()
        if case == "broken":
            (target / "run.json").write_text("{not json")
        proc = subprocess.run([sys.executable, "-m", "dagpipe", "report", str(target)], capture_output=True, text=True, cwd=ROOT)
        assert proc.returncode != 0 and "Traceback" not in proc.stderr
        assert str(target) in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
        assert not (target / "report.html").exists()
