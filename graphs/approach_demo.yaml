name: approach_demo
description: >
  V6 over a UAV's approach flight toward a target branch of the synthetic
  scene (3 m to 0.8 m at 1 m/s, 10 frames/s, with position and attitude
  jitter), then branch tracking across frames and per-track fusion of
  distance, diameter and axis with a Kalman filter; each frame's outputs
  go to out/approach_demo/<frame>/.
extends: v6.yaml
nodes:
  stereo:
    stage: approach_flight
    config: {seed: 0, scale: 0.5, speed_mm_s: 1000, rate_hz: 10}
  branch_tracks:
    stage: branch_tracks
    inputs: {geometry: branch_geometry, clouds: point_cloud, masks: overlap_resolve, stereo: stereo.pair, pose: stereo.pose}
    previous: {previous: branch_tracks}  # the tracks of the frame before
  track_fusion:
    stage: track_fusion
    inputs: {tracks: branch_tracks, geometry: branch_geometry, stereo: stereo.pair, pose: stereo.pose}
    previous: {previous: track_fusion}  # each track's filter state of the frame before
  recording:  # open the flight in Rerun's viewer: rerun out/approach_demo/*/recording.rrd
    stage: flight_recording
    inputs: {tracks: branch_tracks, fusion: track_fusion, stereo: stereo.pair, pose: stereo.pose}
  metrics:
    inputs: {fusion: track_fusion}  # each branch's track, fused values and their errors; the target's
  figures:
    inputs: {tracks: branch_tracks}  # branches named and coloured by track
outputs: [adaptive_bilateral, point_cloud, branch_geometry, branch_tracks, track_fusion, metrics, figures, recording]
