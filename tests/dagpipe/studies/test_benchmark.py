"""Benchmarks: scenes x conditions, the statistics against hand-computed values, a small benchmark run."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from dagpipe.cli import main
from dagpipe.errors import GraphError
from dagpipe.studies.benchmark import (
    Endpoint,
    ScenesSpec,
    StatisticsSpec,
    adjust_p,
    benchmark_statistics,
    bootstrap_mean,
    paired_tests,
    scene_edits,
    scene_seeds,
)
from tests.conftest import ROOT, write


def test_bootstrap_resamples_scenes_not_records():
    # one scene of three records at 1, one of one record at 5: the mean weighs records, the resamples scenes
    rng = np.random.default_rng(0)
    mean, low, high = bootstrap_mean([[1.0, 1.0, 1.0], [5.0]], 4000, rng)
    assert mean == 2.0
    # a resample is either scene twice (means 1 and 5) or both (mean 2): the 95 % interval spans 1 to 5
    assert (low, high) == (1.0, 5.0)
    assert bootstrap_mean([[3.0, 3.0], [3.0]], 500, rng) == (3.0, 3.0, 3.0)
    assert all(math.isnan(v) for v in bootstrap_mean([[], []], 500, rng))


@pytest.mark.slow
def test_paired_tests_against_hand_computed_p_values():
    # five differences, all positive: the exact sign test gives 2 / 2^5, Wilcoxon's exact test the same
    wilcoxon, sign = paired_tests([0.5, 1.0, 2.0, 3.0, 4.0])
    assert sign == pytest.approx(2 / 32) and wilcoxon == pytest.approx(2 / 32)
    # zeros are left out; none left: no test
    assert paired_tests([0.0, 0.0]) == (pytest.approx(math.nan, nan_ok=True),) * 2
    assert paired_tests([0.0, 1.0, 2.0, 3.0, 4.0, 5.0])[1] == pytest.approx(2 / 32)


def test_p_values_adjusted_by_holm_and_by_benjamini_hochberg():
    p = [0.01, 0.04, 0.03, 0.005]
    # Holm: sorted 0.005, 0.01, 0.03, 0.04 times 4, 3, 2, 1, kept non-decreasing
    assert adjust_p(p, "holm") == pytest.approx([0.03, 0.06, 0.06, 0.02])
    # BH: times 4/rank, kept non-increasing from the largest down
    assert adjust_p(p, "bh") == pytest.approx([0.02, 0.04, 0.04, 0.02])
    # an endpoint that could not be tested stays NaN and counts as p = 1: five in the family
    with_nan = adjust_p([*p, math.nan], "holm")
    assert with_nan[:4] == pytest.approx([0.04, 0.09, 0.09, 0.025]) and math.isnan(with_nan[4])


def test_conditions_of_one_seed_are_one_unit():
    """Two conditions of two seeds: the seeds differ, the conditions of a seed agree; resampling scenes as
    if independent would narrow the interval, resampling seeds does not."""
    rows = [
        {"name": f"a+{c}-s{seed}", "metrics": {"branches": [{"id": 1, "z": float(10 * seed + (c == "c2"))}]}}
        for c in ("c1", "c2")
        for seed in (0, 1)
    ]
    rows += [
        {"name": f"b+{c}-s{seed}", "metrics": {"branches": [{"id": 1, "z": float(10 * seed + (c == "c2") + (1 if seed else 3))}]}}
        for c in ("c1", "c2")
        for seed in (0, 1)
    ]
    scenes = ScenesSpec("make", (0, 1), {"c1": {}, "c2": {}})
    from dagpipe.studies.benchmark import scene_conditions

    spec = StatisticsSpec("branches", ("z",), (("a", "b"),), 2000, 0)
    by_seed = benchmark_statistics(rows, spec, scene_conditions(scenes), scene_seeds(scenes))
    pooled = next(r for r in by_seed.summary if r["variant"] == "a" and r["condition"] == "all")
    assert pooled["scenes"] == 4 and pooled["seeds"] == 2 and pooled["units"] == 4
    # resampling seeds: a resample is seed 0 twice (mean 0.5), seed 1 twice (10.5) or both (5.5)
    assert (pooled["low"], pooled["high"]) == (0.5, 10.5)
    pair = next(r for r in by_seed.pairs if r["condition"] == "all")
    # +3 in both scenes of seed 0, +1 in both of seed 1: two units for the tests, four records for the mean
    assert pair["mean"] == 2.0 and pair["units"] == 4 and pair["seeds"] == 2 and (pair["low"], pair["high"]) == (1.0, 3.0)
    assert paired_tests([3.0, 1.0]) == (pair["wilcoxon_p"], pair["sign_p"])


def test_primary_endpoints_are_adjusted_together_and_judged():
    rows = []
    for seed in range(8):
        rows.append({"name": f"a+c-s{seed}", "metrics": {"branches": [{"id": 1, "z": 10.0, "w": 5.0, "v": 1.0}]}})
        rows.append(
            {
                "name": f"b+c-s{seed}",
                "metrics": {"branches": [{"id": 1, "z": 9.0 - seed / 10, "w": 5.0 + (-1) ** seed * 0.1, "v": 2.0 + seed}]},
            }
        )
    primary = (
        Endpoint("a", "b", "z", "decrease", "b lowers z"),
        Endpoint("a", "b", "w", "decrease", "b lowers w"),
        Endpoint("a", "b", "v", "decrease", "b lowers v"),
    )
    scenes = {f"c-s{seed}": "c" for seed in range(8)}
    stats = benchmark_statistics(rows, StatisticsSpec("branches", ("z",), (), 500, 0, primary, "holm", 0.05), scenes)
    verdicts = {e["metric"]: e for e in stats.primary}
    # all eight seeds lower z: exact Wilcoxon p = 2/256, Holm times 2 (two tests with a p)
    assert verdicts["z"]["wilcoxon_p"] == pytest.approx(2 / 256) and verdicts["z"]["verdict"] == "holds"
    assert verdicts["w"]["verdict"] == "not shown"  # half up, half down
    assert verdicts["v"]["verdict"] == "against"  # significant, the other way
    assert verdicts["z"]["p_adjusted"] == pytest.approx(min(1.0, 3 * 2 / 256))
    table = stats.tables()[0]
    assert "| b lowers z | a → b | z | decrease |" in table and "p Holm" in table and "holds" in table


def test_a_verdict_needs_the_test_and_the_mean_to_agree():
    """Most seeds a little lower, a few heavy ones a little higher: the test on seed means says lower; when the
    record-weighted mean's interval says higher, neither way is shown."""

    def verdict(heavy_records: int) -> dict:
        rows = []
        for seed in range(20):
            heavy = seed < 4
            records = [{"id": i, "z": 10.0} for i in range(heavy_records if heavy else 1)]
            change = 0.05 if heavy else -0.1 - seed / 100
            rows.append({"name": f"a+c-s{seed}", "metrics": {"branches": records}})
            rows.append({"name": f"b+c-s{seed}", "metrics": {"branches": [{"id": r["id"], "z": 10.0 + change} for r in records]}})
        scenes = {f"c-s{seed}": "c" for seed in range(20)}
        primary = (Endpoint("a", "b", "z", "decrease", "b lowers z"),)
        (row,) = benchmark_statistics(rows, StatisticsSpec("branches", ("z",), (), 2000, 0, primary), scenes).primary
        return row

    light = verdict(1)
    assert light["seed_median"] < 0 and light["high"] < 0 and light["verdict"] == "holds"
    heavy = verdict(1000)  # the mean's interval is all above 0
    assert heavy["seed_median"] < 0 and heavy["p_adjusted"] < 0.05 and heavy["low"] > 0 and heavy["verdict"] == "not shown"


def test_runs_without_scenes_pair_by_id():
    rows = [
        {"name": "v5", "metrics": {"branches": [{"id": 1, "z": 3.0}, {"id": 2, "z": 5.0}]}},
        {"name": "v6", "metrics": {"branches": [{"id": 1, "z": 2.0}, {"id": 2, "z": 4.0}]}},
    ]
    (pair,) = [p for p in benchmark_statistics(rows, StatisticsSpec("branches", ("z",), (("v5", "v6"),), 500, 0)).pairs]
    assert pair["units"] == 2 and pair["mean"] == -1.0 and pair["seeds"] == 1


def test_an_untested_endpoint_still_counts_in_the_family():
    assert adjust_p([0.02, math.nan], "holm") == pytest.approx([0.04, math.nan], nan_ok=True)


def test_statistics_pair_records_by_scene_and_id():
    def run(name, records):
        return {"name": name, "metrics": {"branches": records}}

    rows = [
        run("a+c-s0", [{"id": 1, "z": 10.0, "thin": True, "ok": True}, {"id": 2, "z": 20.0, "thin": False, "ok": False}]),
        run("a+c-s1", [{"id": 1, "z": 30.0, "thin": True, "ok": False}]),
        run("b+c-s0", [{"id": 2, "z": 26.0, "thin": False, "ok": True}, {"id": 1, "z": 11.0, "thin": True, "ok": True}]),
        run("b+c-s1", [{"id": 1, "z": None, "thin": True, "ok": True}]),
    ]
    scenes = {"c-s0": "c", "c-s1": "c"}
    stats = benchmark_statistics(rows, StatisticsSpec("branches", ("z", "ok@thin"), (("a", "b"),), 500, 0), scenes)
    pooled = {(s["variant"], s["metric"]): s for s in stats.summary if s["condition"] == "all"}
    assert pooled[("a", "z")]["mean"] == 20.0 and pooled[("a", "z")]["units"] == 3 and pooled[("a", "z")]["scenes"] == 2
    assert pooled[("b", "z")]["mean"] == 18.5  # a record without a value does not count
    assert pooled[("a", "ok@thin")]["mean"] == 0.5 and pooled[("b", "ok@thin")]["units"] == 2  # thin records only, booleans as shares
    # a's count is z's (3); ok@thin rests on fewer, which the tables say
    assert stats.tables()[-1] == "Units: each row's count is its largest; these rest on fewer: ok@thin of a on 2 of 3."
    pair = next(p for p in stats.pairs if p["metric"] == "z" and p["condition"] == "all")
    # paired by (scene, id): +1 (id 1) and +6 (id 2) in scene 0; scene 1 has no pair
    assert pair["mean"] == 3.5 and pair["units"] == 2
    with pytest.raises(GraphError, match="'c', which is not a variant"):
        benchmark_statistics(rows, StatisticsSpec("branches", ("z",), (("a", "c"),), 500, 0), scenes)
    # records pair by id: one without an id counts in the means, not in the pairs; two with one id are an error
    rows[2]["metrics"]["branches"].append({"z": 100.0})
    again = benchmark_statistics(rows, StatisticsSpec("branches", ("z",), (("a", "b"),), 500, 0), scenes)
    assert next(p for p in again.pairs if p["condition"] == "all")["units"] == 2
    assert next(s for s in again.summary if s["variant"] == "b" and s["condition"] == "all")["units"] == 3
    rows[2]["metrics"]["branches"].append({"id": 2, "z": 1.0})
    with pytest.raises(GraphError, match="share an id"):
        benchmark_statistics(rows, StatisticsSpec("branches", ("z",), (("a", "b"),), 500, 0), scenes)


def test_variant_names_with_a_plus_and_a_single_scene():
    rows = [{"name": "gf+bil+c-s0", "metrics": {"branches": [{"id": 1, "z": 4.0}]}}]
    stats = benchmark_statistics(rows, StatisticsSpec("branches", ("z",), (), 500, 0), {"c-s0": "c"})
    row = stats.summary[0]
    assert row["variant"] == "gf+bil" and row["mean"] == 4.0 and math.isnan(row["low"])  # one scene: no interval
    assert "4 [one seed]" in stats.tables()[0]


def test_scene_edits_name_every_condition_and_seed():
    scenes = ScenesSpec("stereo", (0, 1), {"paper": {}, "far": {"distance_factor": 2.0}}, {"scale": 0.5})
    edits = scene_edits(scenes)
    assert [e["name"] for e in edits] == ["paper-s0", "paper-s1", "far-s0", "far-s1"]
    assert edits[2]["set"] == {"stereo.scale": 0.5, "stereo.distance_factor": 2.0, "stereo.seed": 0}
    assert scene_seeds(scenes) == {"paper-s0": "s0", "paper-s1": "s1", "far-s0": "s0", "far-s1": "s1"}


SPEC = f"""
name: small_benchmark
include: [{ROOT}/graphs/v5.yaml, {ROOT}/graphs/v6.yaml]
skip: [figures]
scenes:
  node: stereo
  seeds: 2
  set: {{scale: 0.2, supersample: 1}}
  conditions:
    paper: {{}}
    far: {{distance_factor: 2.0}}
statistics:
  records: branches
  metrics: [sigma_z_mm, gt_branch_mae_mm, branch_connected@thin]
  pairs: [[v5, v6]]
  resamples: 500
"""


@pytest.mark.slow
def test_small_benchmark_runs_and_reports(tmp_path, capsys):
    spec = write(tmp_path / "bench.yaml", SPEC)
    out = tmp_path / "out"
    assert (
        main(["ablate", str(spec), "--set", "disparity.num_disparities=32", "--cache", str(tmp_path / "cache"), "--out", str(out), "-q"])
        == 0
    )
    printed = capsys.readouterr().out
    assert "| v5 → v6 | gt_branch_mae_mm |" in printed
    # each run exported its metrics only, not its maps and clouds
    run_dir = out / "v6+far-s1"
    assert sorted(p.name for p in run_dir.iterdir() if not p.name.startswith(".")) == ["metrics.json", "run.json"]
    found = json.loads((out / "statistics.json").read_text())
    summary = {(s["variant"], s["condition"], s["metric"]): s for s in found["summary"]}
    # 2 versions x (2 conditions + pooled) x 3 metrics, each over its scenes
    assert (
        len(summary) == 18
        and summary[("v6", "all", "gt_branch_mae_mm")]["scenes"] == 4
        and summary[("v6", "far", "gt_branch_mae_mm")]["scenes"] == 2
    )
    for s in found["summary"]:
        assert s["low"] <= s["mean"] <= s["high"]
    # the far scenes are the same pictures with half the disparity: their depth errors are larger
    assert summary[("v6", "far", "gt_branch_mae_mm")]["mean"] > summary[("v6", "paper", "gt_branch_mae_mm")]["mean"]
    assert main(["report", str(out)]) == 0
    page = (out / "report.html").read_text()
    assert "Benchmark: means and 95 % intervals over scenes" in page and 'alt="gt_branch_mae_mm intervals"' in page
    assert "report_metric_" not in "".join(p.name for p in out.iterdir())  # no bar per run for a benchmark


def test_spec_errors_are_named(tmp_path):
    spec = write(
        tmp_path / "bad.yaml",
        f"include: [{ROOT}/graphs/v6.yaml]\nscenes: {{seeds: 0, conditions: {{all: {{}}, big: 5}}}}\n"
        "across: [{name: x}]\nstatistics: {metrics: [], resamples: 5, seed: abc}\n",
    )
    with pytest.raises(GraphError) as caught:
        from dagpipe.studies.ablate import load_spec

        load_spec(spec)
    text = str(caught.value)
    assert "scenes.node" in text and "scenes.seeds" in text and "statistics.metrics" in text and "statistics.resamples" in text
    assert "scenes.conditions.all" in text and "scenes.conditions.big" in text and "statistics.seed" in text and "not 'across'" in text


def test_a_metric_no_record_has_is_said(caplog):
    import logging

    rows = [
        {"name": "a+c-s0", "metrics": {"branches": [{"id": 1, "sigma_z_mm": 3.0}]}},
        {"name": "a+c-s1", "metrics": {"branches": [{"id": 1, "sigma_z_mm": 4.0}]}},
    ]
    with caplog.at_level(logging.WARNING, logger="dagpipe"):
        stats = benchmark_statistics(rows, StatisticsSpec("branches", ("sigma_zmm",), (), 500, 0), {"c-s0": "c", "c-s1": "c"})
    assert stats.summary[0]["units"] == 0
    assert "no record of 'branches' has a value for 'sigma_zmm'" in caplog.text and "sigma_z_mm" in caplog.text
