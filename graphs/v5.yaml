name: v5
description: Version 5 - V4's masks, then IQR, Z-score, local outlier removal and 5x5 median smoothing.
extends: v4.yaml
nodes:
  iqr_outliers:
    stage: iqr_outliers
    after: branch_depth
    config: {alpha: 1.5, max_rounds: 3}
  zscore_outliers:
    stage: zscore_outliers
    after: iqr_outliers
    config: {threshold: 2.0}
  local_outliers:
    stage: local_outliers
    after: zscore_outliers
    config: {window: 7, beta: 2.0}
  median_smooth:
    stage: median_smooth
    after: local_outliers
    config: {window: 5}
outputs: [disparity, depth, overlap_resolve, median_smooth, point_cloud, branch_geometry, metrics, figures]
