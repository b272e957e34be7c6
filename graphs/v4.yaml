name: v4
description: >
  Version 4 - skeleton-preserving erosion, LAB Mahalanobis colour validation,
  connected-component cleaning and cross-branch overlap resolution.
extends: v3.yaml
nodes:
  color_validate:
    stage: color_validate
    after: skeleton_erode
    inputs: {stereo: stereo.pair, original: score_filter}  # the core D >= r_c of the segmenter's mask M_k
    config: {core_radius: 25, tau_m: 3.5, eps: 0.001, core_from: original}
  component_clean:
    stage: component_clean
    after: color_validate
    config: {min_fraction: 0.01}
  overlap_resolve:
    stage: overlap_resolve
    after: component_clean
    inputs: {stereo: stereo.pair}
outputs: [disparity, depth, overlap_resolve, branch_depth, point_cloud, branch_geometry, metrics, figures]
