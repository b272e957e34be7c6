name: ablation_readings
description: >
  V1-V6 with the defaults (the paper's readings), then V6 with each reading
  the paper leaves open switched to the alternative the stages offer (the
  colour model's core, the spatial consensus, the adaptive bilateral's
  sigma_d, the frame edge of the erosions), and V6 with one method of a
  paper claim taken away (IQR for MAD, no guided filter, one fixed sigma_d
  of 60 mm for every branch, about the median of the branches' adaptive
  sigma_d on both bundled scenes). README "Which of the paper's claims hold"
  reads this table.
base: v6.yaml
include: [v1.yaml, v2.yaml, v3.yaml, v4.yaml, v5.yaml]
skip: [figures]
variants:
  - {name: core_from_input, set: {color_validate.core_from: input}}
  - {name: consensus_window, set: {spatial_consensus.consensus: window}}
  - {name: consensus_rho_0.7, set: {spatial_consensus.min_consensus: 0.7}}
  - {name: no_spatial_consensus, drop: [spatial_consensus]}
  - {name: sigma_d_from_input, set: {adaptive_bilateral.sigma_d_from: input}}
  - name: frame_edge_background
    set: {skeleton_erode.frame_edge: background, color_validate.frame_edge: background, overlap_resolve.frame_edge: background}
  - {name: iqr_for_mad, replace: {mad_global: {stage: iqr_outliers}}}
  - {name: no_guided_filter, drop: [guided_filter]}
  - {name: fixed_sigma_d_60mm, set: {adaptive_bilateral.sigma_d_mm: 60.0}}
  - {name: no_adaptive_bilateral, drop: [adaptive_bilateral]}
