"""One self-contained HTML page from the outputs of runs.

``dagpipe report OUT_DIR`` reads what runs wrote: OUT_DIR is one run's out
directory (it holds ``run.json``) or a directory of them (an ablation's out
directory, or ``out/`` after several ``dagpipe run``). The page holds, with
every image embedded so it reads offline:

- the Markdown tables found in OUT_DIR (``ablation.md``, a comparison table);
- a table of the runs: stages ran and cached, and every scalar metric;
- bar charts of the scalar metrics across runs (also written beside the
  page as ``report_metrics.png``);
- box plots across runs of every per-item box statistic in the metrics: a
  list of records (``metrics["branches"]``) whose records hold a mapping with
  matplotlib's ``bxp`` keys (``q1, med, q3, whislo, whishi``), one panel per
  run and one box per record (labelled by its ``id``), also written as
  ``report_<list>_<field>.png``;
- the figures each run exported (outputs of type :class:`~dagpipe.data.Figures`),
  one section per figure, the runs side by side, then their interactive
  plotly views (plotly.js is embedded once, so the page works offline).

Runs appear in the order of ``ablation.json`` when OUT_DIR has one, else in
natural order of their directory names (v1, v2, ..., v10).
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from ._plotting import png_bytes, pyplot
from .errors import DagpipeError, OutputError
from .fileio import read_json
from .store import safe_component
from .tables import format_cell

__all__ = ["RunOutputs", "find_runs", "write_report"]

BOX_KEYS = frozenset({"q1", "med", "q3", "whislo", "whishi"})


@dataclass
class RunOutputs:
    """What one run left in its out directory."""

    name: str
    path: Path
    summary: dict[str, Any]
    figures: list[Path] = field(default_factory=list)
    views: list[Path] = field(default_factory=list)  # interactive plotly figures (JSON)

    @property
    def metrics(self) -> dict[str, Any]:
        return self.summary.get("metrics") or {}

    def scalars(self) -> dict[str, float]:
        return {
            k: v
            for k, v in self.metrics.items()
            if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        }


def _natural(text: str) -> list[Any]:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", text)]


def _read_run(path: Path, name: str) -> RunOutputs:
    try:
        summary = read_json(path / "run.json")
    except (OSError, ValueError) as exc:
        raise DagpipeError(f"{path / 'run.json'}: not a readable run summary ({exc})") from None
    try:
        index = read_json(path / ".dagpipe-outputs.json")
    except (OSError, ValueError):
        index = {}
    files = [
        path / f
        for entry in index.values()
        if entry.get("type") == "Figures"
        for f in entry.get("files", [])
        if (path / f).is_file()
    ]
    figures = [f for f in files if f.suffix == ".png"]
    views = [f for f in files if f.name.endswith(".plotly.json")]
    return RunOutputs(name, path, summary, figures, views)


def find_runs(root: str | os.PathLike[str]) -> list[RunOutputs]:
    """The runs under ``root`` (itself, or its subdirectories holding ``run.json``), in report order."""
    root = Path(root)
    if not root.is_dir():
        raise DagpipeError(f"{root}: no such directory (give the out directory of a run or of an ablation)")
    if (root / "run.json").is_file():
        return [_read_run(root, root.name)]
    dirs = {p.name: p for p in root.iterdir() if p.is_dir() and (p / "run.json").is_file()}
    order = sorted(dirs, key=_natural)
    try:
        listed = [v.get("dir") for v in read_json(root / "ablation.json")["variants"]]
        order = [d for d in listed if d in dirs] + [d for d in order if d not in listed]
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        pass
    if not order:
        raise DagpipeError(f"{root}: no run outputs here (a run's out directory holds run.json)")
    return [_read_run(dirs[d], d) for d in order]


def _grid(count: int, columns: int, size: tuple[float, float], **kwargs: Any):
    plt = pyplot()
    columns = max(1, min(columns, count))
    rows = -(-count // columns)
    figure, axes = plt.subplots(rows, columns, figsize=(size[0] * columns, size[1] * rows), squeeze=False, **kwargs)
    for extra in axes.flat[count:]:
        extra.set_axis_off()
    return figure, list(axes.flat)


def metric_bars(runs: Sequence[RunOutputs], metrics: Sequence[str] | None = None) -> bytes | None:
    """One bar chart per scalar metric, a bar per run (PNG), or None when no run has one."""
    names = list(metrics) if metrics else list(dict.fromkeys(k for r in runs for k in r.scalars()))
    names = [m for m in names if any(m in r.scalars() for r in runs)]
    if not names:
        return None
    figure, panels = _grid(len(names), 3, (max(3.5, 0.55 * len(runs) + 1.5), 2.8))
    labels = [r.name for r in runs]
    for axes, metric in zip(panels, names):
        values = [r.scalars().get(metric, math.nan) for r in runs]
        bars = axes.bar(range(len(runs)), values, color="#4c9be8")
        axes.bar_label(bars, labels=[f"{v:.4g}" if math.isfinite(v) else "" for v in values], fontsize=7)
        axes.set_xticks(range(len(runs)), labels, rotation=45 if len(runs) > 4 else 0, ha="right" if len(runs) > 4 else "center", fontsize=8)
        axes.set_title(metric, fontsize=10)
        axes.tick_params(axis="y", labelsize=8)
        axes.margins(y=0.15)
    figure.tight_layout()
    return png_bytes(figure)


def box_fields(runs: Sequence[RunOutputs]) -> list[tuple[str, str]]:
    """``(list key, field)`` pairs of the metrics that hold per-record box statistics."""
    found: dict[tuple[str, str], None] = {}
    for run in runs:
        for key, value in run.metrics.items():
            if not isinstance(value, list):
                continue
            for record in value:
                if isinstance(record, dict):
                    for name, item in record.items():
                        if isinstance(item, dict) and BOX_KEYS <= item.keys():
                            found[(key, name)] = None
    return list(found)


def box_plots(runs: Sequence[RunOutputs], key: str, name: str) -> bytes:
    """Box plots of ``metrics[key][i][name]`` across runs: a panel per run, a box per record (PNG)."""
    widest = max(len(r.metrics.get(key) or []) for r in runs)
    figure, panels = _grid(len(runs), 3, (max(3.0, 0.45 * widest + 1.2), 3.0), sharey=True)
    for axes, run in zip(panels, runs):
        stats = []
        for i, record in enumerate(run.metrics.get(key) or []):
            box = record.get(name) if isinstance(record, dict) else None
            if isinstance(box, dict) and BOX_KEYS <= box.keys() and all(isinstance(box[k], (int, float)) for k in BOX_KEYS):
                label = str(record.get("id", i))
                if isinstance(box.get("outliers"), int):  # the fliers themselves are not in the metrics
                    label += f"\n{box['outliers']} out"
                stats.append({**{k: box[k] for k in BOX_KEYS}, "label": label})
        if stats:
            axes.bxp(stats, showfliers=False, patch_artist=True, boxprops={"facecolor": "#a8cbee"})
        axes.set_title(run.name, fontsize=10)
        axes.tick_params(labelsize=8)
    panels[0].set_ylabel(name, fontsize=9)
    figure.suptitle(f"{name}, one box per item of '{key}'", fontsize=11)
    figure.tight_layout()
    return png_bytes(figure)


def _html_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(format_cell(v))}</td>" for v in row) + "</tr>" for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def markdown_table(text: str) -> str | None:
    """A Markdown pipe table as an HTML table (None when ``text`` is not one)."""
    lines = [line.strip() for line in text.strip().splitlines()]
    if len(lines) < 2 or not all(line.startswith("|") and line.endswith("|") for line in lines):
        return None
    if not re.fullmatch(r"\|(\s*:?-+:?\s*\|)+", lines[1]):
        return None

    def cells(line: str) -> list[str]:
        return [c.strip() for c in line[1:-1].split("|")]

    return _html_table(cells(lines[0]), [cells(line) for line in lines[2:]])


def _script_json(path: Path) -> str:
    """A JSON file's text, safe inside a <script> element (no '</' can end it early)."""
    text = path.read_text()
    try:
        json.loads(text)  # a broken file is an error here, not a blank plot
    except ValueError as exc:
        raise DagpipeError(f"{path}: not a plotly figure (invalid JSON: {exc})") from None
    return text.replace("</", "<\\/")


def _image(data: bytes, alt: str) -> str:
    encoded = base64.b64encode(data).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{encoded}">'


_STYLE = """
body{font-family:system-ui,sans-serif;margin:2em;color:#222;max-width:1600px}
h1{font-size:1.6em}h2{font-size:1.25em;border-bottom:1px solid #ddd;padding-bottom:.2em;margin-top:2em}
table{border-collapse:collapse;font-size:.85em;margin:1em 0}
th,td{border:1px solid #ccc;padding:.25em .6em;text-align:right}th{background:#f3f3f3}
td:first-child,th:first-child{text-align:left}
img{max-width:100%;height:auto}
.runs{display:grid;grid-template-columns:repeat(auto-fill,minmax(520px,1fr));gap:1em}
figure{margin:0}figcaption{font-weight:600;margin:.3em 0}
"""


def write_report(
    root: str | os.PathLike[str],
    output: str | os.PathLike[str] | None = None,
    *,
    metrics: Sequence[str] | None = None,
    title: str | None = None,
) -> Path:
    """Write the HTML report of the runs under ``root``; returns its path (default ``root/report.html``)."""
    root = Path(root)
    runs = find_runs(root)
    output = Path(output) if output is not None else root / "report.html"
    title = title or f"dagpipe report: {root.resolve().name}"
    parts = [f"<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>{html.escape(title)}</title>",
             f"<style>{_STYLE}</style></head><body><h1>{html.escape(title)}</h1>"]

    tables = []
    for path in sorted(root.glob("*.md")):
        # a file may hold several tables, blank lines between them
        converted = [markdown_table(block) for block in re.split(r"\n\s*\n", path.read_text(errors="replace"))]
        if any(converted):
            tables.append(f"<h3>{html.escape(path.name)}</h3>" + "".join(c for c in converted if c))
    if tables:
        parts.append("<h2>Tables</h2>" + "".join(tables))

    columns = list(dict.fromkeys(k for r in runs for k in r.scalars()))
    rows = []
    for run in runs:
        stages = run.summary.get("stages") or []
        ran = sum(1 for s in stages if s.get("status") == "ran")
        seconds = sum(float(s.get("seconds") or 0) for s in stages)
        rows.append([run.name, run.summary.get("graph", ""), ran, len(stages) - ran, round(seconds, 3), *(run.scalars().get(c) for c in columns)])
    parts.append("<h2>Runs</h2>" + _html_table(["run", "graph", "ran", "cached", "seconds", *columns], rows))

    charts: dict[str, bytes] = {}  # the figures across runs, also written beside the page as PNGs
    bars = metric_bars(runs, metrics)
    if bars is not None:
        charts["report_metrics.png"] = bars
        parts.append("<h2>Metrics across runs</h2>" + _image(bars, "metrics across runs"))
    for key, name in box_fields(runs):
        charts[f"report_{safe_component(key)}_{safe_component(name)}.png"] = box = box_plots(runs, key, name)
        parts.append(f"<h2>{html.escape(name)} ({html.escape(key)})</h2>" + _image(box, f"{name} box plots"))

    by_name: dict[str, list[tuple[RunOutputs, Path]]] = {}
    for run in runs:
        for path in run.figures:
            by_name.setdefault(path.name, []).append((run, path))
    for name, shown in by_name.items():
        items = "".join(
            f"<figure><figcaption>{html.escape(run.name)}</figcaption>{_image(path.read_bytes(), f'{run.name}: {name}')}</figure>"
            for run, path in shown
        )
        parts.append(f"<h2>{html.escape(Path(name).stem)}</h2><div class=\"runs\">{items}</div>")
    views = [(run, path) for run in runs for path in run.views]
    if views:
        import plotly.offline

        # plotly.js inline, once: the page works offline
        parts.append(f"<script>{plotly.offline.get_plotlyjs()}</script>")
        by_view: dict[str, list[tuple[RunOutputs, Path]]] = {}
        for run, path in views:
            by_view.setdefault(path.name, []).append((run, path))
        for name, shown in by_view.items():
            parts.append(f"<h2>{html.escape(name.removesuffix('.plotly.json'))} (interactive)</h2>")
            for index, (run, path) in enumerate(shown):
                element = f"view-{len(parts)}-{index}"
                parts.append(
                    f"<figure><figcaption>{html.escape(run.name)}</figcaption><div id=\"{element}\" class=\"view\"></div></figure>"
                    f"<script>(function(){{var f={_script_json(path)};"
                    f"Plotly.newPlot('{element}',f.data,f.layout,{{responsive:true}});}})();</script>"
                )
    parts.append("</body></html>\n")

    from .fileio import write_atomic, write_text

    try:
        output.parent.mkdir(parents=True, exist_ok=True)
        for chart, data in charts.items():
            write_atomic(output.parent / chart, data)
        write_text(output, "".join(parts))
    except OSError as exc:
        raise OutputError(f"cannot write the report: {exc.strerror or exc}", path=str(output)) from None
    return output
