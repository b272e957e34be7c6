"""Small stages for testing the framework itself (no stereo, no heavy libraries)."""

from __future__ import annotations

import logging
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field

from dagpipe import Config, Data, Figures, FileRef, Scaled, stage


@dataclass(frozen=True, eq=False)
class Numbers(Data):
    values: np.ndarray
    array_field = "values"


@dataclass(frozen=True, eq=False)
class Crops(Data):
    """Many small arrays, as per-branch outputs are."""

    masks: tuple[np.ndarray, ...]
    depths: tuple[np.ndarray, ...]


@dataclass(frozen=True, eq=False)
class Summary(Data):
    values: dict[str, Any]

    def summary(self) -> dict[str, Any]:
        return self.values


class MakeConfig(Config):
    n: int = Field(8, ge=1, le=10_000_000)
    seed: int = 0
    sizes: list[int] | None = Field(None, description="a dataset: one frame per size")

    def dataset_frames(self):
        if self.sizes is None:
            return None
        return [(f"n{n}", {"sizes": None, "n": n}) for n in self.sizes]


@stage("toy_make", outputs={"numbers": Numbers})
def toy_make(config: MakeConfig) -> Numbers:
    """Seeded random numbers."""
    rng = np.random.default_rng(config.seed)
    return Numbers(rng.standard_normal(config.n).astype(np.float32))


class ScaleConfig(Config):
    factor: float = Field(2.0, gt=0)
    delay_s: float = Field(0.0, ge=0, description="sleep before returning (for kill tests)")


@stage("toy_scale", outputs={"numbers": Numbers})
def toy_scale(config: ScaleConfig, numbers: Numbers) -> Numbers:
    """Multiply by a factor."""
    if config.delay_s:
        time.sleep(config.delay_s)
    return Numbers(numbers.values * np.float32(config.factor))


class ClipConfig(Config):
    limit: float = Field(100.0, gt=0)


@stage("toy_clip", outputs={"numbers": Numbers})
def toy_clip(config: ClipConfig, numbers: Numbers) -> Numbers:
    """Clip to +-limit: a large limit leaves the input bit-identical."""
    return Numbers(np.clip(numbers.values, -config.limit, config.limit))


class EmptyConfig(Config):
    pass


@stage("toy_add", outputs={"numbers": Numbers})
def toy_add(config: EmptyConfig, a: Numbers, b: Numbers | None = None) -> Numbers:
    """a + b (b optional)."""
    return Numbers(a.values + (0 if b is None else b.values))


@stage("toy_compare", outputs={"numbers": Numbers}, pinned=("baseline",))
def toy_compare(config: EmptyConfig, numbers: Numbers, baseline: Numbers) -> Numbers:
    """numbers - baseline, the baseline pinned (an insert after its producer leaves it wired there)."""
    return Numbers(numbers.values - baseline.values)


@stage("toy_summary", outputs={"summary": Summary})
def toy_summary(config: EmptyConfig, numbers: Numbers) -> Summary:
    """Count, sum and mean."""
    v = numbers.values.astype(np.float64)
    return Summary({"count": int(v.size), "sum": float(v.sum()), "mean": float(v.mean())})


class BigConfig(Config):
    rows: int = Field(1080, ge=1)
    cols: int = Field(1920, ge=1)


@stage("toy_big", outputs={"image": Numbers})
def toy_big(config: BigConfig) -> Numbers:
    """A smooth float32 image (benchmark payload)."""
    y, x = np.mgrid[0 : config.rows, 0 : config.cols].astype(np.float32)
    return Numbers(np.sin(x / 50.0) * np.cos(y / 40.0) * 1000.0 + 1500.0)


class FailConfig(Config):
    message: str = "boom"
    only_size: int | None = Field(None, description="raise only for inputs of this many numbers")


@stage("toy_fail", outputs={"numbers": Numbers})
def toy_fail(config: FailConfig, numbers: Numbers) -> Numbers:
    """Raises (always, or for one input size); otherwise passes the numbers on."""
    if config.only_size is None or numbers.values.size == config.only_size:
        raise RuntimeError(config.message)
    return numbers


class DieConfig(Config):
    marker: str = Field(description="a file; the stage exits the process abruptly if it does not exist yet")


@stage("toy_die_once", outputs={"numbers": Numbers})
def toy_die_once(config: DieConfig, numbers: Numbers) -> Numbers:
    """Kill the process on its first attempt (the marker file records attempts)."""
    if not os.path.exists(config.marker):
        open(config.marker, "w").close()
        os._exit(17)
    return Numbers(numbers.values + 1)


class PlotConfig(Config):
    bins: int = Field(10, ge=1)


@stage("toy_plot", outputs={"figures": Figures})
def toy_plot(config: PlotConfig, numbers: Numbers) -> Figures:
    """A histogram of the numbers, and per-chunk box statistics beside it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(3, 2))
    axes.hist(numbers.values, bins=config.bins)
    return Figures.from_matplotlib({"hist": figure}, dpi=50)


@stage("toy_boxes", outputs={"summary": Summary})
def toy_boxes(config: EmptyConfig, numbers: Numbers) -> Summary:
    """Mean, and quartile statistics of each half of the numbers as records ("parts")."""
    items = []
    for i, half in enumerate(np.array_split(numbers.values.astype(np.float64), 2)):
        q1, med, q3 = np.percentile(half, [25, 50, 75])
        items.append({"id": i, "box": {"q1": q1, "med": med, "q3": q3, "whislo": half.min(), "whishi": half.max(), "outliers": 0}})
    return Summary({"mean": float(numbers.values.mean()), "parts": items})


class DieIfConfig(Config):
    only_size: int = Field(description="exit the process abruptly for inputs of this many numbers, every time")


@stage("toy_die_if", outputs={"numbers": Numbers})
def toy_die_if(config: DieIfConfig, numbers: Numbers) -> Numbers:
    """Kill the process for one input size (a stage that always crashes its worker on one frame)."""
    if numbers.values.size == config.only_size:
        os._exit(19)
    return numbers


class RangeConfig(Config):
    start: float = 0.0
    stop: float = Field(8.0, description="numbers start, start + 1, ... below stop")


@stage("toy_range", outputs={"numbers": Numbers})
def toy_range(config: RangeConfig) -> Numbers:
    """Numbers start, start + 1, ... (another source of the same outputs as toy_make)."""
    return Numbers(np.arange(config.start, config.stop, dtype=np.float32))


class WarnConfig(Config):
    message: str = "look out"
    via: Literal["logging", "warnings", "thread"] = "logging"


@stage("toy_warn", outputs={"numbers": Numbers})
def toy_warn(config: WarnConfig, numbers: Numbers) -> Numbers:
    """Passes the numbers on and warns, as a stage does of a suspicious input (``via: warnings``: as a
    library does, with ``warnings.warn``; ``thread``: both, from a thread the stage starts, as a library's
    worker threads do)."""
    if config.via == "thread":
        import threading

        def work() -> None:
            warnings.warn(f"{config.message} in a thread", RuntimeWarning, stacklevel=1)
            logging.getLogger(__name__).warning("%s logged in a thread", config.message)

        worker = threading.Thread(target=work)
        worker.start()
        worker.join()
    elif config.via == "warnings":
        warnings.warn(f"{config.message} ({numbers.values.size} numbers)", UserWarning, stacklevel=1)
    else:
        logging.getLogger(__name__).warning("%s (%d numbers)", config.message, numbers.values.size)
    return numbers


class BowlConfig(Config):
    x: float = 0.0
    y: float = 0.0
    width: int = Field(1, ge=1, le=9)
    gain: float = Field(0.0, description="the minimum in x moves by gain x the numbers' mean (a scene-dependent optimum)")
    empty_above: float | None = Field(None, description="x above this: no loss (null), as a run that keeps no branch has none")


@stage("toy_bowl", outputs={"summary": Summary})
def toy_bowl(config: BowlConfig, numbers: Numbers) -> Summary:
    """A loss with a known minimum: (x - 1.5 - gain m)^2 + (y + 0.5)^2 + (width - 3)^2 / 10, m the numbers' mean."""
    mean = float(numbers.values.mean())
    loss = (config.x - 1.5 - config.gain * mean) ** 2 + (config.y + 0.5) ** 2 + (config.width - 3) ** 2 / 10
    if config.empty_above is not None and config.x > config.empty_above:
        return Summary({"loss": None, "mean": mean})
    return Summary({"loss": loss, "mean": mean})


class RunningSumConfig(Config):
    decay: float = Field(1.0, ge=0, le=1, description="the previous sum's weight")


@stage("toy_running_sum", outputs={"numbers": Numbers})
def toy_running_sum(config: RunningSumConfig, numbers: Numbers, previous: Numbers | None = None) -> Numbers:
    """A state carried from frame to frame: ``[decay * previous + sum(numbers), frames seen]``."""
    total, seen = (float(previous.values[0]), float(previous.values[1])) if previous is not None else (0.0, 0.0)
    return Numbers(np.array([config.decay * total + float(numbers.values.sum()), seen + 1], dtype=np.float64))


class CheckConfig(Config):
    refuse: float = Field(description="an input whose last number equals this is refused as bad input")


@stage("toy_check", outputs={"numbers": Numbers})
def toy_check(config: CheckConfig, numbers: Numbers) -> Numbers:
    """Passes the numbers on, or refuses them as bad input (an InputError, as a stage does for a bad file)."""
    from dagpipe.errors import InputError

    if float(numbers.values[-1]) == config.refuse:
        raise InputError("refused", field="refuse")
    return numbers


class FolderConfig(Config):
    folder: Annotated[str | None, FileRef()] = Field(None, description="a dataset: one frame per NAME.txt in the folder, in name order")
    path: Annotated[str | None, FileRef(per_frame=True)] = Field(None, description="the frame's file: numbers, whitespace-separated")

    def dataset_frames(self):
        if self.folder is None:
            return None
        return [(p.stem, {"folder": None, "path": str(p)}) for p in sorted(Path(self.folder).glob("*.txt"))]

    def dataset_follow(self, directory: str):
        return {"folder": directory}


@stage("toy_folder", outputs={"numbers": Numbers})
def toy_folder(config: FolderConfig) -> Numbers:
    """The numbers of a frame's file (bad input: a file that holds anything else)."""
    from dagpipe.errors import InputError

    try:
        values = [float(v) for v in Path(config.path or "").read_text().split()]
    except (OSError, ValueError) as exc:
        raise InputError(f"not numbers: {exc}", field="path", file=config.path) from None
    return Numbers(np.array(values, dtype=np.float64))


# Units: a source that knows its frame's width against a reference, and a stage with fields in its pixels.


class GridConfig(Config):
    width: int = Field(64, ge=1, le=10_000)
    width_file: Annotated[str | None, FileRef()] = Field(None, description="the width, read from this file")
    reference_width: int | None = Field(64, ge=1)
    widths: list[int] | None = Field(None, description="a dataset: one frame per width")
    unknown: bool = Field(False, description="the width cannot be told before the stage runs")

    @property
    def frame_width(self) -> int:
        return int(Path(self.width_file).read_text()) if self.width_file else self.width

    def unit_scales(self):
        if self.reference_width is None:
            return {"px": 1.0}
        return None if self.unknown or self.widths is not None else {"px": self.frame_width / self.reference_width}

    def dataset_frames(self):
        if self.widths is None:
            return None
        return [(f"w{w}", {"widths": None, "width": w}) for w in self.widths]


@stage("toy_grid", outputs={"numbers": Numbers})
def toy_grid(config: GridConfig) -> Numbers:
    """A row of ``width`` numbers (or the width its file gives)."""
    return Numbers(np.arange(config.frame_width, dtype=np.float64))


class WindowsConfig(Config):
    window: Annotated[int, Scaled("px", rounding="odd", minimum=3)] = Field(7, ge=1, le=101)
    radius: Annotated[int, Scaled("px", rounding="int", minimum=1)] = Field(4, ge=0, le=50)
    area: Annotated[int, Scaled("px", power=2, rounding="int", minimum=1)] = Field(100, ge=2)
    bandwidth: Annotated[float, Scaled("px")] = 7.0
    radii: Annotated[list[int] | None, Scaled("px", rounding="int", minimum=1)] = None
    plain: int = 5


@stage("toy_windows", outputs={"summary": Summary})
def toy_windows(config: WindowsConfig, numbers: Numbers) -> Summary:
    """What the stage sees of its pixel fields."""
    return Summary({**config.model_dump(), "n": int(numbers.values.size)})
