"""Tracks and fused measurements against the ground truth: per frame (in ``metrics``) and over a flight.

Per frame, each branch's record gains its ``track`` and the fused distance
and diameter with their errors against the truth; the frame gets the
target's (the truth's ``target`` branch) raw and fused errors. Over a
flight (:func:`flight_summary`, from the frames' ``metrics.json`` records),
identity is judged per true branch: an *identity switch* is a frame whose
track differs from the last track the branch had ([Ber08]_'s IDSW), and
*identity consistency* is the share of (frame, branch) matches that carry
its own track, tracks and true branches paired one to one (IDF1's pairing,
[Ris16]_).

References
----------
.. [Ber08] K. Bernardin and R. Stiefelhagen, "Evaluating Multiple Object
   Tracking Performance: The CLEAR MOT Metrics", EURASIP JIVP, 2008.
.. [Ris16] E. Ristani, F. Solera, R. Zou, R. Cucchiara and C. Tomasi,
   "Performance Measures and a Data Set for Multi-Target, Multi-Camera
   Tracking", ECCV Workshops, 2016.
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Any, Iterable, Mapping

import numpy as np

from stages.metrics._truth import line_distance
from stages.types import TrackFusion

__all__ = ["fused_fields", "flight_summary", "QUANTITIES", "JUDGED", "SMOOTHED"]

QUANTITIES = ("distance", "axis_distance", "diameter")
"""What fusion filters and the summary judges: ``<q>_mm`` raw, ``fused_<q>_mm``, the truth ``gt_<t>_mm``, and
the errors ``gt_<t>_error_mm`` (raw, from ``metrics``) and ``gt_fused_<q>_error_mm``, ``t`` the truth of
:data:`TRUTH`."""

JUDGED = (*QUANTITIES, "cut_point")
"""What the summary judges raw against fused: the quantities, and the axis line at the cut point (its distance from
the true cut point: the fitted line, ``gt_cut_point_error_mm``, against the fused one, ``gt_fused_cut_point_error_mm``)."""

SMOOTHED = ("distance", "axis_distance")
"""What the fixed-lag smoother gives (``smoothed_<q>_mm``, of the frame ``smoother_lag`` before the record's)."""

TRUTH = {"distance": "support_distance", "axis_distance": "axis_distance", "diameter": "diameter", "cut_point": "cut_point"}
"""Which truth judges each quantity: the surface distance against the true distance over the pixels it was
measured on (a refined mask keeps part of a branch; the whole silhouette's median is another distance)."""


def _error(value: float | None, truth: float | None) -> float | None:
    if value is None or truth is None or not (math.isfinite(value) and math.isfinite(truth)):
        return None
    return abs(value - truth)


def fused_fields(records: list[dict[str, Any]], fusion: TrackFusion, truth_branches: list[dict[str, Any]] | None) -> dict[str, Any]:
    """Add each branch's track and fused values (and their errors) to its metrics record; the frame's fields."""
    by_branch = {f.branch: f for f in fusion.tracks if f.branch is not None}
    target_truth = next((b["id"] for b in truth_branches or [] if b.get("target")), None)
    frame: dict[str, Any] = {
        "time_s": fusion.time_s,
        "target_track": fusion.target_track,
        "time_to_contact_s": fusion.time_to_contact_s,
        "tracks_live": len(fusion.tracks),
    }
    for record in records:
        fused = by_branch.get(record["id"])
        record["track"] = None if fused is None else fused.track
        for q in QUANTITIES:
            for suffix in ("mm", "sigma_mm"):
                record[f"fused_{q}_{suffix}"] = None if fused is None else getattr(fused, f"fused_{q}_{suffix}")
            record[f"gt_fused_{q}_error_mm"] = _error(record[f"fused_{q}_mm"], record.get(f"gt_{TRUTH[q]}_mm"))
        cut = record.get("gt_cut_point_mm")
        point = None if fused is None else fused.fused_axis_point_mm
        direction = None if fused is None else fused.fused_axis_direction
        record["gt_fused_cut_point_error_mm"] = (
            None
            if cut is None or point is None or direction is None
            else line_distance(np.asarray(cut), [point, list(np.asarray(point) + np.asarray(direction))])
        )
        # the smoother's estimates are of an earlier frame: judged there, over the flight (flight_summary)
        for q in SMOOTHED:
            record[f"smoothed_{q}_mm"] = None if fused is None else getattr(fused, f"smoothed_{q}_mm")
        record["smoother_lag"] = None if fused is None else fused.smoother_lag
    # the target's record: the largest of those showing the true target
    distance = f"gt_{TRUTH['distance']}_mm"
    shown = [r for r in records if target_truth is not None and r.get("truth_id") == target_truth and r.get(distance) is not None]
    if shown:
        record = _largest(shown)
        frame.update(
            target_branch=record["id"],
            target_branch_track=record["track"],
            target_gt_distance_mm=record[distance],
            **{
                f"target_{kind}_{q}_error_mm": record.get(f"gt_{TRUTH[q]}_error_mm" if kind == "raw" else f"gt_fused_{q}_error_mm")
                for q in JUDGED
                for kind in ("raw", "fused")
            },
        )
    return frame


def _largest(records: list[Any]) -> Any:
    """Of the records showing one true branch, the one holding most of its pixels (the first of equals)."""
    return max(records, key=lambda r: r.get("gt_pixels") or 0)


def _percentile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def _identity_consistency(history: Mapping[Any, list[int]]) -> float | None:
    """The share of (frame, true branch) matches whose track is the branch's own, tracks and true branches
    paired one to one so that the most matches agree (IDF1's pairing, [Ris16]_)."""
    from scipy.optimize import linear_sum_assignment  # lazy, for start-up: scipy

    matched = sum(len(t) for t in history.values())
    if not matched:
        return None
    truths = list(history)
    tracks = sorted({t for seen in history.values() for t in seen})
    counts = np.zeros((len(truths), len(tracks)))
    for i, truth in enumerate(truths):
        for track, n in Counter(history[truth]).items():
            counts[i, tracks.index(track)] = n
    rows, cols = linear_sum_assignment(-counts)
    return float(counts[rows, cols].sum() / matched)


def _errors(table: dict[str, list[float]], record: Mapping[str, Any]) -> None:
    """Add a record's raw and fused errors of each quantity that has both."""
    for q in JUDGED:
        raw, fused = record.get(f"gt_{TRUTH[q]}_error_mm"), record.get(f"gt_fused_{q}_error_mm")
        if raw is not None and fused is not None:
            table[f"raw_{q}"].append(float(raw))
            table[f"fused_{q}"].append(float(fused))


def flight_summary(frames: Iterable[Mapping[str, Any]], *, skip: int = 0) -> dict[str, Any]:
    """Identity switches and consistency per true branch, and raw vs fused errors, over a flight's frame metrics.

    ``frames`` are the frames' metrics (``metrics.json``) in time order.
    Each true branch counts once per frame, by the record holding most of
    its pixels (a branch split into two masks is not two identities). The
    errors of a quantity run over every such (frame, branch) with both a
    raw and a fused value (so that both are judged on the same pairs), from
    frame ``skip`` on (the filter's first frames have little history); the
    target's over the record ``metrics`` chose for the truth's target
    branch. With a fixed-lag smoother (``smoother_lag`` L in the records),
    ``smoothed_*`` errors judge each track's smoothed distance, given L
    frames later, against its frame's truth, with the raw and fused errors
    over the same (frame, track) pairs beside them (``lagged_*``).
    ``target_choice`` is the share of the frames that see the true target
    whose target track (the one the time to contact is of) is the true
    target's (an untracked target counts as a miss).
    """
    history: dict[Any, list[int]] = {}
    errors: dict[str, list[float]] = {f"{kind}_{q}": [] for q in JUDGED for kind in ("raw", "fused")}
    target: dict[str, list[float]] = {k: [] for k in errors}
    target_tracks: list[int] = []
    chosen = agreed = 0
    n_frames = 0
    judged: dict[tuple[int, int], tuple[Mapping[str, Any], bool]] = {}  # (frame, track) -> its record, and whether the target's
    smoothed: dict[tuple[int, int], Mapping[str, Any]] = {}  # (frame it is of, track) -> the record that gives it
    for metrics in frames:
        index = n_frames
        n_frames += 1
        target_branch = metrics.get("target_branch")
        shown: dict[Any, list[Mapping[str, Any]]] = {}
        for record in metrics.get("branches", []):
            if record.get("truth_id") is not None and record.get("track") is not None:
                shown.setdefault(record["truth_id"], []).append(record)
            if record.get("track") is not None and record.get("smoother_lag"):
                smoothed[(index - int(record["smoother_lag"]), int(record["track"]))] = record
        for truth_id, records in shown.items():
            record = _largest(records)
            history.setdefault(truth_id, []).append(int(record["track"]))
            if index >= skip:
                _errors(errors, record)
                judged[(index, int(record["track"]))] = (record, record.get("id") == target_branch)
        # the target: the record metrics chose for it (the true target's largest), tracked or not
        chosen_record = next((r for r in metrics.get("branches", []) if target_branch is not None and r.get("id") == target_branch), None)
        if chosen_record is not None:
            if index >= skip:
                _errors(target, chosen_record)
            chosen += 1
            agreed += metrics.get("target_track") is not None and metrics.get("target_track") == metrics.get("target_branch_track")
        if metrics.get("target_branch_track") is not None:
            target_tracks.append(int(metrics["target_branch_track"]))
    summary: dict[str, Any] = {
        "frames": n_frames,
        "skipped_frames": min(skip, n_frames),
        "true_branches_tracked": len(history),
        "id_switches": sum(sum(1 for a, b in zip(tracks, tracks[1:]) if a != b) for tracks in history.values()),
        "identity_consistency": _identity_consistency(history),
        "target_id_switches": sum(1 for a, b in zip(target_tracks, target_tracks[1:]) if a != b),
        "target_frames_tracked": len(target_tracks),
        "target_choice": agreed / chosen if chosen else None,
    }
    lagged: dict[str, list[float]] = {f"{kind}_{q}": [] for q in SMOOTHED for kind in ("lagged_raw", "lagged_fused", "smoothed")}
    lagged_target: dict[str, list[float]] = {k: [] for k in lagged}
    for key, (record, is_target) in judged.items():
        later = smoothed.get(key)
        for q in SMOOTHED if later is not None else ():
            truth, raw, fused = record.get(f"gt_{TRUTH[q]}_mm"), record.get(f"gt_{TRUTH[q]}_error_mm"), record.get(f"gt_fused_{q}_error_mm")
            value = _error(later.get(f"smoothed_{q}_mm"), truth)  # type: ignore[union-attr]  # the loop runs only with later
            if value is None or raw is None or fused is None:
                continue
            for table in (lagged, lagged_target) if is_target else (lagged,):
                table[f"smoothed_{q}"].append(value)
                table[f"lagged_raw_{q}"].append(float(raw))
                table[f"lagged_fused_{q}"].append(float(fused))
    tables = [("", errors), ("target_", target)] + ([("", lagged), ("target_", lagged_target)] if smoothed else [])
    for scope, table in tables:
        for name, values in table.items():
            summary[f"{scope}{name}_error_median_mm"] = _percentile(values, 50)
            summary[f"{scope}{name}_error_p95_mm"] = _percentile(values, 95)
    return summary
