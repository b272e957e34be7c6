"""The approach flight, branch tracking, temporal fusion, the Rerun recording and the live mode."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from dagpipe import load_graph
from dagpipe.errors import InputError
from dagpipe.execution.executors import run_frames
from dagpipe.model.dataset import expand_frames
from stages.samples._flight import ApproachPlan, flight_poses, frame_count
from stages.samples._scene import forest_layout, render_forest_scene
from stages.tracking._association import assign, footprint
from stages.tracking._evaluation import flight_summary
from stages.tracking._kalman import constant_velocity, update

ROOT = Path(__file__).resolve().parents[3]
DEMO = ROOT / "graphs" / "approach_demo.yaml"
SMALL = {"stereo.scale": 0.25, "stereo.rate_hz": 1.0, "stereo.supersample": 1}  # 3 frames: t = 0, 1, 2 s


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """The approach demo at a quarter scale, 3 frames, run once for the tests that read it."""
    tmp = tmp_path_factory.mktemp("flight")
    graph = load_graph(DEMO, SMALL)
    result = run_frames(expand_frames(graph), tmp / "cache", out_dir=tmp / "out")
    assert all(f.ok for f in result.frames), [f.error for f in result.frames]
    result.write(tmp / "out")  # dataset.json, as dagpipe run writes it
    return tmp, result


@pytest.mark.slow
def test_an_unmoved_camera_renders_the_static_scene_bit_for_bit():
    still = render_forest_scene(seed=3, scale=0.1, supersample=1)
    posed = render_forest_scene(seed=3, scale=0.1, supersample=1, pose=(np.eye(3), np.zeros(3)))
    assert np.array_equal(still.left, posed.left) and np.array_equal(still.depth_mm, posed.depth_mm, equal_nan=True)


def test_the_flight_approaches_its_target_from_start_to_end():
    plan = ApproachPlan(start_mm=3000, end_mm=800, speed_mm_s=500, rate_hz=10, jitter_mm=15, jitter_deg=1)
    target, aim, poses = flight_poses(forest_layout(0), plan)
    assert len(poses) == frame_count(plan) == 45
    distances = [float(np.linalg.norm(aim - p.centre)) for p in poses]
    assert distances[0] == pytest.approx(3000, abs=60) and distances[-1] == pytest.approx(800, abs=60)
    steps = np.diff(distances)
    assert (steps < 0).all() and np.mean(steps) == pytest.approx(-50, abs=2) and np.abs(steps + 50).max() < 45  # jitter on top
    for pose in poses:  # rotations stay rotations, the aim point stays in view
        assert np.allclose(pose.rotation.T @ pose.rotation, np.eye(3), atol=1e-9)
        ahead = (aim - pose.centre) @ pose.rotation
        assert ahead[2] > 0 and math.degrees(math.atan2(math.hypot(ahead[0], ahead[1]), ahead[2])) < 5


@pytest.mark.slow
def test_each_frame_has_its_own_truth_and_segmenter_ids(flight):
    tmp, result = flight
    ids = []
    for frame in result.frames:
        truth = frame.result.output("stereo", "truth")
        assert sum(b["target"] for b in truth.branches) == 1
        ids.append(tuple(truth.proposal_instance))
        pose = frame.result.output("stereo", "pose")
        assert pose.time_s == pytest.approx(int(frame.name[1:]))
    assert len(set(ids)) > 1  # the segmenter's order (and so its ids) changes from frame to frame


@pytest.mark.slow
def test_tracks_keep_the_target_and_carry_into_metrics(flight):
    tmp, result = flight
    frames = [json.loads((tmp / "out" / f.name / "metrics.json").read_text()) for f in result.frames]
    summary = flight_summary(frames)
    assert summary["target_id_switches"] == 0 and summary["target_frames_tracked"] == 3
    assert summary["identity_consistency"] > 0.8
    for metrics in frames:
        assert metrics["target_track"] == frames[0]["target_track"]
        tracked = [b for b in metrics["branches"] if b["track"] is not None]
        assert tracked and all(b["fused_distance_mm"] > 0 for b in tracked)
    fusion = json.loads((tmp / "out" / result.frames[-1].name / "track_fusion.json").read_text())
    assert fusion["time_to_contact_s"] > 0
    assert (tmp / "out" / result.frames[0].name / "branch_tracks.json").is_file()


def test_a_changed_filter_parameter_reruns_only_what_follows_the_filter(flight):
    tmp, _ = flight
    graph = load_graph(DEMO, {**SMALL, "track_fusion.disparity_sigma_px": 0.5})
    result = run_frames(expand_frames(graph), tmp / "cache")
    for frame in result.frames:
        ran = {k for k, v in frame.result.status.items() if v == "ran"}
        assert ran == {"track_fusion", "metrics", "recording"}


def test_the_rerun_recording_opens_with_the_flights_entities(flight):
    from rerun.chunk import RrdReader

    tmp, result = flight
    for frame in result.frames:
        path = tmp / "out" / frame.name / "recording.rrd"
        reader = RrdReader(path)
        assert [r.recording_id for r in reader.recordings()] == ["dagpipe-approach"]
        summary = reader.stream().collect().summary()
        for entity in ("/world/camera ", "/world/camera/image ", "/world/camera/image/left ", "/distance/"):
            assert entity in summary
        tracks = json.loads((tmp / "out" / frame.name / "branch_tracks.json").read_text())
        seen = {b["track"] for b in tracks["branches"] if b["track"] is not None}
        for track in seen:
            assert f"/world/tracks/{track}/cloud " in summary and f"/world/tracks/{track}/axis " in summary


def test_the_footprint_of_a_branchs_own_points_overlaps_its_mask():
    mask = np.zeros((40, 60), bool)
    mask[10:20, 5:55] = True
    rows, cols = np.nonzero(mask)
    z = np.full(rows.size, 1000.0)
    points = np.column_stack([(cols - 30) * z / 500, (rows - 20) * z / 500, z])[::7]
    same = footprint(points, 500, 500, 30, 20, 2, (40, 60))
    assert same.iou(mask[10:20, 5:55], (10, 5, 20, 55)) > 0.7  # the discs reach 2 px past the mask's edge
    assert same.iou(mask, (0, 0, 40, 60)) == same.iou(mask[10:20, 5:55], (10, 5, 20, 55))  # the same mask on another box
    shifted = footprint(points + [0, 40, 0], 500, 500, 30, 20, 2, (40, 60))  # 20 px down: below the mask
    assert shifted.iou(mask, (0, 0, 40, 60)) == 0.0
    assert footprint(points + [0, 0, -2000], 500, 500, 30, 20, 2, (40, 60)) is None  # behind the camera


def test_assignment_takes_the_cheapest_admissible_pairs():
    cost = np.array([[0.1, 0.9], [0.2, 0.3]])
    assert assign(cost, np.ones((2, 2), bool)) == [(0, 0), (1, 1)]
    assert assign(cost, np.array([[False, True], [False, False]])) == [(0, 1)]


def test_the_filter_rejects_an_outlier_and_averages_noise():
    rng = np.random.default_rng(0)
    x, p = np.array([2000.0, 0.0]), np.diag([30.0**2, 500.0**2])
    errors = []
    for k in range(40):
        truth = 2000.0 - 50.0 * (k + 1)
        x, p = constant_velocity(x, p, 0.1, 50.0)
        x, p, rejected = update(x, p, truth + rng.normal(0, 30), 30.0**2, 3.0)
        assert not rejected
        errors.append(abs(x[0] - truth))
    assert np.median(errors[20:]) < 0.6 * 30 * 0.674  # well below a raw measurement's median error
    _, _, rejected = update(x, p, x[0] + 2000.0, 30.0**2, 3.0)
    assert rejected


def _write_frame(camera: Path, name: str, frame, pose: bool = True) -> None:
    """One frame of a finished run as a camera would write it: masks, pose (TUM order), then the images."""
    import cv2

    frame.result.output("segment").export(camera, f"{name}_masks")
    if pose:
        _write_pose(camera / f"{name}_pose.txt", frame.result.output("stereo", "pose"))
    pair = frame.result.output("stereo", "pair")
    for side, image in (("left", pair.left), ("right", pair.right)):
        cv2.imwrite(str(camera / f"{name}_{side}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))


def _write_pose(path: Path, pose) -> None:
    """A pose as TUM writes it: time, translation (m), quaternion qx qy qz qw."""
    w = math.sqrt(1 + np.trace(pose.rotation)) / 2
    r = pose.rotation
    q = [(r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w), w]
    path.write_text(" ".join(str(v) for v in [pose.time_s, *(pose.centre / 1000), *q]))


def _camera_folder(tmp_path: Path, result) -> Path:
    calib = result.frames[0].result.output("stereo", "pair").calibration
    camera = tmp_path / "camera"
    camera.mkdir()
    (camera / "calib.yaml").write_text(
        f"fx: {calib.fx}\nfy: {calib.fy}\ncx: {calib.cx}\ncy: {calib.cy}\nbaseline_mm: {calib.baseline_mm}\n"
    )
    return camera


def _files_command(tmp_path: Path, camera: Path, *extra: str) -> list[str]:
    """``dagpipe run`` of the example graph for one's own flight, reading ``camera``."""
    return [
        sys.executable,
        "-m",
        "dagpipe",
        "run",
        str(ROOT / "graphs" / "examples" / "approach_files.yaml"),
        "--cache",
        str(tmp_path / "cache2"),
        "--out",
        str(tmp_path / "live"),
        "--skip",
        "figures",
        "--skip",
        "recording",
        "--set",
        f"stereo.calibration={camera / 'calib.yaml'}",
        "--set",
        f"stereo.pose={camera}/{{frame}}_pose.txt",
        "--set",
        f"segment.path={camera}/{{frame}}_masks.json",
        "--set",
        "stereo.min_depth_mm=480",
        *extra,
    ]


def _interruptible() -> None:
    # a test runner started in the background ignores SIGINT, and a child inherits that: Ctrl-C must reach this one
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@contextmanager
def _live(command: list[str]):
    """A live run (``--follow``) in its own process; killed if the test leaves it running."""
    process = subprocess.Popen(
        command, cwd=ROOT, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"}, preexec_fn=_interruptible
    )
    try:
        yield process
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()


def _stop(process, how: int = signal.SIGINT) -> str:
    """Ctrl-C (or a service manager's SIGTERM), and what the run said after it."""
    process.send_signal(how)
    return process.communicate(timeout=60)[1]


def _read_until(process, prefix: str, lines: list[str]) -> str:
    while True:
        line = process.stderr.readline()
        assert line, f"the live run ended before '{prefix}': {''.join(lines)}"
        lines.append(line)
        if line.startswith(prefix):
            return line


@pytest.mark.slow
def test_follow_runs_frames_as_they_appear_stops_on_ctrl_c_and_resumes(tmp_path, flight):
    _, result = flight
    camera = _camera_folder(tmp_path, result)
    command = _files_command(tmp_path, camera, "--follow", str(camera), "--poll", "0.2")
    names = [f.name for f in result.frames]
    lines: list[str] = []
    with _live(command) as live:
        for frame in result.frames[:2]:
            _write_frame(camera, frame.name, frame)
            _read_until(live, f"frame {frame.name}:", lines)
        assert "target track" in lines[-1] and "mm" in lines[-1]
        rest = _stop(live)
    assert live.returncode == 0, rest
    assert "stopped: 2 frames done" in rest and "Traceback" not in rest
    _write_frame(camera, names[2], result.frames[2])
    lines = []
    with _live(command) as again:
        _read_until(again, f"frame {names[2]}:", lines)
        _stop(again)
    text = "".join(lines)
    assert "2 frames already done (cached)" in text and f"frame {names[0]}:" not in text
    dataset = json.loads((tmp_path / "live" / "dataset.json").read_text())
    assert [f["name"] for f in dataset["frames"]] == names
    # stopped and resumed, the live run fused what the batch run fused: nothing was lost on the way
    for name in names:
        live_fusion = json.loads((tmp_path / "live" / name / "track_fusion.json").read_text())
        batch = json.loads((flight[0] / "out" / name / "track_fusion.json").read_text())
        assert [(t["track"], t["branch"]) for t in live_fusion["tracks"]] == [(t["track"], t["branch"]) for t in batch["tracks"]]
        # the pose went through a quaternion file: equal to rounding
        assert [t["fused_distance_mm"] for t in live_fusion["tracks"]] == pytest.approx(
            [t["fused_distance_mm"] for t in batch["tracks"]], rel=1e-9
        )


@pytest.mark.slow
def test_follow_waits_for_a_bad_frame_to_be_rewritten(tmp_path, flight):
    _, result = flight
    camera = _camera_folder(tmp_path, result)
    first = result.frames[0]
    _write_frame(camera, first.name, first)
    (camera / f"{first.name}_pose.txt").write_text("0.0 1 2 3")
    lines: list[str] = []
    with _live(_files_command(tmp_path, camera, "--follow", str(camera), "--poll", "0.2")) as live:
        error = _read_until(live, "error:", lines)
        assert "a pose is 7 numbers" in error and f"{first.name}_pose.txt" in error
        time.sleep(1.0)  # looked at again and again: said once, not retried on the same files
        _write_pose(camera / f"{first.name}_pose.txt", first.result.output("stereo", "pose"))
        _read_until(live, f"frame {first.name}:", lines)
        rest = _stop(live, signal.SIGTERM)  # a service stopped by its manager stops as cleanly as by Ctrl-C
    assert live.returncode == 0 and "stopped: 1 frame done" in rest
    assert sum(line.startswith("error:") for line in lines) == 1


@pytest.mark.slow
def test_a_flight_without_poses_is_tracked_in_the_cameras_frame(tmp_path):
    """No pose files: tracking warps by the identity (frames 0.1 s apart), fusion runs its constant-velocity model."""
    graph = load_graph(DEMO, {**SMALL, "stereo.rate_hz": 10.0, "stereo.speed_mm_s": 1000.0, "stereo.end_mm": 2750.0})
    result = run_frames(expand_frames(graph), tmp_path / "cache")
    assert len(result.frames) == 3 and all(f.ok for f in result.frames)
    camera = _camera_folder(tmp_path, result)
    for frame in result.frames:
        _write_frame(camera, frame.name, frame, pose=False)
    done = subprocess.run(
        _files_command(tmp_path, camera, "--set", "stereo.pose=null", "--set", f"stereo.dataset={camera}", "-q"),
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    assert "assume frame_interval_s = 0.1 s" in done.stderr  # no time stamps: the assumed interval is said
    frames = [json.loads((tmp_path / "live" / f.name / "track_fusion.json").read_text()) for f in result.frames]
    posed = [json.loads((tmp_path / "live" / f.name / "branch_tracks.json").read_text()) for f in result.frames]
    assert frames[1]["time_s"] == pytest.approx(0.1) and frames[0]["target_track"] == frames[2]["target_track"] is not None
    # the branches keep their tracks from frame to frame: all of the first frame's tracks are matched in the next
    first = {b["track"] for b in posed[0]["branches"] if b["track"]}
    second = {b["track"]: b["event"] for b in posed[1]["branches"] if b["track"]}
    assert first <= set(second) and all(second[t] == "matched" for t in first)
    # the constant-velocity filter follows the target's measured distances: closing while they fall (SGBM at
    # quarter size barely resolves the 100 mm a frame at 3 m, so the trend, not the truth, is what it sees)
    target = [next(t for t in f["tracks"] if t["track"] == frames[2]["target_track"]) for f in frames]
    seen = [t for t in target if t["raw_distance_mm"] is not None]  # a frame may carry the track unseen (its prediction)
    assert len(seen) >= 2
    trend = seen[0]["raw_distance_mm"] - seen[-1]["raw_distance_mm"]
    assert target[2]["closing_speed_mm_s"] * trend > 0
    assert (frames[2]["time_to_contact_s"] is not None) == (target[2]["closing_speed_mm_s"] > 0)
    told = subprocess.run(
        _files_command(
            tmp_path,
            camera,
            "--set",
            "stereo.pose=null",
            "--set",
            f"stereo.dataset={camera}",
            "-q",
            "--set",
            "track_fusion.frame_interval_s=0.2",
        ),
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert told.returncode == 0 and "frame_interval_s" not in told.stderr  # set: nothing to say


def test_the_flight_summary_counts_switches_pairs_one_to_one_and_judges_the_target_choice():
    def frame(*records, target_track=None, target_branch=None, target_branch_track=None):
        branches = [
            {
                "id": i,
                "truth_id": truth,
                "track": track,
                "gt_pixels": pixels,
                "gt_support_distance_error_mm": raw,
                "gt_fused_distance_error_mm": fused,
            }
            for i, (truth, track, pixels, raw, fused) in enumerate(records)
        ]
        return {
            "branches": branches,
            "target_track": target_track,
            "target_branch": target_branch,
            "target_branch_track": target_branch_track,
        }

    frames = [
        frame((0, 1, 100, 10.0, 8.0), (1, 2, 100, 4.0, 2.0), target_track=1, target_branch=0, target_branch_track=1),
        # true branch 0 split into two masks: the bigger one (track 1) speaks for it, no switch
        frame((0, 1, 90, 12.0, 6.0), (0, 3, 10, 50.0, 50.0), (1, 2, 100, 4.0, 2.0), target_track=2, target_branch=0, target_branch_track=1),
        # track 1 now follows true branch 1: a switch for branch 1, and track 1 cannot be both branches' own
        frame((0, 1, 100, 9.0, 7.0), (1, 1, 100, 5.0, 3.0), target_track=1, target_branch=0, target_branch_track=1),
    ]
    summary = flight_summary(frames)
    assert summary["id_switches"] == 1 and summary["target_id_switches"] == 0
    assert summary["identity_consistency"] == pytest.approx(5 / 6)  # 0->1 (3 frames) and 1->2 (2 of 3)
    assert summary["target_choice"] == pytest.approx(2 / 3)
    assert summary["target_raw_distance_error_median_mm"] == pytest.approx(10.0)
    assert summary["fused_distance_error_median_mm"] == pytest.approx(4.5)  # 8 2 6 2 7 3: the split-off mask is not counted


@pytest.mark.slow
def test_the_report_draws_each_tracks_series_over_the_flights_frames(flight, tmp_path):
    from dagpipe.presentation.report import write_report

    tmp, result = flight
    out = tmp_path / "out"
    shutil.copytree(tmp / "out", out)
    shutil.copytree(out / result.frames[0].name, out / "t099")  # a frame of an earlier, longer flight
    page = write_report(out).read_text()
    assert "Per track over the frames" in page
    assert (out / "report_series_distance_mm.png").is_file() and (out / "report_series_diameter_mm.png").is_file()
    assert (out / "report_series_axis_distance_mm.png").is_file()
    assert "t099" not in page


@pytest.mark.slow
def test_follow_waits_for_a_frame_still_being_written(tmp_path, flight):
    import cv2

    _, result = flight
    camera = _camera_folder(tmp_path, result)
    first = result.frames[0]
    pair = first.result.output("stereo", "pair")
    cv2.imwrite(str(camera / f"{first.name}_left.png"), cv2.cvtColor(pair.left, cv2.COLOR_RGB2BGR))  # the right one not yet
    lines: list[str] = []
    with _live(_files_command(tmp_path, camera, "--follow", str(camera), "--poll", "0.2")) as live:
        waiting = _read_until(live, f"frame {first.name} waits for", lines)  # a half-written pair: no error, the run waits
        assert f"{first.name}_right.png (node 'stereo', field 'right')" in waiting
        cv2.imwrite(str(camera / f"{first.name}_right.png"), cv2.cvtColor(pair.right, cv2.COLOR_RGB2BGR))
        waiting = _read_until(live, f"frame {first.name} waits for", lines)  # its pose and masks are not there yet
        assert f"{first.name}_pose.txt (node 'stereo', field 'pose')" in waiting
        assert live.poll() is None
        _write_frame(camera, first.name, first)
        _read_until(live, f"frame {first.name}:", lines)
        rest = _stop(live)
    assert live.returncode == 0 and "error" not in "".join(lines) + rest


@pytest.mark.slow
def test_a_video_segmenters_stable_ids_are_taken_as_the_tracks(tmp_path):
    graph = load_graph(DEMO, {**SMALL, "segment.ids": "video", "branch_tracks.segmenter_ids": "stable"})
    result = run_frames(expand_frames(graph), tmp_path / "cache", out_dir=tmp_path / "out")
    assert all(f.ok for f in result.frames)
    frames = []
    for frame in result.frames:
        tracks = frame.result.output("branch_tracks")
        kept = tracks.track_ids >= 0
        assert np.array_equal(tracks.track_ids[kept], tracks.branch_ids[kept])  # a branch is the track of its id
        frames.append(json.loads((tmp_path / "out" / frame.name / "metrics.json").read_text()))
    summary = flight_summary(frames)
    assert summary["id_switches"] == 0 and summary["identity_consistency"] == 1.0
    assert not any("segmenter_ids: stable" in w for f in result.frames for ws in f.result.warnings.values() for w in ws)


@pytest.mark.slow
def test_stable_ids_that_are_not_kept_across_frames_are_said(tmp_path):
    # a segmenter run frame by frame (ids shuffled each frame) taken as a video segmenter
    graph = load_graph(DEMO, {**SMALL, "branch_tracks.segmenter_ids": "stable"})
    result = run_frames(expand_frames(graph), tmp_path / "cache")
    said = [w for f in result.frames for w in f.result.warnings.get("branch_tracks", ())]
    assert any("moved too far since the frame before" in w and "segmenter_ids: per_frame" in w for w in said)


@pytest.mark.slow
def test_a_trajectory_file_gives_each_frame_its_pose_by_its_time_stamp(tmp_path, flight):
    import cv2

    tmp, result = flight
    camera = _camera_folder(tmp_path, result)
    lines = []
    for frame in result.frames:
        pose = frame.result.output("stereo", "pose")
        name = f"{pose.time_s:.6f}"
        _write_frame(camera, name, frame, pose=False)
        _write_pose(tmp_path / "one.txt", pose)
        lines.append((tmp_path / "one.txt").read_text())
    (camera / "trajectory.txt").write_text("# time tx ty tz qx qy qz qw\n" + "\n".join(lines) + "\n")
    command = _files_command(
        tmp_path,
        camera,
        "--set",
        "stereo.pose=null",
        "--set",
        f"stereo.dataset={camera}",
        "--set",
        f"stereo.trajectory={camera / 'trajectory.txt'}",
        "-q",
    )
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    for frame in result.frames:
        name = f"{frame.result.output('stereo', 'pose').time_s:.6f}"
        fused = json.loads((tmp_path / "live" / name / "track_fusion.json").read_text())
        batch = json.loads((tmp / "out" / frame.name / "track_fusion.json").read_text())
        assert [t["fused_distance_mm"] for t in fused["tracks"]] == pytest.approx(
            [t["fused_distance_mm"] for t in batch["tracks"]], rel=1e-9
        )
    # a frame the trajectory has no pose for is refused, naming it
    cv2.imwrite(str(camera / "5.000000_left.png"), np.zeros((8, 8, 3), np.uint8))
    cv2.imwrite(str(camera / "5.000000_right.png"), np.zeros((8, 8, 3), np.uint8))
    refused = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
    assert refused.returncode == 2 and "frame '5.000000' has no pose within 0.02 s" in refused.stderr
    assert "trajectory.txt" in refused.stderr and "Traceback" not in refused.stderr


def test_trajectory_poses_are_interpolated_at_each_frames_own_time(tmp_path):
    from stages.io._poses import read_trajectory, trajectory_poses

    quarter = [0.0, 0.0, math.sin(math.pi / 8), math.cos(math.pi / 8)]  # 45 degrees about z
    path = tmp_path / "groundtruth.txt"
    path.write_text("# time tx ty tz qx qy qz qw\n10.00 0 0 0 0 0 0 1\n10.02 2 0 0 " + " ".join(map(str, quarter)) + "\n")
    table = read_trajectory(str(path))
    (pose,) = trajectory_poses(table, ["10.01"], 0.02, path=str(path), arriving=False)
    assert pose[0] == 10.01 and pose[1:4] == pytest.approx([1.0, 0.0, 0.0])
    assert pose[4:] == pytest.approx([0.0, 0.0, math.sin(math.pi / 16), math.cos(math.pi / 16)])  # half the turn
    # live: a frame after the last pose waits (its pose is not final), one far from any pose is refused
    assert trajectory_poses(table, ["10.01", "10.03"], 0.02, path=str(path), arriving=True) == [pose]
    with pytest.raises(InputError, match="frame '10.5' has no pose within 0.02 s"):
        trajectory_poses(table, ["10.5"], 0.02, path=str(path), arriving=False)
    path.write_text("10.00 0 0 0 0 0 0 1\n10.02 2 0 0 0 0 0 1\n10.04 3 0")  # a last line still being written
    assert len(read_trajectory(str(path), arriving=True)) == 2
    with pytest.raises(InputError, match="line 3"):
        read_trajectory(str(path))
    path.write_bytes(b"\xff\xfe\x00binary")
    with pytest.raises(InputError, match="cannot read the trajectory as text"):
        read_trajectory(str(path))


def test_time_stamp_frame_names_sort_as_numbers_and_a_half_written_pair_is_listed_live(tmp_path):
    from stages.io._datasets import dataset_pairs

    for name in ("1305031102.2", "1305031102.175304", "1305031102.18"):
        for side in ("left", "right"):
            (tmp_path / f"{name}_{side}.png").write_bytes(b"x")
    (tmp_path / "1305031102.3_right.png").write_bytes(b"x")  # its left image not yet written
    names = [n for n, _, _ in dataset_pairs(tmp_path, "{frame}_left.png", "{frame}_right.png")]
    assert names == ["1305031102.175304", "1305031102.18", "1305031102.2"]
    live = dataset_pairs(tmp_path, "{frame}_left.png", "{frame}_right.png", arriving=True)
    assert [n for n, _, _ in live] == [*names, "1305031102.3"] and not live[-1][1].exists()


def test_an_implausible_camera_motion_is_refused_first_and_restarts_the_filters_later(flight, caplog):
    from stages.tracking.fusion import TrackFusionConfig, track_fusion
    from stages.types import CameraPose

    _, result = flight
    frames = [f.result for f in result.frames]

    def fuse(k: int, shift_mm: float):
        pose = frames[k].output("stereo", "pose")
        moved = CameraPose(pose.time_s, pose.rotation, pose.centre + [shift_mm, 0, 0], pose.frame)
        inputs = {
            "tracks": frames[k].output("branch_tracks"),
            "geometry": frames[k].output("branch_geometry"),
            "stereo": frames[k].output("stereo", "pair"),
            "pose": moved,
            "previous": frames[k - 1].output("track_fusion"),
        }
        return track_fusion(TrackFusionConfig(), **inputs)

    with pytest.raises(InputError, match="are the poses in metres"):
        fuse(1, 1e6)  # a pose file in millimetres reads 1000 times too far
    restarted = fuse(2, 1e6)  # later: a relocalisation, said, and every filter starts from its measurement
    assert "a jump of the poses" in caplog.text
    for fused in restarted.tracks:
        if fused.raw_distance_mm is not None:
            assert fused.fused_distance_mm == fused.raw_distance_mm and fused.updates == 1


def test_the_fixed_lag_smoother_gives_the_conditional_mean_of_the_frame_lag_before():
    # a constant-velocity distance filter (no poses): the smoothed estimate of frame k - L from frames 0..k must be
    # E[x_{k-L} | z_1..z_k] of the model's joint Gaussian, computed here directly (independent of the RTS recursion)
    from stages.tracking.fusion import TrackFusionConfig, _distance, _smoothed

    lag, dt, r = 3, 0.1, 25.0
    config = TrackFusionConfig(smoother_lag=lag, gate=1e9, acceleration_mm_s2=800.0, start_speed_mm_s=2000.0)
    rng = np.random.default_rng(4)
    z = 1500.0 - 500.0 * dt * np.arange(12) + rng.normal(0.0, 5.0, 12)
    state: dict = {}
    got = {}
    for k, value in enumerate(z):
        _distance(config, state, "surface", float(value), 5.0, dt, None)
        if k >= lag:
            got[k - lag] = _smoothed(config, state, "surface")
    assert _smoothed(TrackFusionConfig(), state, "surface") is None  # no smoother, no value

    f = np.array([[1.0, dt], [0.0, 1.0]])
    q = config.acceleration_mm_s2**2 * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
    n = len(z)
    # the states' joint covariance: x_0 ~ N([z_0, 0], diag(r, s^2)), x_i = F x_{i-1} + w_i
    transfer = [np.linalg.matrix_power(f, i) for i in range(n)]
    cov = np.zeros((2 * n, 2 * n))
    p0 = np.diag([r, config.start_speed_mm_s**2])
    for i in range(n):
        for j in range(n):
            block = transfer[i] @ p0 @ transfer[j].T
            for m in range(1, min(i, j) + 1):
                block += transfer[i - m] @ q @ transfer[j - m].T
            cov[2 * i : 2 * i + 2, 2 * j : 2 * j + 2] = block
    mean = np.concatenate([transfer[i] @ np.array([z[0], 0.0]) for i in range(n)])
    for frame, value in got.items():
        k = frame + lag
        seen = [2 * i for i in range(1, k + 1)]  # z_i measures x_i's distance, i = 1..k (z_0 made the prior)
        szz = cov[np.ix_(seen, seen)] + r * np.eye(k)
        sxz = cov[2 * frame, seen]
        expected = mean[2 * frame] + sxz @ np.linalg.solve(szz, z[1 : k + 1] - mean[seen])
        assert value == pytest.approx(expected, abs=1e-6)


def test_the_flight_summary_judges_smoothed_distances_at_the_frame_they_are_of():
    def record(track, truth, raw, fused, smoothed=None):
        return {
            "id": track,
            "truth_id": 0,
            "track": track,
            "gt_pixels": 100,
            "gt_support_distance_mm": truth,
            "gt_support_distance_error_mm": raw,
            "gt_fused_distance_error_mm": fused,
            "smoothed_distance_mm": smoothed,
            "smoother_lag": 1,
        }

    frames = [
        {"branches": [record(1, 1000.0, 9.0, 8.0)], "target_branch": 1},
        {"branches": [record(1, 990.0, 7.0, 6.0, smoothed=1003.0)], "target_branch": 1},  # of frame 0: 3 mm off
        {"branches": [record(1, 980.0, 5.0, 4.0, smoothed=989.0)], "target_branch": 1},  # of frame 1: 1 mm off
    ]
    summary = flight_summary(frames, skip=1)
    assert summary["skipped_frames"] == 1
    assert summary["raw_distance_error_median_mm"] == pytest.approx(6.0)  # frames 1 and 2 only
    # frame 1 is the one judged frame whose smoothed value exists (frame 2's comes after the flight)
    assert summary["smoothed_distance_error_median_mm"] == pytest.approx(1.0)
    assert summary["lagged_raw_distance_error_median_mm"] == pytest.approx(7.0)
    assert summary["target_smoothed_distance_error_p95_mm"] == pytest.approx(1.0)


def test_the_fused_axis_line_is_judged_at_the_true_cut_point():
    from stages.tracking._evaluation import fused_fields
    from stages.types import FusedTrack, TrackFusion

    nan = float("nan")
    fused = FusedTrack(
        7,
        3,
        4,
        False,
        None,
        None,
        nan,
        nan,
        0.0,
        None,
        None,
        None,
        None,
        None,
        None,
        None,
        None,
        None,
        [1.0, 0.0, 0.0],
        None,
        {},
        fused_axis_point_mm=[0.0, 10.0, 1000.0],
    )
    fusion = TrackFusion(4, 0.4, (fused,), 7, None, [0.0, 0.0, 0.0])
    # the true cut point 5 mm below the fused line (which runs along X through (0, 10, 1000)), 200 mm along it
    records = [{"id": 3, "gt_cut_point_mm": [200.0, 15.0, 1000.0]}, {"id": 4, "gt_cut_point_mm": None}]
    fused_fields(records, fusion, None)
    assert records[0]["track"] == 7 and records[0]["gt_fused_cut_point_error_mm"] == pytest.approx(5.0)
    assert records[1]["gt_fused_cut_point_error_mm"] is None


@pytest.mark.parametrize(
    "numbers, message",
    [
        ("1e308 0 0 0 0 0 1", "the pose's tx is 1e+308 m, more than 1e+06 m"),
        ("0 nan 0 0 0 0 1", "the pose's ty is nan"),
        ("0.5 0 0 inf 0 0 0 1", "the pose's tz is inf"),
        ("0 0 0 0 0 1", "got 6"),
    ],
)
def test_a_pose_of_numbers_no_flight_has_is_refused_naming_the_number(tmp_path, numbers, message):
    from dagpipe.errors import InputError
    from stages.io._poses import read_pose

    path = tmp_path / "t000_pose.txt"
    path.write_text(numbers)
    with pytest.raises(InputError, match=message.replace("+", r"\+")) as err:
        read_pose(str(path), "t000")
    assert err.value.file == str(path) and err.value.field == "pose"
