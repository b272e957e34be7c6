name: v6
description: >
  Version 6 - V4's masks, then MAD global outliers, spatial density consensus,
  local MAD, RGB-guided filtering and adaptive bilateral filtering.
extends: v4.yaml
nodes:
  mad_global:
    stage: mad_global
    after: branch_depth
    config: {tau_mad: 3.5, max_rounds: 3}
  spatial_consensus:
    stage: spatial_consensus
    after: mad_global
    config: {window: 11, gamma: 2.0, min_consensus: 0.3}
  local_mad:
    stage: local_mad
    after: spatial_consensus
    config: {window: 7, tau_l: 3.0}
  guided_filter:
    stage: guided_filter
    after: local_mad
    inputs: {stereo: stereo.pair}
    config: {radius: 4, eps: 0.01, weights: [0.4, 0.3, 0.15, 0.15]}
  adaptive_bilateral:
    stage: adaptive_bilateral
    after: guided_filter
    inputs: {entering: branch_depth}  # sigma_d from MAD_k of the depth entering V6 (Eq. mad)
    config: {alpha_d: 1.5, sigma_s: 7.0, sigma_d_from: entering}
outputs: [disparity, depth, overlap_resolve, adaptive_bilateral, point_cloud, branch_geometry, metrics, figures]
