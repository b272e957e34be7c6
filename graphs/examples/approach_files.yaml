extends: ../approach_demo.yaml
name: approach_files
description: >
  The approach demo's tracking and fusion on your own flight: a folder of
  rectified pairs <frame>_left.png / <frame>_right.png with, per frame, its
  branch masks (<frame>_masks.json) and, when the UAV knows it, its camera
  pose (<frame>_pose.txt: '[time] tx ty tz qx qy qz qw', TUM's order, metres;
  or one TUM trajectory for all frames: trajectory: flight/groundtruth.txt,
  the frames named by their time stamps). Without poses, set pose: null:
  tracking then assumes small motion between frames and fusion a constant
  approach speed. Live, as a companion
  computer writes the frames:
  dagpipe run graphs/examples/approach_files.yaml --follow flight/
    --set stereo.calibration=flight/calib.yaml
    --set "stereo.pose=flight/{frame}_pose.txt" --set "segment.path=flight/{frame}_masks.json"
nodes:
  stereo:
    stage: stereo_files
    config:
      dataset: flight                 # the folder of pairs (--follow DIR reads DIR instead, as frames appear)
      calibration: flight/calib.yaml  # fx, fy, cx, cy, baseline_mm (or Middlebury/KITTI files)
      pose: "flight/{frame}_pose.txt"
  segment:
    stage: masks_from_file
    config:
      path: "flight/{frame}_masks.json"  # or: stage: sam3 with its weights
