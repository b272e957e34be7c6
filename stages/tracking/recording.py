"""A Rerun recording of a flight ([Rerun]_): poses, branch clouds by track, fused axes and distances over time.

References
----------
.. [Rerun] Rerun: a visualisation toolkit for multimodal data that changes
   over time, https://rerun.io (the ``rerun-sdk`` package; its ``.rrd``
   files open in its viewer).
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from dagpipe import Config, stage
from dagpipe.errors import DagpipeError
from stages.tracking._association import even_subset
from stages.types import BranchTracks, CameraPose, FusedTrack, RerunLog, StereoPair, TrackFusion


class FlightRecordingConfig(Config):
    recording_id: str = Field(
        "dagpipe-approach", min_length=1, description="the recording every frame logs into (the viewer merges the frames' files)"
    )
    max_points: int = Field(2000, ge=10, description="points logged per track and frame (an even subset)")


def _fused_axis(measured: np.ndarray, fused: FusedTrack | None, rotation: np.ndarray) -> np.ndarray:
    """End points (2, 3, world) of the fused axis: its direction through the measured axis' mid-point."""
    measured = np.asarray(measured, np.float64)
    if fused is None or fused.fused_axis_direction is None:
        return measured
    middle, half = measured.mean(axis=0), 0.5 * float(np.linalg.norm(measured[1] - measured[0]))
    direction = rotation @ np.asarray(fused.fused_axis_direction)  # the fusion gives it in this camera's frame
    return np.stack([middle - half * direction, middle + half * direction])


@stage("flight_recording", outputs={"recording": RerunLog})
def flight_recording(
    config: FlightRecordingConfig, tracks: BranchTracks, fusion: TrackFusion, stereo: StereoPair, pose: CameraPose | None = None
) -> RerunLog:
    """This frame of the flight as Rerun entities, on the timelines ``flight_time`` (s) and ``frame``.

    ``world/camera`` the left camera's pose (with its pinhole) and
    ``world/camera/image/left`` the left image (JPEG); ``world/tracks/<id>/cloud`` the
    branch points of each track seen in this frame, coloured by track;
    ``world/tracks/<id>/axis`` its fused axis (the fused direction through
    the measured axis' mid-point, as long as the measured one); ``distance/<id>/raw`` and
    ``distance/<id>/fused`` (mm) and ``time_to_contact`` (s) the series.
    The world is the poses' frame (this camera's when there are none).
    Open the frames' files together: ``rerun out/<graph>/*/recording.rrd``.
    """
    try:
        import rerun as rr  # lazy, for start-up: rerun
    except ImportError as exc:
        raise DagpipeError(f"stage 'flight_recording' needs the Rerun SDK: pip install 'dagpipe[rerun]' ({exc})") from None
    import cv2

    from stages.metrics._colours import track_rgb  # lazy, for start-up: OpenCV

    rec = rr.RecordingStream("dagpipe", recording_id=config.recording_id)
    stream = rec.binary_stream()  # type: ignore[misc]  # Rerun's stubs
    rec.set_time("frame", sequence=fusion.frame_index)
    if fusion.time_s is not None:
        rec.set_time("flight_time", duration=float(fusion.time_s))
    rotation = pose.rotation if pose is not None else np.eye(3)
    centre = pose.centre if pose is not None else np.zeros(3)
    calib = stereo.calibration
    height, width = stereo.shape
    rec.log("world/camera", rr.Transform3D(translation=centre, mat3x3=rotation))
    rec.log(
        "world/camera/image",
        rr.Pinhole(focal_length=[calib.fx, calib.fy], principal_point=[calib.cx, calib.cy], width=width, height=height),
    )
    # JPEG: a frame's image would otherwise be most of its file (1.5 MB at 960x540)
    _, jpeg = cv2.imencode(".jpg", cv2.cvtColor(stereo.left, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])
    rec.log("world/camera/image/left", rr.EncodedImage(contents=jpeg.tobytes(), media_type="image/jpeg"))
    for track in tracks.tracks:
        if track.last_frame != tracks.frame_index:
            continue
        colour = track_rgb(track.id)  # as the figures colour it
        points = even_subset(track.points, config.max_points)
        rec.log(f"world/tracks/{track.id}/cloud", rr.Points3D(points, colors=colour, radii=2.0))
        rec.log(
            f"world/tracks/{track.id}/axis",
            rr.LineStrips3D([_fused_axis(track.axis, fusion.track(track.id), rotation)], colors=colour, radii=4.0),
        )
    for fused in fusion.tracks:
        if fused.raw_distance_mm is not None:
            rec.log(f"distance/{fused.track}/raw", rr.Scalars(fused.raw_distance_mm))
        if np.isfinite(fused.fused_distance_mm):
            rec.log(f"distance/{fused.track}/fused", rr.Scalars(fused.fused_distance_mm))
    if fusion.time_to_contact_s is not None:
        rec.log("time_to_contact", rr.Scalars(fusion.time_to_contact_s))
    rec.flush()
    data = stream.read(flush=True) or b""
    return RerunLog(np.frombuffer(data, dtype=np.uint8).copy(), config.recording_id)
