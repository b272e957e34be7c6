name: v2
description: Version 2 - V1 with morphological erosion of every mask (r_e = 15, fallback radii).
extends: v1.yaml
nodes:
  erode:
    stage: erode
    after: score_filter
    config: {radius: 15}
