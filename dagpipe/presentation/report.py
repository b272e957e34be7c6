"""An HTML report of runs, read as a scientist reads it: what differs between the runs, and what it did.

``dagpipe report OUT_DIR`` reads what runs wrote: OUT_DIR is one run's out
directory (it holds ``run.json``) or a directory of them (an ablation's out
directory, or ``out/`` after several ``dagpipe run``). The page
(``report.html``), with every image embedded so it reads offline, holds:

- a table of contents;
- the runs: a sortable table (sticky header, scrolling inside the page)
  with what changed against the first run (:mod:`dagpipe.studies.diff`), stages ran
  and cached, and every scalar metric; each run links to its figures;
- what changed, run by run: the graph's differences and the metrics that
  moved;
- the tables found in OUT_DIR: those dagpipe wrote from their JSON
  (``FILE.json`` of ``compare --markdown FILE``, ``statistics.json``,
  ``tuning.json``), never their Markdown read back; a Markdown table of the
  user's own as it is (``ablation.md`` is left out when ``ablation.json`` is
  there: the runs table holds the same rows);
- one chart per scalar metric that differs between runs (a bar per run,
  the unit on the axis, a line at the first run's value); metrics equal in
  every run are listed once;
- box plots of every per-item box statistic in the metrics (a list of
  records whose records hold a mapping with
  matplotlib's ``bxp`` keys ``q1, med, q3, whislo, whishi``): a panel per
  run on one shared axis;
- the figures each run exported (outputs of type :class:`~dagpipe.model.data.Figures`),
  one section per figure, the runs side by side at the size they were
  drawn; a figure identical to an earlier run's is shown once ("same as").

For the frames of a dataset (OUT_DIR holds ``dataset.json``), box plots give
way to series over the frames, as the stage packages declare them
(:class:`Series`, their ``REPORT_SERIES``; the report itself knows no
pipeline words). Only the figures of six evenly spaced frames are shown
(each frame's folder holds its own).

The charts are also written beside the page as PNGs. Interactive views
(plotly) go to a second page, ``report_3d.html``, with plotly.js embedded
once, so the main page stays small.

The page is drawn by Jinja2 templates (``templates/``): this module turns
what the runs wrote into sections of typed blocks (tables, charts,
paragraphs, the changes, the runs' figures), and ``blocks.html.j2`` draws
each kind, escaping every value.

Units are read from a metric's name: ``_mm``, ``_px``, ``_deg``, ``_s``,
``_m`` suffixes; otherwise integers are counts and values within [0, 1]
fractions. Runs appear in the order of ``ablation.json`` when OUT_DIR has
one, else in natural order of their directory names (v1, v2, ..., v10).
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from dagpipe._plotting import png_bytes, pyplot
from dagpipe.errors import DagpipeError, InputError, OutputError
from dagpipe.fileio import read_json, safe_component, write_atomic, write_text
from dagpipe.model.graph import did_you_mean
from dagpipe.model.registry import declarations
from dagpipe.studies.benchmark import Statistics
from dagpipe.studies.diff import change_text, diff, relative_change, side_of_run
from dagpipe.tables import TABLE_FORMAT, format_cell, numeric

__all__ = ["RunOutputs", "find_runs", "write_report"]

BOX_KEYS = frozenset({"q1", "med", "q3", "whislo", "whishi"})

_DATASET_FIGURES = 6  # a dataset's report shows the figures of this many frames (each frame's folder has all)

_UNITS = {"_mm": "mm", "_px": "px", "_deg": "degrees", "_s": "s", "_m": "m"}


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
        """The numeric metrics (NaN and infinities kept: a metric that went NaN is shown so, not dropped)."""
        return numeric(self.metrics)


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
    files = [path / f for entry in index.values() if entry.get("type") == "Figures" for f in entry.get("files", []) if (path / f).is_file()]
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
    try:  # an ablation's variants are those it lists: folders an earlier ablation left here are not part of it
        listed = [v.get("dir") for v in read_json(root / "ablation.json")["variants"]]
        order = [d for d in listed if d in dirs] or order
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        pass
    try:  # a dataset's frames are those of its last run: older frames left in the folder are not part of it
        frames = [safe_component(str(f["name"])) for f in read_json(root / "dataset.json")["frames"]]
        order = [d for d in frames if d in dirs] or order
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        pass
    if not order:
        raise DagpipeError(f"{root}: no run outputs here (a run's out directory holds run.json)")
    return [_read_run(dirs[d], d) for d in order]


def unit_of(name: str, values: Sequence[float]) -> str:
    """A metric's unit from its name's suffix; else ``count`` for integers, ``fraction`` within [0, 1]."""
    for suffix, unit in _UNITS.items():
        if name.endswith(suffix):
            return unit
    if values and all(isinstance(v, int) for v in values):
        return "count"
    if values and all(0.0 <= v <= 1.0 for v in values):
        return "fraction"
    return ""


def metric_chart(metric: str, names: Sequence[str], values: Sequence[float]) -> bytes:
    """One metric across runs: a dot per run on a line from the first run's value (dashed), the unit on the
    axis. Dots, not bars: an ablation's effects are small against the values, and a bar axis would
    have to start at zero; NaN is written where a run's value is not a number."""
    from matplotlib.ticker import MaxNLocator  # lazy, for start-up: matplotlib

    plt = pyplot()
    figure, axes = plt.subplots(figsize=(4.2, 0.8 + 0.24 * len(names)))
    rows = list(range(len(names)))
    base = values[0] if values and math.isfinite(values[0]) else None
    finite = [v for v in values if math.isfinite(v)]
    low, high = (min(finite), max(finite)) if finite else (0.0, 1.0)
    pad = 0.08 * (high - low) or 0.05 * max(abs(high), 1e-12)
    if base is not None:
        axes.axvline(base, color="#555555", linestyle="--", linewidth=0.8)
    for row, value in zip(rows, values):
        if not math.isfinite(value):
            axes.text(low, row, "NaN" if math.isnan(value) else format_cell(value), va="center", fontsize=7, color="#b00020")
            continue
        if base is not None:
            axes.plot([base, value], [row, row], color="#8ab8e6", linewidth=2, solid_capstyle="butt")
        axes.plot([value], [row], "o", color="#1f5f9e" if row == 0 else "#2b7bd0", markersize=4)
        right = value >= (base if base is not None else low)
        axes.annotate(
            format_cell(value),
            (value, row),
            xytext=(5 if right else -5, 0),
            textcoords="offset points",
            ha="left" if right else "right",
            va="center",
            fontsize=7,
        )
    axes.set_xlim(low - 3 * pad, high + 3 * pad)
    axes.set_ylim(len(names) - 0.5, -0.5)  # the first run on top, as in the table
    axes.set_yticks(rows, list(names), fontsize=7)
    axes.xaxis.set_major_locator(MaxNLocator(4))
    axes.set_title(metric, fontsize=9)
    axes.set_xlabel(unit_of(metric, finite) or "value", fontsize=8)
    axes.tick_params(axis="x", labelsize=7)
    axes.grid(axis="x", color="#eeeeee", linewidth=0.6)
    figure.tight_layout()
    return png_bytes(figure)


def interval_chart(metric: str, rows: Sequence[dict[str, Any]]) -> bytes:
    """A benchmark's metric per variant: the mean and its 95 % interval, one series per condition (all pooled in black)."""
    plt = pyplot()
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    conditions = list(dict.fromkeys(r["condition"] for r in rows))
    conditions = ["all", *[c for c in conditions if c != "all"]]
    figure, axes = plt.subplots(figsize=(max(3.9, 0.55 * len(variants) + 2.2), 2.9))
    width = 0.7 / max(len(conditions), 1)
    colours = plt.get_cmap("tab10")
    for k, condition in enumerate(conditions):
        mine = {r["variant"]: r for r in rows if r["condition"] == condition and math.isfinite(r["mean"])}
        xs = [i - 0.35 + width * (k + 0.5) for i, v in enumerate(variants) if v in mine]
        means = [mine[v]["mean"] for v in variants if v in mine]
        errors = [
            [mine[v]["mean"] - mine[v]["low"] for v in variants if v in mine],
            [mine[v]["high"] - mine[v]["mean"] for v in variants if v in mine],
        ]
        colour = "black" if condition == "all" else colours(k % 10)
        axes.errorbar(xs, means, yerr=errors, fmt="o", markersize=3, capsize=2, color=colour, label=condition, linewidth=1)
    axes.set_xticks(range(len(variants)), variants, fontsize=7)
    axes.set_title(f"{metric}: mean and 95 % interval", fontsize=9)
    axes.set_ylabel(unit_of(metric.split("@")[0], [r["mean"] for r in rows if math.isfinite(r["mean"])]) or "value", fontsize=8)
    axes.tick_params(axis="y", labelsize=7)
    if len(conditions) > 1:
        axes.legend(fontsize=6, ncol=2, frameon=False)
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


def _singular(word: str) -> str:
    if word.endswith("ies"):
        return word[:-3] + "y"
    if word.endswith(("ches", "shes", "sses", "xes")):
        return word[:-2]
    return word[:-1] if word.endswith("s") and not word.endswith("ss") else word


def box_title(key: str, name: str) -> str:
    """``depth_box_mm`` of ``branches`` reads "depth per branch (mm)"."""
    unit = next((u for s, u in _UNITS.items() if name.endswith(s)), "")
    quantity = name.removesuffix(next((s for s in _UNITS if name.endswith(s)), "")).replace("_box", "").replace("_", " ").strip()
    return f"{quantity or name} per {_singular(key).replace('_', ' ')}" + (f" ({unit})" if unit else "")


def box_plots(runs: Sequence[RunOutputs], key: str, name: str) -> bytes:
    """Box plots of ``metrics[key][i][name]`` across runs: a panel per run, a box per record, one shared axis (PNG)."""
    widest = max(len(r.metrics.get(key) or []) for r in runs)
    panel = max(2.6, 0.4 * widest + 1.0)
    columns = max(1, min(len(runs), int(12.5 // panel)))  # the figure stays within a 1400 px page
    plt = pyplot()
    rows = -(-len(runs) // columns)
    figure, grid = plt.subplots(rows, columns, figsize=(panel * columns, 2.8 * rows + 0.5), squeeze=False, sharey=True)
    panels = list(grid.flat)
    for extra in panels[len(runs) :]:
        extra.set_axis_off()
    unit = next((u for s, u in _UNITS.items() if name.endswith(s)), "")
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
        else:
            axes.text(0.5, 0.5, "no values", ha="center", va="center", transform=axes.transAxes, fontsize=9)
        axes.set_title(run.name, fontsize=9)
        axes.tick_params(labelsize=7)
    for row in range(rows):
        panels[row * columns].set_ylabel(unit or name, fontsize=8)
    figure.suptitle(box_title(key, name), fontsize=10)
    figure.tight_layout()
    return png_bytes(figure)


@dataclass(frozen=True)
class Series:
    """What a stage package declares the report draws over a dataset's frames (its ``REPORT_SERIES``, a list of
    mappings of these fields): in each frame's summary, the list ``records``; per record, ``key`` names a series (a
    colour); ``x`` is the summary's field along the frames (their position when a frame lacks it); a quantity ``q``
    is drawn when a record holds ``marker + q``, each of ``variants`` (field prefix, label, ``points``, ``line``
    or ``dashed``) one way."""

    records: str
    key: str
    x: str
    marker: str
    variants: tuple[tuple[str, str, str], ...]

    @classmethod
    def declared(cls) -> list["Series"]:

        found = []
        for entry in (e for declared in declarations("REPORT_SERIES") for e in declared):
            try:
                found.append(
                    cls(
                        str(entry["records"]),
                        str(entry["key"]),
                        str(entry["x"]),
                        str(entry["marker"]),
                        tuple((str(p), str(label), str(style)) for p, label, style in entry["variants"]),
                    )
                )
            except (KeyError, TypeError, ValueError) as exc:
                raise DagpipeError(f"a stage package's REPORT_SERIES entry {entry!r} is not one the report can draw ({exc})") from None
        return found


_STYLES: dict[str, dict[str, Any]] = {
    "points": {"linestyle": "none", "marker": "o", "markersize": 3},
    "line": {"linewidth": 1.8},
    "dashed": {"linestyle": "--", "linewidth": 1.0},
}


def series_fields(runs: Sequence[RunOutputs], series: Series) -> list[str]:
    """The quantities a dataset's records hold beside their ``marker`` variant (``q`` beside ``fused_q``), in record order."""
    found: dict[str, None] = {}
    for run in runs:
        for record in run.metrics.get(series.records) or []:
            if isinstance(record, dict) and record.get(series.key) is not None:
                for name in record:
                    if name.startswith(series.marker) and name[len(series.marker) :] in record:
                        found.setdefault(name[len(series.marker) :])
    return list(found)


def series_chart(runs: Sequence[RunOutputs], series: Series, quantity: str) -> bytes:
    """A quantity over a dataset's frames, a colour per series, each variant drawn its way."""
    times = [r.metrics.get(series.x) for r in runs]
    timed = all(isinstance(t, (int, float)) and math.isfinite(t) for t in times)
    xs = [float(t) for t in times if t is not None] if timed else [float(i) for i in range(len(runs))]
    points: dict[Any, dict[str, list[tuple[float, float]]]] = {}
    for x, run in zip(xs, runs):
        for record in run.metrics.get(series.records) or []:
            name = record.get(series.key) if isinstance(record, dict) else None
            if name is None:
                continue
            for prefix, label, _ in series.variants:
                value = record.get(prefix + quantity)
                if isinstance(value, (int, float)) and math.isfinite(value):
                    points.setdefault(name, {}).setdefault(label, []).append((x, float(value)))
    plt = pyplot()
    figure, axes = plt.subplots(figsize=(7.0, 3.4))
    colours = plt.get_cmap("tab10")
    named = next((label for _, label, style in series.variants if style == "line"), series.variants[0][1])
    for i, (name, variants) in enumerate(sorted(points.items(), key=lambda item: str(item[0]))):
        colour = colours(i % 10)
        for _, label, style in series.variants:
            drawn = sorted(variants.get(label, []))
            if drawn:
                axes.plot(*zip(*drawn), color=colour, label=f"{series.key} {name}" if label == named else None, **_STYLES.get(style, {}))
    handles, labels = axes.get_legend_handles_labels()
    from matplotlib.lines import Line2D  # lazy, for start-up: matplotlib

    kinds = [Line2D([], [], color="#555555", label=label, **_STYLES.get(style, {})) for _, label, style in series.variants]
    axes.legend(handles=kinds + handles[:10], fontsize=7, ncol=2, loc="best")
    unit = unit_of(series.x, [])
    axes.set_xlabel(f"{series.x.removesuffix('_' + unit)} ({unit})" if timed and unit else series.x if timed else "frame", fontsize=8)
    axes.set_ylabel(unit_of(quantity, []) or quantity, fontsize=8)
    axes.set_title(f"{quantity} per {series.key} over the frames", fontsize=9)
    axes.tick_params(labelsize=7)
    axes.grid(color="#eeeeee", linewidth=0.6)
    figure.tight_layout()
    return png_bytes(figure)


Block = dict[str, Any]  # a piece of a section, drawn by the macro of its "kind" in templates/blocks.html.j2
Section = tuple[str, str, list[Block]]  # (element id, heading, blocks)


def markdown_table(text: str) -> Block | None:
    """A Markdown pipe table as a table block (None when ``text`` is not one)."""
    lines = [line.strip() for line in text.strip().splitlines()]
    if len(lines) < 2 or not all(line.startswith("|") and line.endswith("|") for line in lines):
        return None
    if not re.fullmatch(r"\|(\s*:?-+:?\s*\|)+", lines[1]):
        return None

    def cells(line: str) -> list[str]:
        # a pipe inside a cell is written \\| (tables.render does so)
        return [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", line[1:-1])]

    def value(text: str) -> Any:
        try:
            return float(text)
        except ValueError:
            return text

    return _table(cells(lines[0]), [[_cell(value(c), c) for c in cells(line)] for line in lines[2:]])


def _table(header: Sequence[str], rows: Sequence[Sequence[Block]]) -> Block:
    """A sortable table in a scrolling box (its cells from :func:`_cell`)."""
    return {"kind": "table", "header": [str(h) for h in header], "rows": rows}


def _cell(value: Any, text: str | None = None, *, href: str | None = None, css: str | None = None) -> Block:
    """A table cell: sorted by ``value`` where it is a finite number, showing ``text`` (the value as the
    tables print it by default), a link to the element ``href`` if given."""
    number = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    return {"sort": repr(value) if number else None, "text": format_cell(value) if text is None else text, "href": href, "class": css}


def rows_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> Block:
    """Rows of values (as a run's JSON holds them) as a sortable table, each cell printed as the tables print it."""
    return _table(columns, [[_cell(row.get(c)) for c in columns] for row in rows])


def _json_tables(root: Path) -> dict[str, tuple[str, Block]]:
    """The tables dagpipe wrote as JSON in ``root`` (``compare --markdown FILE`` beside FILE), by file stem:
    (their heading, their table)."""
    found = {}
    for path in sorted(root.glob("*.json")):
        try:
            data = read_json(path)
        except (OSError, ValueError):
            continue
        if isinstance(data, dict) and data.get("format") == TABLE_FORMAT and isinstance(data.get("rows"), list):
            found[path.stem] = (str(data.get("title") or path.name), rows_table(data["rows"], [str(c) for c in data.get("columns") or []]))
    return found


def _script_json(path: Path) -> str:
    """A JSON file's text, safe inside a <script> element (no '</' can end it early)."""
    text = path.read_text()
    try:
        json.loads(text)  # a broken file is an error here, not a blank plot
    except ValueError as exc:
        raise DagpipeError(f"{path}: not a plotly figure (invalid JSON: {exc})") from None
    return text.replace("</", "<\\/")


def _figure(data: bytes, alt: str, element: str | None = None, **more: Any) -> Block:
    """A PNG shown inline (base64), with its alternative text and element id."""
    return {"kind": "image", "png": base64.b64encode(data).decode("ascii"), "alt": alt, "id": element, **more}


def _charts(figures: Sequence[Block]) -> Block:
    return {"kind": "charts", "figures": list(figures)}


def _paragraph(*parts: str | Block) -> Block:
    """A paragraph of text, a part ``{"href": ..., "text": ...}`` a link."""
    return {"kind": "paragraph", "parts": list(parts)}


def anchor(*parts: str) -> str:
    """An element id from names: letters and digits kept, ``_`` doubled, any other character ``_x<hex>_``,
    the parts joined by ``-``; different names never give the same id."""

    def encode(part: str) -> str:
        return "".join(c if c.isascii() and c.isalnum() else "__" if c == "_" else f"_x{ord(c):x}_" for c in part)

    return "-".join(encode(p) for p in parts)


def _changes(runs: Sequence[RunOutputs], root: Path) -> list[tuple[list[str], list[str], Any]]:
    """Per run: what changed against the first run (every phrase, and the few a table cell shows), and
    the diff (None for the first)."""
    try:
        spec_changes = {v.get("dir"): v.get("changes") or [] for v in read_json(root / "ablation.json")["variants"]}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        spec_changes = {}
    base = side_of_run(runs[0].path, runs[0].summary)
    first = ["the first run: the others are compared with it"]
    found: list[tuple[list[str], list[str], Any]] = [(first, first, None)]
    for run in runs[1:]:
        result = diff(base, side_of_run(run.path, run.summary))
        phrases, brief = result.changes() or ["the same stages"], result.changes(wiring=False) or ["the same stages"]
        if not result.configs_known:  # a run.json of an older dagpipe: stages only, and the spec's words if an ablation has them
            note = ["(configs and inputs not recorded in an older run.json)", *spec_changes.get(run.path.name, [])]
            phrases, brief = [*phrases, *note], [*brief, *note]
        elif result.same_graph:
            phrases = brief = ["the same graph"]
        found.append((phrases, brief, result))
    return found


def _views_page(runs: Sequence[RunOutputs], output: Path, title: str) -> Path | None:
    """``report_3d.html``: every distinct interactive view, plotly.js embedded once; None when no run has one."""
    views = [(run, path) for run in runs for path in run.views]
    if not views:
        return None
    import plotly.offline  # lazy, for start-up: plotly, markupsafe
    from markupsafe import Markup

    seen: dict[str, str] = {}
    by_view: dict[str, list[tuple[RunOutputs, Path]]] = {}
    for run, path in views:
        by_view.setdefault(path.name, []).append((run, path))
    shown_views: list[dict[str, Any]] = []
    for name, shown in by_view.items():
        runs_shown: list[dict[str, Any]] = []
        for run, path in shown:
            text = _script_json(path)  # JSON made safe inside a <script>
            digest = hashlib.sha256(text.encode()).hexdigest()
            if digest in seen:
                runs_shown.append({"run": run.name, "same_as": seen[digest]})
                continue
            seen[digest] = run.name
            runs_shown.append({"run": run.name, "same_as": None, "element": anchor("view", name, run.name), "figure": Markup(text)})
        shown_views.append({"name": name.removesuffix(".plotly.json"), "runs": runs_shown})
    page = output.parent / f"{output.stem}_3d.html"
    return _write_page(page, _render("views.html.j2", title=title, plotly_js=Markup(plotly.offline.get_plotlyjs()), views=shown_views))


def _write_page(page: Path, text: str, charts: dict[str, bytes] | None = None) -> Path:

    try:
        page.parent.mkdir(parents=True, exist_ok=True)
        for chart, data in (charts or {}).items():
            write_atomic(page.parent / chart, data)
        write_text(page, text)
    except OSError as exc:
        raise OutputError(f"cannot write the report: {exc.strerror or exc}", path=str(page)) from None
    return page


def _metric_sections(
    runs: Sequence[RunOutputs],
    columns: Sequence[str],
    metrics: Sequence[str] | None,
    charts: dict[str, bytes],
    sections: list[Section],
) -> None:
    """One chart per metric that differs between runs, and the metrics equal in every run listed once."""
    if metrics:
        known = sorted({k for r in runs for k in r.scalars()})
        unknown = [m for m in metrics if m not in known]
        if unknown:
            raise InputError(
                f"no run reports the metric '{unknown[0]}'{did_you_mean(unknown[0], known)}"
                + (f" (nor {', '.join(unknown[1:])})" if unknown[1:] else ""),
                field="metrics",
            )
    names = [m for m in (list(metrics) if metrics else columns) if any(m in r.scalars() for r in runs)]
    if not names:
        return
    changing: list[tuple[str, list[float]]] = []
    constant: list[tuple[str, list[float]]] = []
    for metric in names:
        values = [r.scalars().get(metric, math.nan) for r in runs]
        finite = [v for v in values if math.isfinite(v)]
        (changing if len(runs) > 1 and (len(finite) < len(values) or len(set(finite)) > 1) else constant).append((metric, values))
    images = []
    for metric, values in changing:
        charts[f"report_metric_{safe_component(metric)}.png"] = chart = metric_chart(metric, [r.name for r in runs], values)
        images.append(_figure(chart, metric, anchor("metric", metric)))
    same = ", ".join(f"{m} = {format_cell(v[0])}" for m, v in constant)
    blocks = [_charts(images)] if images else []
    if same:
        blocks.append(_paragraph(f"{'The same in every run' if len(runs) > 1 else 'Values'}: {same}."))
    sections.append(("metrics", "Metrics across runs", blocks))


def tuning_charts(tuning: dict[str, Any]) -> list[tuple[str, bytes]]:
    """A tuning's parameter importances (bars) and its 1-D slices through the optimum (one chart each)."""
    plt = pyplot()
    charts = []
    importances = tuning.get("importances") or {}
    if importances:
        names = list(importances)
        figure, axes = plt.subplots(figsize=(4.2, 0.8 + 0.28 * len(names)))
        axes.barh(range(len(names)), [importances[n] for n in names], color="#2b7bd0", height=0.6)
        axes.set_yticks(range(len(names)), names, fontsize=7)
        axes.invert_yaxis()
        axes.set_xlabel("importance (fANOVA, fraction of the objective's variance)", fontsize=7)
        axes.set_title("which parameters matter", fontsize=9)
        axes.tick_params(axis="x", labelsize=7)
        figure.tight_layout()
        charts.append(("importances", png_bytes(figure)))
    best = tuning.get("best") or {}
    for name, points in (tuning.get("slices") or {}).items():
        xs = [p["value"] for p in points]
        ys = [p["objective"] for p in points]
        figure, axes = plt.subplots(figsize=(3.4, 2.4))
        numeric = all(isinstance(x, (int, float)) for x in xs)
        positions = xs if numeric else list(range(len(xs)))
        axes.plot(positions, ys, "o-", color="#1f5f9e", markersize=3, linewidth=1)
        if name in best:
            at = best[name] if numeric else xs.index(best[name]) if best[name] in xs else None
            if at is not None:
                axes.axvline(at, color="#555555", linestyle="--", linewidth=0.8)
        if not numeric:
            axes.set_xticks(positions, [str(x) for x in xs], fontsize=7)
        axes.set_title(f"objective along {name}", fontsize=8)
        axes.set_xlabel(name, fontsize=7)
        axes.tick_params(labelsize=7)
        figure.tight_layout()
        charts.append((f"slice {name}", png_bytes(figure)))
    return charts


def _tuning_section(root: Path, charts: dict[str, bytes]) -> Section | None:
    try:
        tuning = read_json(root / "tuning.json")
    except (OSError, ValueError):
        return None
    if not isinstance(tuning, dict):
        return None
    images = []
    for label, chart in tuning_charts(tuning):
        charts[f"report_tuning_{safe_component(label.replace(' ', '_'))}.png"] = chart
        images.append(_figure(chart, label))
    parts = [
        p
        for p in ("train", "held_out_seeds", "other_conditions", "held_out")
        if isinstance(tuning.get(p), dict) and tuning[p].get("base") is not None
    ]
    tables = [
        rows_table([{"scenes": p.replace("_", " "), **tuning[p]} for p in parts], ["scenes", "base", "tuned"]),
        rows_table([{"parameter": k, "best": v} for k, v in (tuning.get("best") or {}).items()], ["parameter", "best"]),
    ]
    if tuning.get("importances"):
        tables.append(
            rows_table([{"parameter": k, "importance": v} for k, v in tuning["importances"].items()], ["parameter", "importance"])
        )
    return (
        "tuning",
        "Tuning: best against base, importances and slices",
        [*tables, _charts(images)],
    )


def write_report(
    root: str | os.PathLike[str],
    output: str | os.PathLike[str] | None = None,
    *,
    metrics: Sequence[str] | None = None,
    title: str | None = None,
) -> Path:
    """Write the HTML report of the runs under ``root``; returns its path (default ``root/report.html``)."""
    root = Path(root)
    output = Path(output) if output is not None else root / "report.html"
    title = title or f"dagpipe report: {root.resolve().name}"
    sections: list[Section] = []
    if (root / "tuning.json").is_file() and not any(p.is_dir() and (p / "run.json").is_file() for p in root.iterdir()):
        found: dict[str, bytes] = {}
        tuning = _tuning_section(root, found)
        if tuning is not None:  # a tuning's out directory: its results, no runs of its own
            return _page(output, title, [tuning], found)
    runs = find_runs(root)
    changes = _changes(runs, root)

    dataset = (root / "dataset.json").is_file() and len(runs) > 1
    shown_runs = runs
    if dataset and len(runs) > _DATASET_FIGURES:  # a long flight: the figures of evenly spaced frames, first and last among them
        picks = sorted({round(i * (len(runs) - 1) / (_DATASET_FIGURES - 1)) for i in range(_DATASET_FIGURES)})
        shown_runs = [runs[i] for i in picks]
    by_name: dict[str, list[tuple[RunOutputs, Path]]] = {}
    for run in shown_runs:
        for path in run.figures:
            by_name.setdefault(path.name, []).append((run, path))
    first_figure = {run.name: anchor(run.name, Path(paths[0].name).stem) for run in shown_runs if (paths := run.figures)}

    columns = list(dict.fromkeys(k for r in runs for k in r.scalars()))
    rows = []
    for run, (_, short, _) in zip(runs, changes):
        stages = run.summary.get("stages") or []
        ran = sum(1 for s in stages if s.get("status") == "ran")
        seconds = round(sum(float(s.get("seconds") or 0) for s in stages), 3)
        brief = "; ".join(short[:3]) + (f"; … {len(short) - 3} more" if len(short) > 3 else "")
        rows.append(
            [
                _cell(run.name, run.name, href=first_figure.get(run.name)),
                _cell(brief, brief, href=anchor("changes", run.name), css="changes"),
                _cell(run.summary.get("graph", ""), str(run.summary.get("graph", ""))),
                _cell(ran, str(ran)),
                _cell(len(stages) - ran, str(len(stages) - ran)),
                _cell(seconds),
                *(_cell(run.scalars().get(c)) for c in columns),
            ]
        )
    runs_table = _table(["run", "what changed", "graph", "ran", "cached", "seconds", *columns], rows)
    sections.append(
        (
            "runs",
            "Runs",
            [_paragraph(f"{len(runs)} run{'s' * (len(runs) != 1)}; click a column to sort, a run for its figures."), runs_table],
        )
    )

    if len(runs) > 1:
        items = []
        for run, (phrases, _, result) in zip(runs, changes):
            moved = None
            if result is not None and result.metrics:
                lines = [
                    f"{m}: {format_cell(a)} → {format_cell(b)}{change_text(a, b)}"
                    for m, a, b in sorted(result.metrics, key=lambda r: -relative_change(r[1], r[2]))
                ]
                moved = {"count": len(result.metrics), "unchanged": result.unchanged_metrics, "lines": lines}
            items.append({"id": anchor("changes", run.name), "name": run.name, "phrases": phrases, "moved": moved})
        sections.append(("changes", f"What changed (against {runs[0].name})", [{"kind": "changes", "runs": items}]))

    skip_ablation_md = (root / "ablation.json").is_file()
    written = _json_tables(root)  # the tables dagpipe wrote, from their JSON: never its own Markdown read back
    for stem, (heading, table) in written.items():
        sections.append((anchor("table", stem), heading, [table]))
    for path in sorted(root.glob("*.md")):
        # a Markdown table of the user's own is shown too; one dagpipe wrote comes from its JSON
        if (skip_ablation_md and path.name == "ablation.md") or path.name == "statistics.md" or path.stem in written:
            continue
        # a file may hold several tables, blank lines between them
        converted = [markdown_table(block) for block in re.split(r"\n\s*\n", path.read_text(errors="replace"))]
        if any(converted):
            sections.append((anchor("table", path.stem), path.name, [c for c in converted if c]))

    charts: dict[str, bytes] = {}  # the figures across runs, also written beside the page as PNGs
    try:
        benchmark = read_json(root / "statistics.json")
    except (OSError, ValueError):
        benchmark = None
    if isinstance(benchmark, dict) and benchmark.get("summary"):
        # a benchmark's hundreds of runs are read through their statistics, not a bar or a box per run
        images = []
        for metric in benchmark.get("metrics") or []:
            chart = interval_chart(metric, [r for r in benchmark["summary"] if r.get("metric") == metric])
            charts[f"report_interval_{safe_component(metric)}.png"] = chart
            images.append(_figure(chart, f"{metric} intervals", anchor("interval", metric)))
        try:
            tables = [rows_table(rows, columns) for rows, columns in Statistics.from_json(benchmark).table_rows()]
        except (KeyError, TypeError, ValueError):
            tables = []  # statistics of another dagpipe: the charts alone
        sections.insert(
            1,
            ("statistics", "Benchmark: means and 95 % intervals over scenes", [_charts(images), *tables]),
        )
    elif dataset:
        # a dataset's frames: its metrics over time, and the series its stage packages declare
        _metric_sections(runs, columns, metrics, charts, sections)
        for series in Series.declared():
            images = []
            for quantity in series_fields(runs, series):
                charts[f"report_series_{safe_component(quantity)}.png"] = chart = series_chart(runs, series, quantity)
                images.append(_figure(chart, quantity + " over the frames", anchor("series", quantity)))
            if images:
                sections.insert(1, (anchor("series", series.key), f"Per {series.key} over the frames", [_charts(images)]))
    else:
        _metric_sections(runs, columns, metrics, charts, sections)
        for key, name in box_fields(runs):
            charts[f"report_{safe_component(key)}_{safe_component(name)}.png"] = box = box_plots(runs, key, name)
            sections.append((anchor("box", key, name), box_title(key, name), [_figure(box, box_title(key, name))]))

    for name, shown in by_name.items():
        seen: dict[str, str] = {}
        items = []
        for run, path in shown:
            data = path.read_bytes()
            digest = hashlib.sha256(data).hexdigest()
            element = anchor(run.name, Path(name).stem)
            if digest in seen:
                first = seen[digest]
                items.append({"id": element, "run": run.name, "same_as": {"id": anchor(first, Path(name).stem), "run": first}})
                continue
            seen[digest] = run.name
            items.append(_figure(data, f"{run.name}: {name}", element, run=run.name, same_as=None))
        sections.append((anchor("figure", Path(name).stem), Path(name).stem, [{"kind": "run_figures", "figures": items}]))

    views = _views_page(runs, output, title)
    if views is not None:
        link = os.path.relpath(views, output.parent)
        sections.append(
            (
                "views",
                "Interactive 3-D views",
                [_paragraph("On their own page (plotly.js is 5 MB): ", {"href": link, "text": link}, ".")],
            )
        )

    return _page(output, title, sections, charts)


def _render(template: str, **context: Any) -> str:
    """A page from ``templates/`` (Jinja2, every value escaped unless it is :class:`Markup`; a name the
    template uses that the context lacks is an error, not an empty string)."""
    import jinja2  # lazy, for start-up: jinja2, markupsafe
    from markupsafe import Markup, escape

    environment = jinja2.Environment(
        loader=jinja2.FileSystemLoader(Path(__file__).parent / "templates"), autoescape=True, undefined=jinja2.StrictUndefined
    )
    # long metric names may break after an underscore, so a column is no wider than its values
    environment.filters["wbr"] = lambda text: escape(str(text)).replace("_", Markup("_<wbr>"))
    return environment.get_template(template).render(**context) + "\n"


def _page(output: Path, title: str, sections: list[Section], charts: dict[str, bytes]) -> Path:
    shown = [{"id": sid, "heading": heading, "blocks": blocks} for sid, heading, blocks in sections]
    return _write_page(output, _render("report.html.j2", title=title, sections=shown), charts)
