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

from stages.types import TrackFusion

__all__ = ["fused_fields", "flight_summary", "QUANTITIES"]

QUANTITIES = ("distance", "axis_distance", "diameter")
"""What fusion filters and the summary judges: ``<q>_mm`` raw, ``fused_<q>_mm``, the truth ``gt_<t>_mm``, and
the errors ``gt_<t>_error_mm`` (raw, from ``metrics``) and ``gt_fused_<q>_error_mm``, ``t`` the truth of
:data:`TRUTH`."""

TRUTH = {"distance": "support_distance", "axis_distance": "axis_distance", "diameter": "diameter"}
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
    # the target's record: the largest of those showing the true target
    distance = f"gt_{TRUTH['distance']}_mm"
    shown = [r for r in records if target_truth is not None and r.get("truth_id") == target_truth and r.get(distance) is not None]
    if shown:
        record = _largest(shown)
        frame.update(
            target_branch=record["id"],
            target_branch_track=record["track"],
            target_gt_distance_mm=record[distance],
            **{f"target_{kind}_{q}_error_mm": record.get(f"gt_{TRUTH[q]}_error_mm" if kind == "raw" else f"gt_fused_{q}_error_mm")
               for q in QUANTITIES for kind in ("raw", "fused")},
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
    from scipy.optimize import linear_sum_assignment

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
    for q in QUANTITIES:
        raw, fused = record.get(f"gt_{TRUTH[q]}_error_mm"), record.get(f"gt_fused_{q}_error_mm")
        if raw is not None and fused is not None:
            table[f"raw_{q}"].append(float(raw))
            table[f"fused_{q}"].append(float(fused))


def flight_summary(frames: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """Identity switches and consistency per true branch, and raw vs fused errors, over a flight's frame metrics.

    ``frames`` are the frames' metrics (``metrics.json``) in time order.
    Each true branch counts once per frame, by the record holding most of
    its pixels (a branch split into two masks is not two identities). The
    errors of a quantity run over every such (frame, branch) with both a
    raw and a fused value (so that both are judged on the same pairs); the
    target's over the record ``metrics`` chose for the truth's target
    branch. ``target_choice`` is the share of the frames that see the true
    target whose target track (the one the time to contact is of) is the
    true target's (an untracked target counts as a miss).
    """
    history: dict[Any, list[int]] = {}
    errors: dict[str, list[float]] = {f"{kind}_{q}": [] for q in QUANTITIES for kind in ("raw", "fused")}
    target: dict[str, list[float]] = {k: [] for k in errors}
    target_tracks: list[int] = []
    chosen = agreed = 0
    n_frames = 0
    for metrics in frames:
        n_frames += 1
        target_branch = metrics.get("target_branch")
        shown: dict[Any, list[Mapping[str, Any]]] = {}
        for record in metrics.get("branches", []):
            if record.get("truth_id") is not None and record.get("track") is not None:
                shown.setdefault(record["truth_id"], []).append(record)
        for truth_id, records in shown.items():
            record = _largest(records)
            history.setdefault(truth_id, []).append(int(record["track"]))
            _errors(errors, record)
        # the target: the record metrics chose for it (the true target's largest), tracked or not
        chosen_record = next((r for r in metrics.get("branches", []) if target_branch is not None and r.get("id") == target_branch), None)
        if chosen_record is not None:
            _errors(target, chosen_record)
            chosen += 1
            agreed += metrics.get("target_track") is not None and metrics.get("target_track") == metrics.get("target_branch_track")
        if metrics.get("target_branch_track") is not None:
            target_tracks.append(int(metrics["target_branch_track"]))
    summary: dict[str, Any] = {
        "frames": n_frames,
        "true_branches_tracked": len(history),
        "id_switches": sum(sum(1 for a, b in zip(tracks, tracks[1:]) if a != b) for tracks in history.values()),
        "identity_consistency": _identity_consistency(history),
        "target_id_switches": sum(1 for a, b in zip(target_tracks, target_tracks[1:]) if a != b),
        "target_frames_tracked": len(target_tracks),
        "target_choice": agreed / chosen if chosen else None,
    }
    for scope, table in (("", errors), ("target_", target)):
        for name, values in table.items():
            summary[f"{scope}{name}_error_median_mm"] = _percentile(values, 50)
            summary[f"{scope}{name}_error_p95_mm"] = _percentile(values, 95)
    return summary
