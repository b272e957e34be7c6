name: table2
description: >
  The paper's Table II with error bars: V1-V6 over 10 seeds of each scene
  condition (lighting, distance band, branch density, foliage, sensor
  noise), half-size images (scale 0.5; every pixel parameter converted
  from the paper's 1920-px frames; for full size, remove the scenes.set
  below: about 4x the time). Per-branch statistics pooled over scenes,
  with 95 % intervals from resampling seeds (the conditions of a seed share
  its layout: a seed is the independent unit), the paired differences of
  the versions the README compares, and the paper's claims as primary
  endpoints, Holm-adjusted. Run: dagpipe ablate benchmarks/specs/table2.yaml
  (then dagpipe report out/table2)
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
    near: {distance_factor: 0.8}            # the camera 0.3 m nearer: branches at 0.7-1.7 m
    far: {distance_factor: 2.0}             # the camera moved back: the same branches twice as deep, half as wide
    dense: {n_thick: 7, n_thin: 5}          # more and more thin branches, more crossings
    leafy: {n_foliage: 10}                  # more needle clumps on the branches
    noisy: {noise_sigma: 6.0}               # three times the sensor noise
statistics:
  records: branches
  metrics: [sigma_z_mm, range_mm, pixels, gt_branch_mae_mm, gt_branch_error_sd_mm, gt_mask_mae_mm, contamination, recall,
            branch_connected@thin, gt_diameter_error_mm, gt_support_distance_error_mm, gt_cut_point_error_mm]
  pairs: [[v1, v2], [v2, v3], [v3, v4], [v4, v5], [v5, v6], [v2, v6]]
  primary:                                  # one per claim of the paper, adjusted together
    - {pair: [v1, v2], metric: contamination, expect: decrease, claim: "erosion removes boundary contamination (V2)"}
    - {pair: [v2, v3], metric: branch_connected@thin, expect: increase, claim: "skeleton-preserving erosion keeps thin branches whole (V3)"}
    - {pair: [v3, v4], metric: contamination, expect: decrease, claim: "colour validation cleans the masks (V4)"}
    - {pair: [v4, v5], metric: gt_branch_error_sd_mm, expect: decrease, claim: "V5's statistics and median filter lower the depth noise"}
    - {pair: [v5, v6], metric: sigma_z_mm, expect: decrease, claim: "V6 has a lower sigma_Z than V5"}
    - {pair: [v5, v6], metric: gt_branch_mae_mm, expect: decrease, claim: "V6 measures depth more accurately than V5"}
  adjust: holm
  alpha: 0.05
  resamples: 2000
  seed: 0
