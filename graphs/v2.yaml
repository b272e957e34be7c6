name: v2
description: Version 2 - V1 with morphological erosion of every mask (r_e = 15, fallback radii).
extends: v1.yaml
nodes:
  erode:
    stage: erode
    after: score_filter
    config: {radius: 15}
  branch_geometry:
    inputs: {width_masks: score_filter}  # kept by the insert above: widths before erosion
  photometric_depth:
    inputs: {masks: score_filter}  # kept by the insert above: the segmenter's masks, the same for every version
