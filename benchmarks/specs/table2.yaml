name: table2
description: >
  The paper's Table II with error bars: V1-V6 over 10 seeds of each scene
  condition (lighting, distance band, branch density, foliage, sensor
  noise), half-size images (scale 0.5; for full size, remove the
  scenes.set below: about 4x the time). Per-branch statistics pooled over
  scenes, with 95 % scene-bootstrap intervals, and the paired differences
  of adjacent versions with Wilcoxon and sign tests.
  Run: dagpipe ablate benchmarks/specs/table2.yaml  (then dagpipe report out/table2)
include: [../../graphs/v1.yaml, ../../graphs/v2.yaml, ../../graphs/v3.yaml, ../../graphs/v4.yaml, ../../graphs/v5.yaml, ../../graphs/v6.yaml]
skip: [figures]
scenes:
  node: stereo
  seeds: 10
  set: {scale: 0.5}
  conditions:
    paper: {}                               # sun behind the camera, branches at 1-2 m, as the paper
    overcast: {lighting: overcast}
    low_sun: {lighting: low_sun}
    backlit: {lighting: backlit}
    near: {distance_scale: 0.8}             # 0.8-1.6 m
    far: {distance_scale: 2.0}              # 2-4 m
    dense: {n_thick: 7, n_thin: 5}          # more and more thin branches, more crossings
    leafy: {n_foliage: 10}                  # more needle clumps on the branches
    noisy: {noise_sigma: 6.0}               # three times the sensor noise
statistics:
  records: branches
  metrics: [sigma_z_mm, range_mm, pixels, gt_mae_mm, gt_rmse_mm, contamination, recall, connected@thin, gt_diameter_error_mm, gt_distance_error_mm]
  pairs: [[v1, v2], [v2, v3], [v3, v4], [v4, v5], [v5, v6]]
  resamples: 2000
  seed: 0
