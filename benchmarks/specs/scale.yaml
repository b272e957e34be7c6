name: scale
description: >
  The pixel parameters true to scale: V2 and V6 on the same layouts (the
  paper's scene and the dense one, 7 thick and 5 thin branches) at full
  size (1920x1080), at half size with every pixel field converted from the
  paper's 1920-px frames (the default), and at half size with the paper's
  numbers taken as the half-size frame's own pixels (reference_width: null,
  what the project did before). Run: python benchmarks/bench_scale.py
include: [../../graphs/v2.yaml, ../../graphs/v6.yaml]
skip: [figures]
scenes:
  node: stereo
  seeds: 10
  conditions:
    full: {scale: 1.0}
    half: {scale: 0.5}
    half_raw_pixels: {scale: 0.5, reference_width: null}
    full_dense: {scale: 1.0, n_thick: 7, n_thin: 5}
    half_dense: {scale: 0.5, n_thick: 7, n_thin: 5}
    half_raw_pixels_dense: {scale: 0.5, reference_width: null, n_thick: 7, n_thin: 5}
statistics:
  records: branches
  metrics: [recall, branch_connected@thin, contamination]
  pairs: []
