name: v3
description: Version 3 - V1 with skeleton-preserving erosion (distance transform + Lee skeleton).
extends: v1.yaml
nodes:
  skeleton_erode:
    stage: skeleton_erode
    after: score_filter
    config: {radius: 15}
  branch_geometry:
    inputs: {width_masks: score_filter}  # kept by the insert above: widths before erosion
  photometric_depth:
    inputs: {masks: score_filter}  # kept by the insert above: the segmenter's masks, the same for every version
