extends: ../v6.yaml
name: own_data
description: >
  V6 on your own rectified pair and branch masks: copy this file next to your
  data and edit the paths (relative to this file), or keep it and give them on
  the command line (--set stereo.left=... ). Any version works the same way:
  dagpipe run graphs/v3.yaml --stage stereo=stereo_files --set stereo.left=L.png
  --set stereo.right=R.png --set stereo.calibration=calib.txt
  --stage segment=masks_from_file --set segment.path=masks.json
nodes:
  stereo:
    stage: stereo_files
    config:
      left: left.png                # rectified left image
      right: right.png              # rectified right image
      calibration: calib.txt        # Middlebury calib.txt, KITTI calib_cam_to_cam.txt, or YAML/JSON (fx, fy, cx, cy, baseline_mm[, doffs, width, height])
      # scale: 0.5                  # resize images, calibration, truth and masks together
      # min_depth_mm: 800           # nearest depth in the scene: bounds the disparity search
      # truth_disparity: disp0.pfm  # to score against a ground truth (.pfm, KITTI 16-bit .png, .tiff, .npy)
      # truth_nonocc: mask0nocc.png
      # truth_masks: truth.json     # true instance masks, for contamination and recall
  segment:
    stage: masks_from_file
    config:
      path: masks.json              # COCO (RLE or polygons), label/palette PNG, or .npz with masks, scores, ids
