"""Benchmarks with confidence intervals: graphs over many scenes, and paired statistics per record.

An ablation spec becomes a benchmark with two keys::

    scenes:                       # each variant once per scene: NAME+CONDITION-sSEED
      node: stereo                # the node whose config makes the scene
      seeds: 10                   # seeds 0..9 (or a list; null: the node has none, a scene per condition, NAME+CONDITION)
      set: {scale: 0.5}           # fields every scene sets
      conditions:                 # named presets of that node's fields (NODE.FIELD: another node's)
        paper: {}
        overcast: {lighting: overcast}
    statistics:
      records: branches           # the list of per-item records in each run's metrics
      metrics: [sigma_z_mm, gt_branch_mae_mm, branch_connected@thin]   # FIELD, or FIELD@FLAG: records whose FLAG is true
      pairs: [[v5, v6]]           # variants compared record by record
      primary:                    # the claims the benchmark is for, adjusted together
        - {pair: [v5, v6], metric: gt_branch_mae_mm, expect: decrease, claim: "V6 is more accurate than V5"}
      adjust: holm                # holm (default) or bh (Benjamini-Hochberg)
      alpha: 0.05
      resamples: 2000
      seed: 0

The independent unit is the *seed* (without seeds, each scene): the conditions of one seed vary one
draw (its layout, its masks, its noise), so the scenes of a seed are not
independent of each other, and the records of one scene (branches sharing
its light, layout and noise) even less. A metric's value of a variant is
the mean over its records with a 95 % percentile bootstrap interval that
resamples seeds, each drawn seed bringing every record of every condition
it has (so each condition keeps its share: the resampling is stratified by
condition). A pair of variants is compared on the records both measured
(same scene, same record ``id``): the mean paired difference (second minus
first) with its seed-bootstrap interval, and the two-sided Wilcoxon
signed-rank and sign tests on the *seeds'* mean differences (one value per
independent unit; :mod:`scipy.stats`). Booleans count as 0/1, so their
mean is a share.

The ``primary`` endpoints are the comparisons the benchmark is run to
judge, one per claim; their p-values are adjusted together (Holm's
step-down, or Benjamini and Hochberg's false discovery rate), and each is
judged: it *holds* when the adjusted p is below ``alpha`` and the
difference goes the expected way, goes *against* when it is below
``alpha`` the other way, and is *not shown* otherwise. Every other pair
and metric is exploratory: its interval is reported, not judged.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence

import numpy as np

from dagpipe.errors import GraphError, OutputError, Problem
from dagpipe.fileio import write_text
from dagpipe.model.raw import good_name
from dagpipe.tables import format_cell, render

__all__ = [
    "ScenesSpec",
    "StatisticsSpec",
    "Endpoint",
    "scene_edits",
    "scene_conditions",
    "scene_seeds",
    "split_name",
    "check_pairs",
    "bootstrap_mean",
    "paired_tests",
    "adjust_p",
    "Statistics",
    "benchmark_statistics",
]


@dataclass(frozen=True)
class ScenesSpec:
    """Scenes as edits of one node's config: a scene per condition and seed, ``CONDITION-sSEED``; with no
    ``seeds`` (``seeds: null``: a node without a seed, such as your own frames' files, one per condition),
    a scene per condition, named by it."""

    node: str
    seeds: tuple[int, ...]
    conditions: Mapping[str, Mapping[str, Any]]
    common: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Endpoint:
    """A primary comparison: ``metric`` from variant ``first`` to ``second``, expected to ``expect``."""

    first: str
    second: str
    metric: str
    expect: Literal["decrease", "increase"]
    claim: str = ""


@dataclass(frozen=True)
class StatisticsSpec:
    records: str
    metrics: tuple[str, ...]
    pairs: tuple[tuple[str, str], ...]
    resamples: int = 2000
    seed: int = 0
    primary: tuple[Endpoint, ...] = ()
    adjust: Literal["holm", "bh"] = "holm"
    alpha: float = 0.05


def _mapping(value: Any, where: str, problems: list[Problem], file: str) -> Mapping[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        problems.append(Problem("must be a mapping", file=file, field=where))
        return {}
    return value


def parse_scenes(data: Any, file: str, problems: list[Problem]) -> ScenesSpec | None:
    if data is None:
        return None
    data = _mapping(data, "scenes", problems, file)
    node = data.get("node")
    if not isinstance(node, str) or not node:
        problems.append(Problem("scenes needs the 'node' whose config makes a scene (e.g. stereo)", file=file, field="scenes.node"))
    seeds = data.get("seeds", 1)
    if seeds is None:  # frames of one's own: their files are the conditions, and nothing has a seed
        seeds = []
    elif isinstance(seeds, bool) or not (
        isinstance(seeds, int)
        and seeds >= 1
        or isinstance(seeds, list)
        and seeds
        and all(isinstance(s, int) and not isinstance(s, bool) for s in seeds)
    ):
        problems.append(
            Problem(f"seeds is a count (>= 1), a list of integers or null (no seed), got {seeds!r}", file=file, field="scenes.seeds")
        )
        seeds = 1
    if isinstance(seeds, list):
        seeds = seeds_once(seeds, "seeds", file, "scenes.seeds", problems)
    conditions = _mapping(data.get("conditions") or {"default": {}}, "scenes.conditions", problems, file)
    for name, preset in list(conditions.items()):
        if preset is not None and not isinstance(preset, Mapping):
            problems.append(Problem("a condition is a mapping of the node's fields", file=file, field=f"scenes.conditions.{name}"))
            conditions = {k: v for k, v in conditions.items() if k != name}
        # the pooled group is called "all", and a scene's name is CONDITION-sSEED: a name must not be mistaken
        elif str(name) == "all" or "+" in str(name) or not good_name(str(name)):
            problems.append(
                Problem(
                    f"a condition's name is a word without '+' or '/', and not 'all', got {name!r}",
                    file=file,
                    field=f"scenes.conditions.{name}",
                )
            )
    unknown = set(data) - {"node", "seeds", "conditions", "set"}
    for key in sorted(unknown):
        problems.append(Problem(f"unknown key '{key}' (node, seeds, set, conditions)", file=file, field=f"scenes.{key}"))
    return ScenesSpec(
        str(node),
        tuple(range(seeds)) if isinstance(seeds, int) else tuple(seeds),
        {str(k): dict(v or {}) for k, v in conditions.items()},
        dict(_mapping(data.get("set"), "scenes.set", problems, file)),
    )


def _scenes(scenes: ScenesSpec) -> list[tuple[str, str, int | None]]:
    """Each scene's name, condition and seed (None: the scenes have none)."""
    if not scenes.seeds:
        return [(condition, condition, None) for condition in scenes.conditions]
    return [(f"{condition}-s{seed}", condition, seed) for condition in scenes.conditions for seed in scenes.seeds]


def scene_conditions(scenes: ScenesSpec | None) -> dict[str, str]:
    """Each scene's name (``CONDITION-sSEED``, or ``CONDITION`` without seeds) and its condition."""
    return {} if scenes is None else {name: condition for name, condition, _ in _scenes(scenes)}


def scene_seeds(scenes: ScenesSpec | None) -> dict[str, str]:
    """Each scene's name and its independent unit: its seed (``sSEED``: every condition of a seed shares it), or
    without seeds the scene itself."""
    if scenes is None:
        return {}
    return {name: name if seed is None else f"s{seed}" for name, _, seed in _scenes(scenes)}


def split_name(name: str, scenes: Mapping[str, str]) -> tuple[str, str, str]:
    """``(variant, scene, condition)`` of a run called ``VARIANT+SCENE``, the scene one of ``scenes`` (a
    variant's own name may hold '+'); a run of no scene is ``(name, "", "all")``."""
    for scene in sorted(scenes, key=len, reverse=True):
        if name.endswith(f"+{scene}"):
            return name[: -len(scene) - 1], scene, scenes[scene]
    return name, "", "all"


def check_pairs(spec: StatisticsSpec, names: list[str], scenes: Mapping[str, str]) -> None:
    """Every variant the pairs and the primary endpoints name is one of the runs' (checked before anything runs)."""
    variants = list(dict.fromkeys(split_name(n, scenes)[0] for n in names))
    named = [*spec.pairs, *((e.first, e.second) for e in spec.primary)]
    missing = [name for pair in named for name in pair if name not in variants]
    if missing:
        from dagpipe.model.graph import did_you_mean  # lazy, for start-up: PyYAML

        raise GraphError(
            [
                Problem(
                    f"statistics.pairs names '{m}', which is not a variant{did_you_mean(m, variants)}; the variants: {', '.join(variants)}",
                    field="statistics.pairs",
                )
                for m in dict.fromkeys(missing)
            ]
        )


def seeds_once(seeds: list[int], what: str, file: str, field: str, problems: list[Problem]) -> list[int]:
    """``seeds`` with each once, in order; a seed listed twice is a problem (its scene would weigh twice)."""
    twice = sorted({s for s in seeds if seeds.count(s) > 1})
    if twice:
        problems.append(
            Problem(f"{what} {twice} are listed more than once: a scene counted twice would weigh twice", file=file, field=field)
        )
    return list(dict.fromkeys(seeds))


def scene_edits(scenes: ScenesSpec) -> list[dict[str, Any]]:
    """The ``across`` edits a scenes spec stands for: one per condition and seed, ``CONDITION-sSEED`` (one per
    condition, ``CONDITION``, without seeds). A condition's fields are the scenes' node's; ``NODE.FIELD``
    names another node's."""
    edits = []
    for name, condition, seed in _scenes(scenes):
        values = {**scenes.common, **scenes.conditions[condition], **({} if seed is None else {"seed": seed})}
        # a dotted key edits another node: a frame of one's own is its pair and its masks
        edits.append({"name": name, "set": {k if "." in k else f"{scenes.node}.{k}": v for k, v in values.items()}})
    return edits


def parse_statistics(data: Any, file: str, problems: list[Problem]) -> StatisticsSpec | None:
    if data is None:
        return None
    data = _mapping(data, "statistics", problems, file)
    metrics = data.get("metrics") or []
    if not isinstance(metrics, list) or not metrics or not all(isinstance(m, str) for m in metrics):
        problems.append(
            Problem("statistics.metrics is a list of record fields (FIELD or FIELD@FLAG)", file=file, field="statistics.metrics")
        )
        metrics = []
    pairs = data.get("pairs") or []
    if not isinstance(pairs, list) or not all(isinstance(p, list) and len(p) == 2 for p in pairs):
        problems.append(Problem("statistics.pairs is a list of [FIRST, SECOND] variant names", file=file, field="statistics.pairs"))
        pairs = []
    resamples = data.get("resamples", 2000)
    if not isinstance(resamples, int) or isinstance(resamples, bool) or not 100 <= resamples <= 100_000:
        problems.append(
            Problem(f"statistics.resamples is an integer in [100, 100000], got {resamples!r}", file=file, field="statistics.resamples")
        )
        resamples = 2000
    keys = ("records", "metrics", "pairs", "primary", "adjust", "alpha", "resamples", "seed")
    unknown = set(data) - set(keys)
    for key in sorted(unknown):
        problems.append(Problem(f"unknown key '{key}' ({', '.join(keys)})", file=file, field=f"statistics.{key}"))
    primary = _endpoints(data.get("primary") or [], file, problems)
    adjust = data.get("adjust", "holm")
    if adjust not in ("holm", "bh"):
        problems.append(Problem(f"statistics.adjust is holm or bh, got {adjust!r}", file=file, field="statistics.adjust"))
        adjust = "holm"
    alpha = data.get("alpha", 0.05)
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not 0 < alpha < 1:
        problems.append(Problem(f"statistics.alpha is a level between 0 and 1, got {alpha!r}", file=file, field="statistics.alpha"))
        alpha = 0.05
    records, seed = data.get("records", "branches"), data.get("seed", 0)
    if not isinstance(records, str):
        problems.append(
            Problem(f"statistics.records names one list of the metrics, got {records!r}", file=file, field="statistics.records")
        )
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        problems.append(Problem(f"statistics.seed is a whole number, got {seed!r}", file=file, field="statistics.seed"))
        seed = 0
    return StatisticsSpec(
        str(records), tuple(metrics), tuple((str(a), str(b)) for a, b in pairs), resamples, int(seed), primary, adjust, float(alpha)
    )


def _endpoints(data: Any, file: str, problems: list[Problem]) -> tuple[Endpoint, ...]:
    if not isinstance(data, list):
        problems.append(
            Problem(
                "statistics.primary is a list of {pair: [FIRST, SECOND], metric: M, expect: decrease|increase, claim: TEXT}",
                file=file,
                field="statistics.primary",
            )
        )
        return ()
    found = []
    for i, item in enumerate(data):
        where = f"statistics.primary.{i}"
        if not isinstance(item, Mapping):
            problems.append(
                Problem("an endpoint is {pair: [FIRST, SECOND], metric: M, expect: decrease|increase, claim: TEXT}", file=file, field=where)
            )
            continue
        pair, metric, expect, claim = item.get("pair"), item.get("metric"), item.get("expect"), item.get("claim", "")
        unknown = set(item) - {"pair", "metric", "expect", "claim"}
        for key in sorted(unknown):
            problems.append(Problem(f"unknown key '{key}' (pair, metric, expect, claim)", file=file, field=f"{where}.{key}"))
        if not (isinstance(pair, list) and len(pair) == 2 and all(isinstance(p, str) for p in pair)):
            problems.append(Problem(f"pair is [FIRST, SECOND] variant names, got {pair!r}", file=file, field=f"{where}.pair"))
        elif not isinstance(metric, str) or not metric:
            problems.append(Problem(f"metric is a record field (FIELD or FIELD@FLAG), got {metric!r}", file=file, field=f"{where}.metric"))
        elif expect not in ("decrease", "increase"):
            problems.append(
                Problem(
                    f"expect is decrease or increase (from the first to the second), got {expect!r}", file=file, field=f"{where}.expect"
                )
            )
        elif not isinstance(claim, str):
            problems.append(Problem("claim is the text of the claim", file=file, field=f"{where}.claim"))
        else:
            found.append(Endpoint(pair[0], pair[1], metric, expect, claim))
    return tuple(found)


# --------------------------------------------------------------------------------- statistics


def bootstrap_mean(values: Sequence[Sequence[float]], resamples: int, rng: np.random.Generator) -> tuple[float, float, float]:
    """Mean of every value, and the 95 % percentile interval of resampling the clusters (lists) with replacement.

    Each resample draws as many clusters as there are, with replacement,
    and takes the mean of all their values together (a cluster weighs as
    many values as it has). NaN when there is no value.
    """
    clusters = [np.asarray(c, np.float64) for c in values if len(c)]
    if not clusters:
        return math.nan, math.nan, math.nan
    sums = np.array([c.sum() for c in clusters])
    counts = np.array([c.size for c in clusters], np.float64)
    mean = float(sums.sum() / counts.sum())
    if len(clusters) < 2:  # one scene says nothing of how another would come out
        return mean, math.nan, math.nan
    picks = rng.integers(0, len(clusters), size=(resamples, len(clusters)))
    means = sums[picks].sum(axis=1) / counts[picks].sum(axis=1)
    low, high = np.percentile(means, [2.5, 97.5])
    return mean, float(low), float(high)


def paired_tests(differences: Sequence[float]) -> tuple[float, float]:
    """Two-sided p-values of the Wilcoxon signed-rank test and of the sign test (zeros left out); NaN without
    a nonzero difference. Give one difference per independent unit."""
    from scipy import stats  # lazy, for start-up: scipy

    d = np.asarray(differences, np.float64)
    nonzero = d[d != 0]
    if nonzero.size == 0:
        return math.nan, math.nan
    wilcoxon = float(stats.wilcoxon(nonzero).pvalue)
    sign = float(stats.binomtest(int((nonzero > 0).sum()), int(nonzero.size), 0.5).pvalue)
    return wilcoxon, sign


def adjust_p(p_values: Sequence[float], method: Literal["holm", "bh"]) -> list[float]:
    """p-values adjusted for testing them together: Holm's step-down (family-wise error) or Benjamini and
    Hochberg's (false discovery rate). A NaN (a comparison that could not be tested) stays NaN but counts in
    the family as p = 1: leaving it out would make the others easier to pass."""
    raw = np.asarray(p_values, np.float64)
    p = np.where(np.isfinite(raw), raw, 1.0)
    m = p.size
    if m == 0:
        return []
    order = np.argsort(p, kind="stable")
    adjusted = np.empty(m)
    ranked = p[order]
    if method == "holm":
        steps = np.maximum.accumulate(ranked * (m - np.arange(m)))
    else:
        steps = np.minimum.accumulate((ranked * m / np.arange(1, m + 1))[::-1])[::-1]
    adjusted[order] = np.minimum(steps, 1.0)
    return [float(v) for v in np.where(np.isfinite(raw), adjusted, math.nan)]


def _metric_value(record: Mapping[str, Any], metric: str) -> float | None:
    """A record's value of ``FIELD`` or ``FIELD@FLAG`` (None: not measured, or the flag is false)."""
    name, _, flag = metric.partition("@")
    if flag and not record.get(flag):
        return None
    value = record.get(name)
    if isinstance(value, bool):
        return float(value)
    if isinstance(value, (int, float)) and math.isfinite(value):
        return float(value)
    return None


@dataclass
class Statistics:
    """Per variant (pooled and per condition) and per pair of variants, each metric's mean and interval, and the
    primary endpoints judged."""

    metrics: tuple[str, ...]
    summary: list[dict[str, Any]]  # {"variant", "condition", "metric", "mean", "low", "high", "units", "scenes", "seeds"}
    pairs: list[
        dict[str, Any]
    ]  # {"first", "second", "condition", "metric", "mean", "low", "high", "units", "seeds", "wilcoxon_p", "sign_p"}
    primary: list[dict[str, Any]] = field(default_factory=list)  # a pooled pair row with "claim", "expect", "p_adjusted", "verdict"
    adjust: str = "holm"

    def as_json(self) -> dict[str, Any]:
        return {"metrics": list(self.metrics), "summary": self.summary, "pairs": self.pairs, "primary": self.primary, "adjust": self.adjust}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> "Statistics":
        """The statistics as :meth:`as_json` wrote them (``statistics.json``)."""
        return cls(
            tuple(data["metrics"]), list(data["summary"]), list(data["pairs"]), list(data.get("primary") or []), data.get("adjust", "holm")
        )

    def tables(self) -> list[str]:
        """Markdown: the primary endpoints (when there are), every variant's metrics as mean [95 % interval]
        over all conditions, then the pairs."""
        tables = [render(rows, columns)[1] for rows, columns in self.table_rows()]
        pooled = [s for s in self.summary if s["condition"] == "all"]
        most = {v: max(s["units"] for s in pooled if s["variant"] == v) for v in {s["variant"] for s in pooled}}
        # the variants' table gives a row's largest count: a metric some units lack (a branch without a score)
        # rests on fewer, and a difference between variants may then be between different units
        fewer = [
            f"{s['metric']} of {s['variant']} on {s['units']} of {most[s['variant']]}" for s in pooled if s["units"] < most[s["variant"]]
        ]
        if fewer:
            tables.append("Units: each row's count is its largest; these rest on fewer: " + "; ".join(fewer) + ".")
        return tables

    def table_rows(self) -> list[tuple[list[dict[str, Any]], list[str]]]:
        """The tables of :meth:`tables` as rows and columns (what the report draws)."""
        sections: list[tuple[list[dict[str, Any]], list[str]]] = []
        if self.primary:
            method = {"holm": "Holm", "bh": "Benjamini-Hochberg"}[self.adjust]
            rows = [
                {
                    "claim": e["claim"],
                    "pair": f"{e['first']} → {e['second']}",
                    "metric": e["metric"],
                    "expected": e["expect"],
                    "difference": _interval(e),
                    "seeds": e["seeds"],
                    "p (seeds)": _p(e["wilcoxon_p"]),
                    f"p {method}": _p(e["p_adjusted"]),
                    "verdict": e["verdict"],
                }
                for e in self.primary
            ]
            sections.append((rows, list(rows[0])))
        pooled = [s for s in self.summary if s["condition"] == "all"]
        rows_by: dict[str, dict[str, Any]] = {}
        for s in pooled:
            row = rows_by.setdefault(s["variant"], {"variant": s["variant"], "scenes": s["scenes"], "seeds": s["seeds"]})
            row[s["metric"]] = _interval(s)
            row["units"] = max(row.get("units", 0), s["units"])
        sections.append((list(rows_by.values()), ["variant", "scenes", "seeds", "units", *self.metrics]))
        pair_rows = []
        for p in (p for p in self.pairs if p["condition"] == "all"):
            pair_rows.append(
                {
                    "pair": f"{p['first']} → {p['second']}",
                    "metric": p["metric"],
                    "difference": _interval(p),
                    "units": p["units"],
                    "seeds": p["seeds"],
                    "wilcoxon p (seeds)": _p(p["wilcoxon_p"]),
                    "sign p (seeds)": _p(p["sign_p"]),
                }
            )
        if pair_rows:
            sections.append((pair_rows, list(pair_rows[0])))
        return sections

    def write(self, out: Path) -> None:

        try:
            write_text(out / "statistics.json", json.dumps(self.as_json(), indent=1, allow_nan=True))
            write_text(out / "statistics.md", "\n\n".join(self.tables()) + "\n")
        except OSError as exc:
            raise OutputError(f"cannot write the statistics: {exc.strerror or exc}", path=str(out)) from None


def _interval(row: Mapping[str, Any]) -> str:
    if not math.isfinite(row["mean"]):
        return "-"
    if not math.isfinite(row["low"]):
        return f"{format_cell(row['mean'])} [one seed]"
    return f"{format_cell(row['mean'])} [{format_cell(row['low'])}, {format_cell(row['high'])}]"


def _p(value: float) -> str:
    return "-" if not math.isfinite(value) else f"{value:.2g}"


def _verdict(row: Mapping[str, Any], alpha: float) -> str:
    """holds / against when the adjusted test is below ``alpha``, its direction (the seeds' median difference,
    what the test on seed means is about) is the expected one / the other, and the mean's interval does not
    point the other way; otherwise not shown."""
    if not (math.isfinite(row["p_adjusted"]) and row["p_adjusted"] < alpha) or not row["seed_median"]:
        return "not shown"
    down = row["seed_median"] < 0
    interval_up, interval_down = row["low"] > 0, row["high"] < 0
    if down == (row["expect"] == "decrease"):
        return "not shown" if (interval_up if down else interval_down) else "holds"
    return "not shown" if (interval_down if not down else interval_up) else "against"


def benchmark_statistics(
    rows: Sequence[Mapping[str, Any]], spec: StatisticsSpec, scenes: Mapping[str, str] | None = None, seeds: Mapping[str, str] | None = None
) -> Statistics:
    """The statistics of an ablation's rows, runs called ``VARIANT+SCENE`` (``scenes``: each scene's
    condition, :func:`scene_conditions`; ``seeds``: each scene's independent unit, :func:`scene_seeds`, by
    default the scene itself). Means count every record; pairs match records by their ``id`` (a record
    without one is left out of the pairs; two with one id in a run is an error)."""
    scenes = dict(scenes or {})
    unit_of = dict(seeds or {})
    check_pairs(spec, [str(r["name"]) for r in rows], scenes)
    # variant -> condition -> scene -> records
    runs: dict[str, dict[str, dict[str, list[Mapping[str, Any]]]]] = {}
    for row in rows:
        variant, scene, condition = split_name(str(row["name"]), scenes)
        records = [r for r in (row.get("metrics") or {}).get(spec.records) or [] if isinstance(r, Mapping)]
        ids = [r["id"] for r in records if "id" in r]
        repeated = sorted({str(i) for i in ids if ids.count(i) > 1})
        if repeated and (spec.pairs or spec.primary):
            raise GraphError(
                [
                    Problem(
                        f"run '{row['name']}': records {', '.join(repeated)} of '{spec.records}' share an id; pairs need one record per id",
                        field="statistics.pairs",
                    )
                ]
            )
        runs.setdefault(variant, {}).setdefault(condition, {})[scene] = records
    rng = np.random.default_rng(spec.seed)

    def groups(variant: str) -> dict[str, dict[str, list[Mapping[str, Any]]]]:
        by_condition = runs[variant]
        pooled = {scene: records for scenes_ in by_condition.values() for scene, records in scenes_.items()}
        return {"all": pooled, **by_condition} if len(by_condition) > 1 else {"all": pooled}

    def by_unit(per_scene: Mapping[str, list[float]]) -> list[list[float]]:
        """The values of each independent unit together (every condition of a seed)."""
        units: dict[str, list[float]] = {}
        for scene, values in per_scene.items():
            units.setdefault(unit_of.get(scene, scene), []).extend(values)
        return list(units.values())

    summary = []
    for variant in runs:
        for condition, scenes_of in groups(variant).items():
            for metric in spec.metrics:
                per_scene = {
                    scene: [v for r in records if (v := _metric_value(r, metric)) is not None] for scene, records in scenes_of.items()
                }
                clusters = by_unit(per_scene)
                mean, low, high = bootstrap_mean(clusters, spec.resamples, rng)
                summary.append(
                    {
                        "variant": variant,
                        "condition": condition,
                        "metric": metric,
                        "mean": mean,
                        "low": low,
                        "high": high,
                        "units": sum(len(v) for v in clusters),
                        "scenes": sum(1 for v in per_scene.values() if v),
                        "seeds": sum(1 for v in clusters if v),
                    }
                )
    for metric in spec.metrics:
        if not any(s["units"] for s in summary if s["metric"] == metric):
            fields = sorted({k for v in runs.values() for c in v.values() for recs in c.values() for r in recs for k in r})
            from dagpipe.model.graph import did_you_mean  # lazy, for start-up: PyYAML

            logging.getLogger("dagpipe").warning(
                "statistics: no record of '%s' has a value for '%s'%s", spec.records, metric, did_you_mean(metric.split("@")[0], fields)
            )

    def compare(first: str, second: str, condition: str, metric: str) -> dict[str, Any]:
        scenes_of, others = groups(first).get(condition, {}), groups(second).get(condition, {})
        per_scene: dict[str, list[float]] = {}
        for scene, records in scenes_of.items():
            theirs = {r["id"]: r for r in others.get(scene, []) if "id" in r}
            d = []
            for record in records:
                if "id" not in record or record["id"] not in theirs:
                    continue
                a, b = _metric_value(record, metric), _metric_value(theirs[record["id"]], metric)
                if a is not None and b is not None:
                    d.append(b - a)
            per_scene[scene] = d
        clusters = by_unit(per_scene)
        mean, low, high = bootstrap_mean(clusters, spec.resamples, rng)
        # the tests see one value per independent unit: its mean difference
        seed_means = [float(np.mean(c)) for c in clusters if c]
        wilcoxon, sign = paired_tests(seed_means)
        return {
            "first": first,
            "second": second,
            "condition": condition,
            "metric": metric,
            "mean": mean,
            "low": low,
            "high": high,
            "units": sum(len(c) for c in clusters),
            "seeds": len(seed_means),
            "seed_median": float(np.median(seed_means)) if seed_means else math.nan,
            "wilcoxon_p": wilcoxon,
            "sign_p": sign,
        }

    pairs = [
        compare(first, second, condition, metric) for first, second in spec.pairs for condition in groups(first) for metric in spec.metrics
    ]
    primary = [{**compare(e.first, e.second, "all", e.metric), "claim": e.claim, "expect": e.expect} for e in spec.primary]
    for row, adjusted in zip(primary, adjust_p([r["wilcoxon_p"] for r in primary], spec.adjust)):
        row["p_adjusted"] = adjusted
        row["verdict"] = _verdict(row, spec.alpha)
    return Statistics(spec.metrics, summary, pairs, primary, spec.adjust)
