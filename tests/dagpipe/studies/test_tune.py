"""dagpipe tune: a known optimum found, a study that resumes, held-out scenes kept apart, a best graph that runs."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from dagpipe.cli import main
from dagpipe.errors import DagpipeError, GraphError
from dagpipe.execution.hooks import Hook, TrialEvent
from dagpipe.studies.tune import load_tune_spec, tune
from tests.conftest import write

BOWL = """
name: bowl
nodes:
  make: {stage: toy_make, config: {n: 50}}
  bowl: {stage: toy_bowl, inputs: {numbers: make}, config: {gain: GAIN}}
metrics: bowl
outputs: [bowl]
"""

SPEC = """
name: bowl
base: bowl.yaml
space:
  bowl.x: {low: -2.0, high: 4.0}
  bowl.y: {low: -3.0, high: 2.0}
  bowl.width: {low: 1, high: 9}
objective: {minimize: loss}
scenes: {node: make, seeds: [0, 1, 2]}
held_out: {seeds: [7]}
trials: 40
seed: 0
slices: 3
"""


def _spec(tmp_path, gain=0.0, **replace):
    write(tmp_path / "bowl.yaml", BOWL.replace("GAIN", str(gain)))
    text = SPEC
    for old, new in replace.items():
        text = text.replace(old, new)
    return load_tune_spec(write(tmp_path / "tune.yaml", text))


def _mean(seed: int, n: int = 50) -> float:
    return float(np.random.default_rng(seed).standard_normal(n).astype(np.float32).mean())


@pytest.mark.slow
def test_finds_the_known_optimum_and_writes_a_graph_that_runs(tmp_path, capsys):
    result = tune(_spec(tmp_path), tmp_path / "cache", tmp_path / "out")
    assert result.best["bowl.x"] == pytest.approx(1.5, abs=0.35) and result.best["bowl.y"] == pytest.approx(-0.5, abs=0.35)
    assert result.best["bowl.width"] == 3
    assert result.tuned_value["train"] < 0.1 < result.base_value["train"] == pytest.approx(1.5**2 + 0.5**2 + 0.4)
    # the upstream node ran once per scene for all trials: most stage runs came from the cache
    assert result.stage_runs_cached > 0.45 * result.stage_runs
    # each slice passes through the optimum, and rises towards the ends of the range
    for name, points in result.slices.items():
        values = dict(points)
        assert values[result.best[name]] == pytest.approx(result.tuned_value["train"])
        assert points[0][1] > result.tuned_value["train"] and points[-1][1] > result.tuned_value["train"]
    assert main(["run", str(result.graph_file), "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "best"), "--json", "-q"]) == 0
    assert json.loads(capsys.readouterr().out)["metrics"]["loss"] == pytest.approx(result.tuned_value["train"])
    found = json.loads((tmp_path / "out" / "tuning.json").read_text())
    assert found["trials"] == 40 and set(found["importances"]) == {"bowl.x", "bowl.y", "bowl.width"}
    # the report of a tuning: best against base, the importances and a slice per parameter
    assert main(["report", str(tmp_path / "out")]) == 0
    page = (tmp_path / "out" / "report.html").read_text()
    assert "Tuning: best against base" in page and page.count('alt="slice ') == 3 and 'alt="importances"' in page


@pytest.mark.slow
def test_the_same_seed_gives_the_same_tuning(tmp_path):
    first = tune(_spec(tmp_path / "a"), tmp_path / "a" / "cache", tmp_path / "a" / "out", trials=8)
    second = tune(_spec(tmp_path / "b"), tmp_path / "b" / "cache", tmp_path / "b" / "out", trials=8)
    assert first.best == second.best


@pytest.mark.slow
def test_a_trials_scenes_side_by_side_on_a_pool_tune_as_one_after_another(tmp_path):
    local = tune(_spec(tmp_path), tmp_path / "local", tmp_path / "out-local", trials=6)
    pooled = tune(_spec(tmp_path), tmp_path / "pooled", tmp_path / "out-pooled", trials=6, executor="processes", workers=2)
    assert pooled.best == local.best and pooled.tuned_value == local.tuned_value and pooled.base_value == local.base_value
    assert pooled.stage_runs == local.stage_runs and pooled.stage_runs_cached == local.stage_runs_cached


@pytest.mark.slow
def test_a_resumed_study_continues_its_trial_numbers(tmp_path):
    spec = _spec(tmp_path, **{"slices: 3": "slices: 0"})
    numbers = []
    tune(spec, tmp_path / "cache", tmp_path / "out", trials=5, hooks=_Trials(numbers))
    again = tune(spec, tmp_path / "cache", tmp_path / "out", trials=8, hooks=_Trials(numbers))
    assert numbers == list(range(8)) and again.trials == 8
    # a changed space is another study, not a resumed one
    changed = _spec(tmp_path, **{"slices: 3": "slices: 0", "high: 4.0": "high: 5.0"})
    assert tune(changed, tmp_path / "cache", tmp_path / "out", trials=2).trials == 2


@pytest.mark.slow
def test_held_out_scenes_are_never_tuned_on(tmp_path):
    # the optimum in x moves with each scene's numbers: tuned on seeds 0-2, it sits at their average
    gain = 10.0
    result = tune(_spec(tmp_path, gain=gain), tmp_path / "cache", tmp_path / "out")
    train = [_mean(s) for s in (0, 1, 2)]
    assert result.best["bowl.x"] == pytest.approx(1.5 + gain * np.mean(train), abs=0.35)
    x, y, width = result.best["bowl.x"], result.best["bowl.y"], result.best["bowl.width"]
    held = (x - 1.5 - gain * _mean(7)) ** 2 + (y + 0.5) ** 2 + (width - 3) ** 2 / 10
    assert result.tuned_value["held_out"] == pytest.approx(held, rel=1e-5)


def test_spec_problems_are_named(tmp_path):
    with pytest.raises(GraphError) as caught:
        _spec(
            tmp_path,
            **{
                "held_out: {seeds: [7]}": "held_out: {seeds: [1, 7]}",
                "{low: 1, high: 9}": "{low: 9, high: 1}",
                "{minimize: loss}": "{lower: loss}",
            },
        )
    text = str(caught.value)
    assert "held-out seeds [1] are training seeds too" in text and "space.bowl.width" in text and "objective" in text
    # another condition of the training seeds shares their layouts: it is no held-out scene
    with pytest.raises(GraphError, match="held_out.conditions run on the held-out seeds"):
        _spec(tmp_path, **{"held_out: {seeds: [7]}": "held_out: {conditions: {big: {n: 80}}}"})
    both = _spec(tmp_path, **{"held_out: {seeds: [7]}": "held_out: {seeds: [7, 8], conditions: {big: {n: 80}}}"})
    assert sorted(e["name"] for e in both.held_out) == ["held-default-s7", "held-default-s8", "other-big-s7", "other-big-s8"]
    wrong_metric = _spec(tmp_path, **{"{minimize: loss}": "{minimize: los}"})
    with pytest.raises(DagpipeError, match=r"metric 'los' is not a number in its metrics \(did you mean 'loss'\?\)"):
        tune(wrong_metric, tmp_path / "cache", tmp_path / "out", trials=1)
    wrong_field = _spec(tmp_path, **{"bowl.y:": "bowl.z:"})
    with pytest.raises(GraphError, match="bowl"):
        tune(wrong_field, tmp_path / "cache", tmp_path / "out", trials=1)


@pytest.mark.slow
def test_two_processes_share_one_study(tmp_path):
    import subprocess
    import sys

    import optuna

    from tests.conftest import ROOT

    spec = _spec(tmp_path, **{"slices: 3": "slices: 0"})
    command = [sys.executable, "-m", "dagpipe", "tune", spec.file, "--trials", "12", "--json", "-q", "--cache", str(tmp_path / "cache")]
    procs = [
        subprocess.Popen(
            [*command, "--out", str(tmp_path / f"out{k}")], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for k in range(2)
    ]
    outputs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [e[-2000:] for _, e in outputs]
    study = json.loads(outputs[0][0])["study"].split("(study ")[1].rstrip(")")
    trials = optuna.load_study(study_name=study, storage=f"sqlite:///{tmp_path / 'cache' / 'tune' / 'bowl.db'}").trials
    numbers = [t.number for t in trials if t.state == optuna.trial.TrialState.COMPLETE]
    # together they stop at the study's 12 trials (one more when both finish a trial at once), numbered once each
    assert 12 <= len(numbers) <= 13 and sorted(numbers) == list(range(len(numbers)))


def test_a_stage_choice_of_the_nodes_own_stage_keeps_its_config(tmp_path):
    from dagpipe.model.loader import load_raw
    from dagpipe.model.registry import registry
    from dagpipe.studies.tune import apply_params

    spec = _spec(
        tmp_path,
        gain=2.0,
        **{"  bowl.width: {low: 1, high: 9}": "  bowl.width: {low: 1, high: 9}\n  bowl.stage: {choices: [toy_bowl, toy_bowl]}"},
    )
    raw = load_raw(spec.base, registry())
    # the field is listed before the stage choice: the choice comes first, and the node's own stage changes nothing
    apply_params(raw, spec, {"bowl.x": 1.25, "bowl.stage": "toy_bowl"}, registry(), "test")
    assert raw.nodes["bowl"].config["gain"] == 2.0 and raw.nodes["bowl"].config["x"] == 1.25


@pytest.mark.slow
def test_an_edited_base_is_another_study(tmp_path):
    spec = _spec(tmp_path, **{"slices: 3": "slices: 0"})
    numbers = []
    tune(spec, tmp_path / "cache", tmp_path / "out", trials=3, hooks=_Trials(numbers))
    edited = _spec(tmp_path, gain=5.0, **{"slices: 3": "slices: 0"})  # same spec file, the base graph changed
    tune(edited, tmp_path / "cache", tmp_path / "out", trials=3, hooks=_Trials(numbers))
    assert numbers == [0, 1, 2, 0, 1, 2]


class TestStudyFiles:
    """The study's files in <cache>/tune are opened as the cache opens its own: no links, regular files only."""

    @staticmethod
    def _tune(tmp_path, capsys):
        write(tmp_path / "bowl.yaml", BOWL.replace("GAIN", "0"))
        write(tmp_path / "tune.yaml", SPEC.replace("slices: 3", "slices: 0"))
        code = main(
            ["tune", str(tmp_path / "tune.yaml"), "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "out"), "--trials", "2", "-q"]
        )
        captured = capsys.readouterr()
        assert "Traceback" not in captured.err and "internal error" not in captured.err
        return code, captured.err

    def test_a_link_at_the_lock_truncates_nothing(self, tmp_path, capsys):
        precious = write(tmp_path / "precious.txt", "keep me")
        (tmp_path / "cache" / "tune").mkdir(parents=True)
        (tmp_path / "cache" / "tune" / "bowl.lock").symlink_to(precious)
        code, err = self._tune(tmp_path, capsys)
        assert code == 1 and "bowl.lock is a symbolic link" in err
        assert precious.read_text() == "keep me"

    def test_a_fifo_at_the_lock_is_refused_not_waited_on(self, tmp_path, capsys):
        import os

        (tmp_path / "cache" / "tune").mkdir(parents=True)
        os.mkfifo(tmp_path / "cache" / "tune" / "bowl.lock")
        code, err = self._tune(tmp_path, capsys)
        assert code == 1 and "bowl.lock is not a regular file" in err

    def test_a_link_at_the_database_writes_nothing_outside_the_cache(self, tmp_path, capsys):
        outside = tmp_path / "elsewhere.db"
        (tmp_path / "cache" / "tune").mkdir(parents=True)
        (tmp_path / "cache" / "tune" / "bowl.db").symlink_to(outside)
        code, err = self._tune(tmp_path, capsys)
        assert code == 1 and "bowl.db cannot be used (it is a symbolic link" in err and not outside.exists()

    @pytest.mark.parametrize("content", [b"not a database at all", b"SQLite format 3\x00" + b"\x00" * 80])
    def test_a_corrupt_or_truncated_database_is_named_with_what_to_do(self, tmp_path, capsys, content):
        (tmp_path / "cache" / "tune").mkdir(parents=True)
        (tmp_path / "cache" / "tune" / "bowl.db").write_bytes(content)
        code, err = self._tune(tmp_path, capsys)
        assert code == 1 and "bowl.db cannot be used" in err and "move it aside" in err

    def test_a_folder_in_place_of_the_database_or_a_linked_study_folder(self, tmp_path, capsys):
        (tmp_path / "cache" / "tune" / "bowl.db").mkdir(parents=True)
        code, err = self._tune(tmp_path, capsys)
        assert code == 1 and "not a regular file" in err
        import shutil

        shutil.rmtree(tmp_path / "cache" / "tune")
        (tmp_path / "elsewhere").mkdir()
        (tmp_path / "cache" / "tune").symlink_to(tmp_path / "elsewhere")
        code, err = self._tune(tmp_path, capsys)
        assert code == 1 and "tune is a symbolic link" in err and not any((tmp_path / "elsewhere").iterdir())


def test_a_weighted_objective_is_the_weighted_sum_of_its_metrics(tmp_path):
    """A metric to keep high, weighted negative beside one to keep low: the trade a score without truth needs
    with its support (docs: judge versions without truth)."""
    spec = _spec(tmp_path, **{"{minimize: loss}": "{minimize: {loss: 1.0, mean: -20.0}}"})
    result = tune(spec, tmp_path / "cache", tmp_path / "out", trials=1)
    base_loss = 1.5**2 + 0.5**2 + (1 - 3) ** 2 / 10  # x = y = 0, width 1, gain 0
    expected = np.mean([base_loss - 20.0 * _mean(seed) for seed in (0, 1, 2)])
    assert result.base_value["train"] == pytest.approx(expected)


def test_a_study_of_frames_whose_files_changed_is_another_study(tmp_path):
    """The same spec and base over files that now hold other frames: the trials of the old frames are not resumed."""
    frame = write(tmp_path / "frame.txt", " ".join(str(v) for v in np.linspace(-1, 1, 50)))
    write(
        tmp_path / "bowl.yaml",
        BOWL.replace("GAIN", "5.0").replace("{stage: toy_make, config: {n: 50}}", f"{{stage: toy_folder, config: {{path: {frame}}}}}"),
    )
    text = SPEC.replace("scenes: {node: make, seeds: [0, 1, 2]}\nheld_out: {seeds: [7]}\n", "").replace("slices: 3", "slices: 0")
    spec = load_tune_spec(write(tmp_path / "tune.yaml", text + "scenes: {node: make, seeds: null, conditions: {one: {}}}\n"))
    numbers: list[int] = []
    tune(spec, tmp_path / "cache", tmp_path / "out", trials=3, hooks=_Trials(numbers))
    frame.write_text(" ".join(str(v) for v in np.linspace(0, 2, 50)))  # the same path, another frame
    tune(spec, tmp_path / "cache", tmp_path / "out", trials=3, hooks=_Trials(numbers))
    assert numbers == [0, 1, 2, 0, 1, 2]


def test_a_space_over_what_measures_the_results_is_refused(tmp_path):
    """Tuning the score's own settings moves the ruler, not the depth: refused before any trial, as is the metrics'."""
    from dagpipe.model.registry import registry
    from dagpipe.studies.tune import check_space
    from tests.conftest import ROOT

    text = (
        f"name: t\nbase: {ROOT / 'graphs' / 'v6.yaml'}\n"
        "space: {branch_quality.noise_px: {low: 0.01, high: 2.0}, photometric_depth.min_zncc: {low: 0.9, high: 0.99}, "
        "adaptive_bilateral.alpha_d: {low: 1, high: 2}}\n"
        "objective: {minimize: avg_est_mask_mae_mm}\nscenes: {node: stereo, seeds: [0]}\n"
    )
    spec = load_tune_spec(write(tmp_path / "t.yaml", text))
    with pytest.raises(GraphError) as error:
        check_space(spec, registry())
    said = str(error.value)
    assert "node 'branch_quality' (stage 'branch_quality') measures the results" in said and "space.branch_quality.noise_px" in said
    assert "node 'photometric_depth'" in said and "adaptive_bilateral" not in said


def test_a_space_that_moves_what_the_score_measures_against_is_said(tmp_path, caplog):
    """Tuning the matcher changes the disparity the photometric reference searches by: allowed, and said; tuning
    a depth stage changes nothing the measuring nodes measure against, and is not."""
    import logging

    from dagpipe.model.registry import registry
    from dagpipe.studies.tune import check_space
    from tests.conftest import ROOT

    text = (
        f"name: t\nbase: {ROOT / 'graphs' / 'v6.yaml'}\nspace: SPACE\n"
        "objective: {minimize: avg_est_mask_mae_mm}\nscenes: {node: stereo, seeds: [0]}\n"
    )
    for space, said in (
        ("{disparity.block_size: {low: 3, high: 7, step: 2}}", True),
        ("{adaptive_bilateral.alpha_d: {low: 1, high: 2}}", False),
    ):
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            check_space(load_tune_spec(write(tmp_path / "t.yaml", text.replace("SPACE", space))), registry())
        moved = [r.getMessage() for r in caplog.records if "measures against" in r.getMessage()]
        assert bool(moved) == said
        if said:
            assert any("'photometric_depth' measures against (its input 'disparity', from 'disparity')" in m for m in moved)


@pytest.mark.parametrize(
    "old, new, message",
    [
        ("bowl.width: {low: 1, high: 9}", "bowl.width: {low: 1, high: 9, step: 100}", "step 100 is larger than the range [1, 9]"),
        ("bowl.width: {low: 1, high: 9}", "bowl.width: {low: 1, high: 9, step: 2, choices: [1, 3]}", "'high' goes with a range"),
        ("objective: {minimize: loss}", "objective: {minimize: {loss: .nan}}", "a weight is a finite number other than 0"),
        ("objective: {minimize: loss}", "objective: {minimize: {loss: 0}}", "a metric of weight 0 counts for nothing"),
        ("seeds: [0, 1, 2]", "seeds: [0, 1, 0]", "seeds [0] are listed more than once"),
        ("held_out: {seeds: [7]}", "held_out: {seeds: [7, 7]}", "held-out seeds [7] are listed more than once"),
    ],
)
def test_a_space_or_objective_that_would_mislead_is_refused(tmp_path, old, new, message):
    with pytest.raises(GraphError, match=message.replace("[", r"\[").replace("]", r"\]")):
        _spec(tmp_path, **{old: new})


@pytest.mark.slow
def test_a_trial_with_an_empty_result_is_pruned_and_the_study_goes_on(tmp_path, caplog):
    write(tmp_path / "bowl.yaml", BOWL.replace("GAIN", "0").replace("config: {gain: 0}", "config: {gain: 0, empty_above: 3.0}"))
    write(tmp_path / "tune.yaml", SPEC.replace("slices: 3", "slices: 5"))
    result = tune(load_tune_spec(tmp_path / "tune.yaml"), tmp_path / "cache", tmp_path / "out", trials=12)
    assert result.trials >= 1 and result.best["bowl.x"] <= 3.0
    # the slice through x reaches the empty region: its points there are NaN, the others numbers, and the result is written
    values = [v for _, v in result.slices["bowl.x"]]
    assert any(math.isnan(v) for v in values) and any(math.isfinite(v) for v in values)
    assert (tmp_path / "out" / "tuning.json").is_file() and result.graph_file.is_file()
    said = [r.getMessage() for r in caplog.records if "is pruned" in r.getMessage()]
    assert said and all("null" in m for m in said)
    # every pruned trial is said and counted, apart from the completed ones
    assert len(said) == result.pruned == json.loads((tmp_path / "out" / "tuning.json").read_text())["pruned"]
    assert f"({result.pruned} more pruned" in (tmp_path / "out" / "tuning.md").read_text()


class _Trials(Hook):
    """The trial numbers a tuning reports, in order."""

    def __init__(self, numbers: list[int]) -> None:
        self.numbers = numbers

    def trial_finished(self, trial: TrialEvent) -> None:
        self.numbers.append(trial.number)


def test_scenes_without_seeds_are_one_per_condition_and_hold_out_other_frames(tmp_path):
    from dagpipe.studies.benchmark import scene_edits, scene_seeds
    from tests.conftest import ROOT

    text = (
        f"name: t\nbase: {ROOT / 'graphs' / 'examples' / 'own_data.yaml'}\nspace: {{adaptive_bilateral.alpha_d: {{low: 1, high: 2}}}}\n"
        "objective: {minimize: avg_est_mask_mae_mm}\n"
        "scenes: {node: stereo, seeds: null, conditions: {a: {left: a.png}, b: {left: b.png, segment.path: b.json}}}\n"
    )
    spec = load_tune_spec(write(tmp_path / "t.yaml", text + "held_out: {conditions: {c: {left: c.png}}}\n"))
    assert scene_edits(spec.scenes) == [
        {"name": "a", "set": {"stereo.left": "a.png"}},
        {"name": "b", "set": {"stereo.left": "b.png", "segment.path": "b.json"}},  # another node's field, named in full
    ]
    assert scene_seeds(spec.scenes) == {"a": "a", "b": "b"}
    assert [e["name"] for e in spec.held_out] == ["other-c"] and spec.name == "t"
    with pytest.raises(GraphError, match="have no seeds"):
        load_tune_spec(write(tmp_path / "u.yaml", text + "held_out: {seeds: [3]}\n"))
    for again in ("{left: b.png, segment.path: b.json}", "{stereo.left: b.png, segment.path: b.json}"):  # the node named or not
        with pytest.raises(GraphError, match="held-out condition 'again' is the training condition 'b' again"):
            load_tune_spec(write(tmp_path / "v.yaml", text + f"held_out: {{conditions: {{again: {again}}}}}\n"))
