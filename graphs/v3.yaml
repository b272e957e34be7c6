name: v3
description: Version 3 - V1 with skeleton-preserving erosion (distance transform + Lee skeleton).
extends: v1.yaml
nodes:
  skeleton_erode:
    stage: skeleton_erode
    after: score_filter
    config: {radius: 15}
