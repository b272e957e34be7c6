name: quality
description: >
  V1-V6 on 20 seeds of the paper's scene and of the dense one (7 thick and
  5 thin branches) at half size, each branch's depth error estimated
  without truth (branch_quality's est_mask_mae_mm) beside its true error
  on true-branch pixels (gt_branch_mae_mm), and sigma_Z beside both. Seeds
  10-29: the score was designed on seeds 0-9, so these 40 scenes are held
  out. Run: python benchmarks/bench_quality.py
include: [../../graphs/v1.yaml, ../../graphs/v2.yaml, ../../graphs/v3.yaml, ../../graphs/v4.yaml, ../../graphs/v5.yaml, ../../graphs/v6.yaml]
skip: [figures]
scenes:
  node: stereo
  seeds: [10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29]
  set: {scale: 0.5}
  conditions:
    paper: {}
    dense: {n_thick: 7, n_thin: 5}
