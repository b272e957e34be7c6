"""Automatic tuning of a graph's parameters over scenes, held-out evaluation and sensitivity.

A tuning spec (YAML, data only)::

    name: tune_v6
    base: ../graphs/v6.yaml          # relative to the spec
    skip: [figures]
    space:                           # NODE.FIELD (or NODE, for a drop)
      mad_global.tau_mad: {low: 2.0, high: 5.0}
      adaptive_bilateral.alpha_d: {low: 0.5, high: 3.0, log: true}
      local_mad.window: {choices: [5, 7, 9]}
      spatial_consensus.min_consensus: {low: 0.1, high: 0.6, step: 0.05}
      guided_filter: {drop: [false, true]}           # keep the node or drop it
      disparity.stage: {choices: [sgbm, defom]}      # a choice between stages
    objective:
      minimize: avg_gt_branch_mae_mm                       # or maximize: ..., or
      # minimize: {avg_gt_branch_mae_mm: 1.0, avg_contamination: 50.0}   (a weighted sum)
    scenes:                          # the training scenes: as a benchmark's (dagpipe.studies.benchmark)
      node: stereo
      seeds: [0, 1, 2, 3]
      set: {scale: 0.25}
      conditions: {paper: {}}
    held_out:                        # scenes the tuning never sees, reported beside the training ones
      seeds: [10, 11]                # of the training conditions
      conditions: {overcast: {lighting: overcast}}   # and other conditions (the held-out seeds: never a training layout)
    trials: 40
    seed: 0                          # the sampler's: a tuning is reproducible
    slices: 5                        # points per parameter of the 1-D slices through the optimum (0: none)

Each trial's objective is the mean over the training scenes of the
objective (a scalar metric of each run's metrics summary, or a weighted sum
of them). Trials run through the cache like any run, so the stages upstream
of the tuned fields run once for all trials; the share of stage runs the
cache saved is printed. The search is Optuna's (TPE by default, seeded);
its study is kept in the cache folder (``tune/<name>.db``, Optuna's RDB
storage on SQLite), so an interrupted tuning resumes where it stopped (its
trial numbers go on) and two processes given the same spec share it. The
outcome: the best configuration as a graph file that ``extends`` the base
(``dagpipe run`` takes it), ``tuning.json`` and ``tuning.md`` with the best
and the base's objective on the training and the held-out scenes, the
parameters' importances (Optuna's fANOVA) and the slices.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import stat
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Literal, Mapping, cast

import yaml

from dagpipe.cache import open_cache
from dagpipe.cache.runs import new_run_id
from dagpipe.errors import DagpipeError, GraphError, OutputError, Problem
from dagpipe.execution.executors import ExecutorName, TLSFiles, open_executor, run_frames
from dagpipe.execution.hooks import Hook, Hooks, RunStart, TrialEvent
from dagpipe.execution.records import keep_record, recording, run_record
from dagpipe.fileio import open_regular, write_text
from dagpipe.model.dataset import Frame
from dagpipe.model.graph import Graph, build_graph, did_you_mean
from dagpipe.model.loader import load_raw, read_yaml
from dagpipe.model.raw import good_name
from dagpipe.model.registry import registry
from dagpipe.studies.benchmark import ScenesSpec, parse_scenes, scene_edits, seeds_once
from dagpipe.studies.spec import apply_edits
from dagpipe.tables import format_cell, numeric, render

__all__ = ["TuneSpec", "Dimension", "load_tune_spec", "is_tune_spec", "check_space", "tune", "TuningResult"]

TUNE_KEYS = ("name", "description", "base", "skip", "space", "objective", "scenes", "held_out", "trials", "seed", "slices")


@dataclass(frozen=True)
class Dimension:
    """One tuned parameter: ``NODE.FIELD`` over a range or choices, ``NODE.stage`` over stages, or ``NODE``
    kept or dropped."""

    name: str
    kind: str  # "float", "int", "choice", "drop"
    low: float | None = None
    high: float | None = None
    log: bool = False
    step: float | None = None
    choices: tuple[Any, ...] = ()

    def edit(self, value: Any) -> dict[str, Any]:
        """The variant edit (``dagpipe.studies.ablate`` keys) that sets this parameter to ``value``."""
        if self.kind == "drop":
            return {"drop": [self.name]} if value else {}
        node, _, name = self.name.partition(".")
        if name == "stage":
            return {"replace": {node: {"stage": value}}}
        return {"set": {self.name: value}}


@dataclass
class TuneSpec:
    name: str
    file: str
    base: Path
    space: list[Dimension]
    objective: dict[str, float]  # metric -> weight
    direction: Literal["minimize", "maximize"]
    scenes: ScenesSpec
    held_out: list[dict[str, Any]] = field(default_factory=list)  # across edits of the held-out scenes
    skip: list[str] = field(default_factory=list)
    trials: int = 40
    seed: int = 0
    slices: int = 5

    @property
    def digest(self) -> str:
        """What a study must agree on to be resumed: base, space, objective, training scenes."""
        data = json.dumps(
            [str(self.base), [vars(d) for d in self.space], self.objective, self.direction, scene_edits(self.scenes), self.skip],
            sort_keys=True,
            default=str,
        )
        return hashlib.sha256(data.encode()).hexdigest()[:12]


def _dimension(name: str, value: Any, file: str, problems: list[Problem]) -> Dimension | None:
    where = f"space.{name}"
    if not isinstance(value, Mapping):
        problems.append(
            Problem("a parameter is {low, high[, log, step]}, {choices: [...]} or {drop: [false, true]}", file=file, field=where)
        )
        return None
    if "drop" in value:
        if "." in name:
            problems.append(Problem("drop takes a node's name, not NODE.FIELD", file=file, field=where))
        return Dimension(name, "drop", choices=(False, True))
    if "choices" in value:
        for key in sorted(set(value) - {"choices"}):
            problems.append(
                Problem(
                    f"'{key}' goes with a range (low, high), not with choices: give one or the other", file=file, field=f"{where}.{key}"
                )
            )
        choices = value["choices"]
        if not isinstance(choices, list) or len(choices) < 2:
            problems.append(Problem("choices is a list of at least two values", file=file, field=where))
            return None
        return Dimension(name, "choice", choices=tuple(choices))
    low, high = value.get("low"), value.get("high")
    if (
        not isinstance(low, (int, float))
        or not isinstance(high, (int, float))
        or isinstance(low, bool)
        or isinstance(high, bool)
        or not low < high
    ):
        problems.append(Problem(f"low and high are numbers with low < high, got {low!r} and {high!r}", file=file, field=where))
        return None
    log, step = bool(value.get("log", False)), value.get("step")
    if log and low <= 0:
        problems.append(Problem("a log range needs low > 0", file=file, field=where))
    if log and step is not None:
        problems.append(Problem("a range is either log or stepped, not both", file=file, field=where))
    if step is not None and (not isinstance(step, (int, float)) or isinstance(step, bool) or not 0 < step < math.inf):
        problems.append(Problem(f"step is a positive number, got {step!r}", file=file, field=f"{where}.step"))
        step = None
    if step is not None and step > high - low:
        problems.append(
            Problem(
                f"step {step:g} is larger than the range [{low:g}, {high:g}]: the range would collapse to {low:g}",
                file=file,
                field=f"{where}.step",
            )
        )
    unknown = set(value) - {"low", "high", "log", "step"}
    for key in sorted(unknown):
        problems.append(Problem(f"unknown key '{key}' (low, high, log, step, choices, drop)", file=file, field=f"{where}.{key}"))
    integer = isinstance(low, int) and isinstance(high, int) and (step is None or isinstance(step, int))
    return Dimension(name, "int" if integer else "float", float(low), float(high), log, None if step is None else float(step))


def load_tune_spec(path: str | os.PathLike[str]) -> TuneSpec:
    """Read and check a tuning spec; one GraphError lists every problem."""
    path = Path(path)
    file = str(path)
    data = read_yaml(path)
    problems = [Problem(f"unknown key '{k}'{did_you_mean(str(k), TUNE_KEYS)}", file=file, field=str(k)) for k in data if k not in TUNE_KEYS]
    name = data.get("name", path.stem)
    if not good_name(name):
        problems.append(
            Problem(f"a spec name is a word without '/' (it names the study and the out directory), got {name!r}", file=file, field="name")
        )
    base = data.get("base")
    if not isinstance(base, str):
        problems.append(Problem("give the 'base' graph file the tuning starts from", file=file, field="base"))
    space_data = data.get("space")
    if not isinstance(space_data, Mapping) or not space_data:
        problems.append(Problem("space maps NODE.FIELD (or NODE, for a drop) to its range or choices", file=file, field="space"))
        space_data = {}
    space = [d for k, v in space_data.items() if (d := _dimension(str(k), v, file, problems)) is not None]
    dropped = {d.name for d in space if d.kind == "drop"}
    for d in space:  # a trial that drops the node could not set its fields
        if d.kind != "drop" and d.name.split(".", 1)[0] in dropped:
            problems.append(
                Problem(
                    f"node '{d.name.split('.', 1)[0]}' may be dropped by the tuning: it cannot also have tuned fields",
                    file=file,
                    field=f"space.{d.name}",
                )
            )
    objective_data = data.get("objective")
    direction, objective = "minimize", {}
    if not isinstance(objective_data, Mapping) or len(objective_data) != 1 or next(iter(objective_data)) not in ("minimize", "maximize"):
        problems.append(
            Problem(
                "objective is {minimize: METRIC} or {maximize: METRIC}, METRIC a name or {name: weight, ...}", file=file, field="objective"
            )
        )
    else:
        direction, target = next(iter(objective_data.items()))
        if isinstance(target, str):
            objective = {target: 1.0}
        elif (
            isinstance(target, Mapping) and target and all(isinstance(w, (int, float)) and not isinstance(w, bool) for w in target.values())
        ):
            objective = {str(k): float(w) for k, w in target.items()}
            for k, w in objective.items():
                if not math.isfinite(w) or w == 0:
                    problems.append(
                        Problem(
                            f"a weight is a finite number other than 0 (a metric of weight 0 counts for nothing: leave it out), got {w}",
                            file=file,
                            field=f"objective.{direction}.{k}",
                        )
                    )
        else:
            problems.append(
                Problem(
                    "the objective is a metric's name or a mapping of metric names to weights", file=file, field=f"objective.{direction}"
                )
            )
    scenes = parse_scenes(data.get("scenes"), file, problems)
    if scenes is None:
        problems.append(Problem("give the training 'scenes' (node, seeds, set, conditions), as a benchmark's", file=file, field="scenes"))
    held = data.get("held_out") or {}
    held_out: list[dict[str, Any]] = []
    if not isinstance(held, Mapping):
        problems.append(Problem("held_out is {seeds: [...], conditions: {...}}", file=file, field="held_out"))
    elif scenes is not None:
        seeds = held.get("seeds") or []
        if not isinstance(seeds, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in seeds):
            problems.append(Problem(f"held_out.seeds is a list of integers, got {seeds!r}", file=file, field="held_out.seeds"))
            seeds = []
        elif seeds and not scenes.seeds:
            problems.append(
                Problem(
                    "the training scenes have no seeds (seeds: null): hold out other frames as held_out.conditions",
                    file=file,
                    field="held_out.seeds",
                )
            )
            seeds = []
        seeds = seeds_once(seeds, "held-out seeds", file, "held_out.seeds", problems)
        overlap = sorted(set(seeds) & set(scenes.seeds))
        if overlap:
            problems.append(
                Problem(
                    f"held-out seeds {overlap} are training seeds too: a held-out scene is one the tuning never saw",
                    file=file,
                    field="held_out.seeds",
                )
            )
        if seeds:
            held_out += [
                {**e, "name": f"held-{e['name']}"}
                for e in scene_edits(ScenesSpec(scenes.node, tuple(seeds), scenes.conditions, scenes.common))
            ]
        others = held.get("conditions") or {}
        if not isinstance(others, Mapping) or not all(isinstance(v, Mapping) or v is None for v in others.values()):
            problems.append(
                Problem("held_out.conditions maps a name to a preset (a mapping of fields)", file=file, field="held_out.conditions")
            )
        elif others and not seeds and scenes.seeds:
            # the training seeds in another light are the training layouts again: not held out
            problems.append(
                Problem(
                    "held_out.conditions run on the held-out seeds (a condition of a training seed shares its layout, masks "
                    "and noise); give held_out.seeds too",
                    file=file,
                    field="held_out.conditions",
                )
            )
        elif others:
            other_edits = scene_edits(ScenesSpec(scenes.node, tuple(seeds), dict(others), scenes.common))
            if not seeds:
                # a condition without seeds is its frame's files: one a training condition names again (compared as
                # edits: a field named with its node or without is one field) is no held-out frame
                training = {e["name"]: e["set"] for e in scene_edits(scenes)}
                for edit in other_edits:
                    same = [t for t, fields in training.items() if fields == edit["set"]]
                    if same:
                        problems.append(
                            Problem(
                                f"held-out condition '{edit['name']}' is the training condition '{same[0]}' again (the same "
                                "fields): a held-out frame is one the tuning never saw",
                                file=file,
                                field=f"held_out.conditions.{edit['name']}",
                            )
                        )
            held_out += [{**e, "name": f"other-{e['name']}"} for e in other_edits]
    skip = data.get("skip") or []
    if not isinstance(skip, list) or not all(isinstance(n, str) for n in skip):
        problems.append(Problem(f"skip is a list of node names, got {skip!r}", file=file, field="skip"))
    checks = {"trials": (1, 100_000), "seed": (0, 2**32 - 1), "slices": (0, 50)}
    numbers = {}
    for key, (low, high) in checks.items():
        value = data.get(key, {"trials": 40, "seed": 0, "slices": 5}[key])
        if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
            problems.append(Problem(f"{key} is an integer in [{low}, {high}], got {value!r}", file=file, field=key))
            value = low
        numbers[key] = value
    if problems:
        raise GraphError(problems)
    assert isinstance(base, str) and scenes is not None
    return TuneSpec(
        str(name),
        file,
        path.parent / base,
        space,
        objective,
        cast(Literal["minimize", "maximize"], direction),
        scenes,
        held_out,
        [str(s) for s in data.get("skip") or []],
        numbers["trials"],
        numbers["seed"],
        numbers["slices"],
    )


@dataclass
class TuningResult:
    spec: TuneSpec
    best: dict[str, Any]
    best_value: float
    trials: int
    pruned: int  # trials with nothing to score (their objective null), not counted in ``trials``
    base_value: dict[str, float]  # "train", "held_out" (all held-out scenes), "held_out_seeds", "other_conditions"
    tuned_value: dict[str, float]
    importances: dict[str, float]
    slices: dict[str, list[tuple[Any, float]]]
    stage_runs: int
    stage_runs_cached: int
    study: str
    graph_file: Path | None = None
    run_id: str | None = None  # its record in the cache's runs

    def as_json(self) -> dict[str, Any]:
        return {
            "name": self.spec.name,
            "direction": self.spec.direction,
            "objective": self.spec.objective,
            "trials": self.trials,
            "pruned": self.pruned,
            "best": self.best,
            "best_value": self.best_value,
            "train": {"base": self.base_value.get("train"), "tuned": self.tuned_value.get("train")},
            **{
                part: {"base": self.base_value.get(part), "tuned": self.tuned_value.get(part)}
                for part in ("held_out", "held_out_seeds", "other_conditions")
            },
            "importances": self.importances,
            "slices": {k: [{"value": v, "objective": o} for v, o in points] for k, points in self.slices.items()},
            "stage_runs": self.stage_runs,
            "stage_runs_cached": self.stage_runs_cached,
            "study": self.study,
            "graph_file": None if self.graph_file is None else str(self.graph_file),
        }

    def markdown(self) -> str:

        objective = " + ".join(f"{w:g}·{m}" if w != 1 else m for m, w in self.spec.objective.items())
        lines = [
            f"# Tuning {self.spec.name}: {self.spec.direction} {objective}",
            "",
            f"{self.trials} trials"
            + (f" ({self.pruned} more pruned: nothing to score)" if self.pruned else "")
            + f"; the cache served {self.stage_runs_cached} of {self.stage_runs} stage runs "
            f"({_share(self.stage_runs_cached, self.stage_runs)})."
            + (f" Best configuration: `{self.graph_file.name}`." if self.graph_file else ""),
            "",
        ]
        parts = [p for p in ("train", "held_out_seeds", "other_conditions", "held_out") if p in self.base_value]
        rows = [{"scenes": part.replace("_", " "), "base": self.base_value[part], "tuned": self.tuned_value[part]} for part in parts]
        lines += [render(rows, ["scenes", "base", "tuned"])[1], ""]
        lines += [render([{"parameter": k, "best": v} for k, v in self.best.items()], ["parameter", "best"])[1], ""]
        if self.importances:
            lines += [render([{"parameter": k, "importance": v} for k, v in self.importances.items()], ["parameter", "importance"])[1], ""]
        for name, points in self.slices.items():
            lines += [
                f"Slice through the optimum along {name}: " + ", ".join(f"{format_cell(v)} → {format_cell(o)}" for v, o in points),
                "",
            ]
        return "\n".join(lines)

    def write(self, out: Path) -> None:

        try:
            out.mkdir(parents=True, exist_ok=True)
            write_text(out / "tuning.json", json.dumps(self.as_json(), indent=1, allow_nan=True, default=str))
            write_text(out / "tuning.md", self.markdown())
        except OSError as exc:
            raise OutputError(f"cannot write the tuning results: {exc.strerror or exc}", path=str(out)) from None


def _share(part: int, whole: int) -> str:
    return f"{100 * part / whole:.0f} %" if whole else "-"


class EmptyObjective(DagpipeError):
    """A run whose objective metric is null: its stages kept nothing to score, a normal result."""


def _objective(metrics: Mapping[str, Any] | None, weights: Mapping[str, float], variant: str) -> float:
    total = 0.0
    for name, weight in weights.items():
        value = (metrics or {}).get(name)
        if value is None and name in (metrics or {}):
            raise EmptyObjective(f"variant '{variant}': the objective's metric '{name}' is null (the run kept nothing to score)")
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            known = list(numeric(metrics))
            raise DagpipeError(
                f"variant '{variant}': the objective's metric '{name}' is not a number in its metrics{did_you_mean(name, known)}"
            )
        if not math.isfinite(float(value)):
            raise DagpipeError(f"variant '{variant}': the objective's metric '{name}' is {value}: a trial's objective must be a number")
        total += weight * float(value)
    return total


class _Evaluator:
    """Runs a parameter set over scenes through one cache; counts the stage runs the cache saved."""

    def __init__(self, spec: TuneSpec, cache: Any, registry: Mapping[str, Any], pool: Any) -> None:

        self.spec, self.cache, self.registry, self.pool = spec, cache, registry, pool
        self.base = load_raw(spec.base, registry)
        self.runs = self.cached = 0
        self.keys: list[list[tuple[str, str | None]]] = []  # the last call's nodes' keys, one list per scene

    def __call__(self, params: Mapping[str, Any], scenes: list[dict[str, Any]]) -> float:
        """The objective over ``scenes``: the frames of one scheduler run, side by side on a pool or cluster."""
        frames, targets = [], {}
        for scene in scenes:
            raw = self.base.copy()
            where = f"{self.spec.file}: trial"
            apply_params(raw, self.spec, params, self.registry, where)
            apply_edits(raw, {k: v for k, v in scene.items() if k != "name"}, self.registry, where, Path(self.spec.file).parent)
            raw.name = f"{self.spec.name}.{scene['name']}"
            graph = build_graph(raw, self.registry).without(self.spec.skip)
            frames.append(Frame(raw.name, graph))
            targets[raw.name] = [graph.metrics] if graph.metrics else None
        done = run_frames(frames, self.cache, targets=targets, pool=self.pool, record=False)
        values, self.keys = [], []
        for outcome in done.frames:
            if outcome.result is None:
                raise outcome.failure()
            self.keys.append(sorted(outcome.result.keys.items()))
            self.runs += len(outcome.result.status)
            self.cached += sum(1 for s in outcome.result.status.values() if s == "cached")
            values.append(_objective(outcome.result.metrics, self.spec.objective, outcome.name))
        return sum(values) / len(values)


def apply_params(raw: Any, spec: TuneSpec, params: Mapping[str, Any], registry: Mapping[str, Any], where: str) -> None:
    """Edit ``raw`` to a parameter set: stage choices first (a new stage's config starts afresh, so the
    node's fields come after it), a choice of the node's own stage left as it is (as the best graph
    file, which ``extends`` the base, reads it), then drops and fields."""
    ordered = sorted(spec.space, key=lambda d: 0 if d.name.endswith(".stage") else 1)
    for dimension in ordered:
        if dimension.name not in params:
            continue
        node = dimension.name.split(".", 1)[0]
        if dimension.name.endswith(".stage") and node in raw.nodes and raw.nodes[node].stage == params[dimension.name]:
            continue
        apply_edits(raw, dimension.edit(params[dimension.name]), registry, where, Path(spec.file).parent)


@contextmanager
def _each_warning_once() -> Iterator[None]:
    """Log each distinct dagpipe warning once while trials run."""
    seen: set[str] = set()

    def first(record: logging.LogRecord) -> bool:
        if getattr(record, "each_trial", False):  # about one trial: never the same as another's
            return True
        message = record.getMessage().split(": ", 1)[-1]  # the same warning of another scene's graph too
        if message in seen:
            return False
        seen.add(message)
        return True

    logger = logging.getLogger("dagpipe")
    logger.addFilter(first)
    try:
        yield
    finally:
        logger.removeFilter(first)


def _suggest(trial: Any, dimension: Dimension) -> Any:
    if dimension.kind == "drop":
        return trial.suggest_categorical(dimension.name, [False, True])
    if dimension.kind == "choice":
        return trial.suggest_categorical(dimension.name, list(dimension.choices))
    assert dimension.low is not None and dimension.high is not None
    if dimension.kind == "int":
        return trial.suggest_int(dimension.name, int(dimension.low), int(dimension.high), step=int(dimension.step or 1), log=dimension.log)
    return trial.suggest_float(dimension.name, dimension.low, dimension.high, step=dimension.step, log=dimension.log)


def _slice_points(dimension: Dimension, best: Any, count: int) -> list[Any]:
    """Points along one parameter through its best value: the choices, or ``count`` points over the range."""
    if dimension.kind in ("drop", "choice"):
        return list(dimension.choices)
    assert dimension.low is not None and dimension.high is not None
    if dimension.log:
        points = [
            math.exp(math.log(dimension.low) + (math.log(dimension.high) - math.log(dimension.low)) * i / (count - 1)) for i in range(count)
        ]
    else:
        points = [dimension.low + (dimension.high - dimension.low) * i / (count - 1) for i in range(count)]
    if dimension.step:  # on the grid the sampler draws from
        points = [dimension.low + round((p - dimension.low) / dimension.step) * dimension.step for p in points]
        points = [p for p in points if p <= dimension.high + 1e-12]
    if dimension.kind == "int":
        points = [int(round(p)) for p in points]
    return sorted({*points, best})


def _unusable(database: Path, why: str) -> str:
    return (
        f"the tuning study {database} cannot be used ({why}): move it aside (or delete it) to start the study "
        "anew; its trials are lost, the stage results in the cache are not"
    )


_SQLITE_HEADER = b"SQLite format 3\x00"


def _study_files(root: Path, name: str) -> tuple[Path, Path]:
    """The study's folder and database, checked as the cache checks its own files: no links, regular files.

    A link at either would send the study's writes outside the cache, a FIFO would hang the run; a file
    that is not SQLite's (corrupt, truncated, something else) is said with its path before Optuna opens it.
    """
    folder = root / "tune"
    try:
        info = folder.lstat()
    except FileNotFoundError:
        folder.mkdir(parents=True, exist_ok=True)
        info = folder.lstat()
    if not stat.S_ISDIR(info.st_mode):
        kind = "a symbolic link" if stat.S_ISLNK(info.st_mode) else "not a folder"
        raise DagpipeError(f"{folder} is {kind}: the cache keeps its tuning studies in a folder of its own there; move it aside")
    database = folder / f"{name}.db"
    try:
        info = database.lstat()
    except FileNotFoundError:
        return folder, database
    if stat.S_ISLNK(info.st_mode):
        raise DagpipeError(_unusable(database, "it is a symbolic link, and the study is written only into the cache"))
    if not stat.S_ISREG(info.st_mode):
        raise DagpipeError(_unusable(database, "it is not a regular file"))
    if info.st_size:
        with open(database, "rb") as stream:
            if stream.read(len(_SQLITE_HEADER)) != _SQLITE_HEADER:
                raise DagpipeError(_unusable(database, "it is not an SQLite database: corrupt, truncated or another file"))
    return folder, database


@contextmanager
def _lock_file(path: Path) -> Iterator[Any]:
    """The study's lock file, opened without following a link or blocking on a FIFO, and only if regular."""
    try:
        fd = open_regular(path, os.O_RDWR | os.O_CREAT)
    except ValueError as exc:
        raise DagpipeError(f"{exc}: the study's lock is a file of the cache's own; move it aside") from None
    except OSError as exc:
        raise DagpipeError(f"cannot open the study's lock {path}: {exc.strerror or exc}") from None
    with os.fdopen(fd, "r+b") as stream:
        yield stream


def tune(
    spec: TuneSpec,
    cache: Any,
    out: Path,
    *,
    trials: int | None = None,
    hooks: Hook | Iterable[Hook] | None = None,
    executor: ExecutorName = "local",
    workers: int | None = None,
    scheduler: str | None = None,
    tls: TLSFiles | None = None,
) -> TuningResult:
    """Run (or resume) the spec's study, evaluate base and best on the training and held-out scenes.

    A trial's scenes run as the frames of one scheduler run, side by side on ``executor``
    ``processes`` or ``dask`` (one pool or cluster for the whole study)."""
    cache = open_cache(cache)
    if cache.root is None:
        raise DagpipeError("dagpipe tune keeps its study in the cache folder: give a cache directory, not a memory cache")
    pool = open_executor(cache, executor, workers=workers, scheduler=scheduler, tls=tls)
    started, clock = time.time(), time.perf_counter()
    run_id = new_run_id(started)
    watch = Hooks.of(hooks)
    watch.run_started(RunStart(run_id, "tuning", spec.name, trials or spec.trials, 0))  # its frames: the trials to run

    def record(error: str | None = None, result: TuningResult | None = None) -> dict[str, Any]:
        seconds = time.perf_counter() - clock
        body: dict[str, Any] = {"out_dir": str(out), "executor": executor}
        if result is not None:
            body["tuning"] = result.as_json()
        return run_record(run_id, "tuning", spec.name, started, seconds, files=[spec.file], error=error, **body)

    try:
        # a trial's failure, Optuna's, Ctrl-C: recorded, and the hooks hear the end
        with recording(cache, record, watch) as run_log:
            result = _tune(spec, cache, out, trials=trials, hooks=watch, pool=pool)
    finally:
        pool.close()
    result.run_id = keep_record(cache, lambda: record(result=result), run_log, watch)
    return result


def _tune(spec: TuneSpec, cache: Any, out: Path, *, trials: int | None, hooks: Hook, pool: Any) -> TuningResult:
    try:
        import optuna  # lazy, for start-up: optuna
    except ImportError as exc:
        raise DagpipeError(f"dagpipe tune needs Optuna: pip install 'dagpipe[tune]' ({exc})") from None

    stages = registry()
    evaluate = _Evaluator(spec, cache, stages, pool)
    train = scene_edits(spec.scenes)
    check_space(spec, stages)
    # the base's objective first: a metric the runs do not give fails here, before the study records a trial
    base_value = {"train": evaluate({}, train)}
    folder, database = _study_files(cache.root, spec.name)
    storage = f"sqlite:///{database}"
    # the base's keys too (each scene's nodes: configs, files' contents, stages' code): a study of an
    # edited base graph, of frames whose files changed or of changed code is another study, never resumed
    base_content = hashlib.sha256(json.dumps(evaluate.keys).encode()).hexdigest()[:8]
    name = f"{spec.name}-{spec.digest}-{base_content}"
    optuna.logging.set_verbosity(optuna.logging.ERROR)  # a failed trial is dagpipe's error to report, not Optuna's traceback
    import fcntl  # lazy: POSIX only, so the module imports everywhere

    # two processes starting at once would both create the database's tables: one at a time, under a lock;
    # after that SQLite's own locking serialises their writes (waiting up to a minute for each other)
    with _lock_file(folder / f"{spec.name}.lock") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            rdb = optuna.storages.RDBStorage(storage, engine_kwargs={"connect_args": {"timeout": 60}})
            study = optuna.create_study(
                study_name=name,
                storage=rdb,
                load_if_exists=True,
                direction=spec.direction,
                sampler=optuna.samplers.TPESampler(seed=spec.seed),
            )
        except Exception as exc:  # SQLAlchemy's and sqlite3's errors: a database Optuna cannot use
            if type(exc).__module__.split(".")[0] not in ("sqlalchemy", "sqlite3", "optuna"):
                raise
            raise DagpipeError(_unusable(database, f"{type(exc).__name__}: {str(exc).splitlines()[0]}")) from None
    total = trials if trials is not None else spec.trials
    finished = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    remaining = max(0, total - len(finished))
    # another process tuning the same study counts too: every process stops once the study has its trials
    enough = optuna.study.MaxTrialsCallback(total, states=(optuna.trial.TrialState.COMPLETE,))

    def objective(trial: Any) -> float:
        params = {d.name: _suggest(trial, d) for d in spec.space}
        try:
            value = evaluate(params, train)
        except EmptyObjective as exc:
            # an empty result is a result: this trial has nothing to score, the study goes on
            logging.getLogger("dagpipe").warning("trial %d is pruned: %s", trial.number, exc, extra={"each_trial": True})
            raise optuna.TrialPruned(str(exc)) from None
        # no deep copy of every trial at every trial: that made a long study quadratic
        complete = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
        done = [t.value for t in complete if t.value is not None]
        best_so_far = min([*done, value]) if spec.direction == "minimize" else max([*done, value])
        hooks.trial_finished(TrialEvent(trial.number, value, best_so_far))
        return value

    if remaining:
        with _each_warning_once():  # a cached stage repeats its warnings in every trial that reads it
            study.optimize(objective, n_trials=remaining, catch=(), callbacks=[enough])
    complete = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    pruned = sum(1 for t in study.trials if t.state == optuna.trial.TrialState.PRUNED)
    if not complete:
        why = (
            f"all {pruned} were pruned, their objective null (nothing kept to score)"
            if pruned
            else "every trial failed (see the errors above)"
        )
        raise DagpipeError(f"the study {name} has no completed trial: {why}")
    best = dict(study.best_params)
    tuned_value = {"train": evaluate(best, train)}
    groups = {
        "held_out_seeds": [e for e in spec.held_out if e["name"].startswith("held-")],
        "other_conditions": [e for e in spec.held_out if e["name"].startswith("other-")],
    }

    def scored(params: Mapping[str, Any], scenes: list[dict[str, Any]]) -> float:
        """The objective after the study, NaN (said) where a run kept nothing to score: a result, not a failure."""
        try:
            return evaluate(params, scenes)
        except EmptyObjective as exc:
            logging.getLogger("dagpipe").warning("%s: recorded as NaN", exc)
            return math.nan

    for part, scenes in groups.items():
        if scenes:
            base_value[part], tuned_value[part] = scored({}, scenes), scored(best, scenes)
    if spec.held_out:  # every held-out scene together: the mean of the two groups weighted by their scenes
        base_value["held_out"] = scored({}, spec.held_out)
        tuned_value["held_out"] = scored(best, spec.held_out)
    importances: dict[str, float] = {}
    if len(spec.space) > 1 and len(complete) >= 4:
        importances = {k: float(v) for k, v in optuna.importance.get_param_importances(study).items()}
    slices: dict[str, list[tuple[Any, float]]] = {}
    if spec.slices:
        for dimension in spec.space:
            points = _slice_points(dimension, best[dimension.name], max(spec.slices, 2))
            slices[dimension.name] = [(p, scored({**best, dimension.name: p}, train)) for p in points]
    result = TuningResult(
        spec,
        best,
        float(study.best_value),
        len(complete),
        pruned,
        base_value,
        tuned_value,
        importances,
        slices,
        evaluate.runs,
        evaluate.cached,
        f"{storage} (study {name})",
    )
    result.graph_file = write_best_graph(spec, best, out)
    result.write(out)
    return result


def is_tune_spec(path: str | os.PathLike[str]) -> bool:
    """Whether the file is a tuning spec (it has a ``space`` and an ``objective``)."""
    data = read_yaml(Path(path))
    return {"space", "objective"} <= data.keys()


def check_space(spec: TuneSpec, stages: Mapping[str, Any]) -> None:
    """Build the base with each end of every dimension, on the first training scene and on every held-out
    one: a typo or a value a stage refuses is an error before any trial runs. A dimension of a node that
    measures the results (:attr:`Stage.measures`) is refused: each trial would be judged by another ruler."""
    base = build_graph(load_raw(spec.base, stages), stages)
    problems = []
    for dimension in spec.space:
        node_id = dimension.name.split(".", 1)[0]
        node = base.nodes.get(node_id)
        if node is not None and node.stage.measures:
            problems.append(
                Problem(
                    f"node '{node_id}' (stage '{node.stage.name}') measures the results the objective is made of: a trial "
                    "that changed it would change how the trials are judged, not what they measure; tune the "
                    "nodes that make the results",
                    file=spec.file,
                    field=f"space.{dimension.name}",
                )
            )
    if problems:
        raise GraphError(problems)
    _warn_of_moving_references(spec, base)
    scenes = scene_edits(spec.scenes)[:1] + spec.held_out
    for dimension in spec.space:
        ends: list[Any] = list(dimension.choices) if dimension.kind in ("drop", "choice") else [dimension.low, dimension.high]
        for value in ends:
            _check(spec, stages, {dimension.name: int(value) if dimension.kind == "int" else value}, scenes[0])
    for scene in scenes[1:]:
        _check(spec, stages, {}, scene)


def _warn_of_moving_references(spec: TuneSpec, base: Graph) -> None:
    """Say which dimensions change what a measuring node measures against (its pinned inputs, made downstream
    of the tuned node): each trial is then judged against another reference."""
    for node_id, node in base.nodes.items():
        if not node.stage.measures:
            continue
        for port, ref in node.inputs.items():
            if not node.stage.inputs[port].pinned:
                continue
            upstream = base.ancestors(ref.node) | {ref.node}
            moved = [d.name for d in spec.space if d.name.split(".", 1)[0] in upstream]
            if moved:
                logging.getLogger("dagpipe").warning(
                    "%s: %s change what '%s' measures against (its input '%s', from '%s'): each trial is judged against "
                    "another reference, so the objective's differences are not all the tuned result's",
                    spec.file,
                    ", ".join(moved),
                    node_id,
                    port,
                    ref.node,
                )


def _check(spec: TuneSpec, stages: Mapping[str, Any], params: Mapping[str, Any], scene: Mapping[str, Any]) -> None:

    raw = load_raw(spec.base, stages)
    apply_params(raw, spec, params, stages, f"{spec.file}: space")
    apply_edits(raw, {k: v for k, v in scene.items() if k != "name"}, stages, f"{spec.file}: scenes", Path(spec.file).parent)
    build_graph(raw, stages)


def write_best_graph(spec: TuneSpec, best: Mapping[str, Any], out: Path) -> Path:
    """``<name>_best.yaml`` in ``out``: the base extended by the best parameters (``dagpipe run`` takes it)."""
    nodes: dict[str, dict[str, Any]] = {}
    dropped = []
    for dimension in spec.space:
        value = best[dimension.name]
        if dimension.kind == "drop":
            if value:
                dropped.append(dimension.name)
            continue
        node, _, name = dimension.name.partition(".")
        if name == "stage":
            nodes.setdefault(node, {})["stage"] = value
        else:
            nodes.setdefault(node, {}).setdefault("config", {})[name] = value
    document: dict[str, Any] = {
        "name": f"{spec.name}_best",
        "description": f"{spec.base.name} with the parameters dagpipe tune found for {spec.file}",
        "extends": os.path.relpath(spec.base.resolve(), out.resolve()),
    }
    if dropped:
        document["drop"] = dropped
    if nodes:
        document["nodes"] = nodes
    path = out / f"{spec.name}_best.yaml"
    try:
        out.mkdir(parents=True, exist_ok=True)
        write_text(path, yaml.safe_dump(document, sort_keys=False))
    except OSError as exc:
        raise OutputError(f"cannot write the best graph: {exc.strerror or exc}", path=str(path)) from None
    return path
