name: geometry
description: >
  The pruning geometry against the truth: V6 (base), V1 and V2 at full size
  (1920x1080, where the paper's pixel parameters are the frame's own) on 5
  seeds of the paper's scene and of the dense one (7 thick and 5 thin
  branches, more crossings), and V6 measuring as the project did before
  (width between the mask's own edges, the cylinder fit on the smoothed
  depth, unbounded), and V6 with its cylinder fit unbounded (what the raw
  depth alone says of a diameter). Run: python benchmarks/bench_geometry.py
base: ../../graphs/v6.yaml
include: [../../graphs/v1.yaml, ../../graphs/v2.yaml]
variants:
  - name: before
    set: {branch_geometry.width_edges: mask, branch_geometry.fit_depth: refined, branch_geometry.fit_chord_bound: null}
  - name: free
    set: {branch_geometry.fit_chord_bound: null}
skip: [figures]
scenes:
  node: stereo
  seeds: 5
  conditions:
    paper: {}
    dense: {n_thick: 7, n_thin: 5}
