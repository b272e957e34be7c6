name: v1
description: >
  Version 1 (baseline): disparity -> depth -> masks with s_k > 0.7 ->
  per-branch depth, point clouds and geometry, no refinement.
nodes:
  stereo:
    stage: synthetic_scene  # your own pair: --stage stereo=stereo_files (see graphs/examples/own_data.yaml)
    config: {seed: 0, scale: 1.0}
  disparity:
    stage: sgbm
    inputs: {stereo: stereo.pair}
    config: {num_disparities: auto, block_size: 5, mode: sgbm_3way}
  depth:
    stage: depth
    inputs: {disparity: disparity, stereo: stereo.pair}
  segment:
    stage: scene_masks  # your own masks: --stage segment=masks_from_file --set segment.path=FILE
    inputs: {truth: stereo.truth}
  score_filter:
    stage: score_filter
    inputs: {masks: segment}
    config: {threshold: 0.7}
  branch_depth:
    stage: branch_depth
    inputs: {depth: depth, masks: score_filter}
  point_cloud:
    stage: point_cloud
    inputs: {branch_depths: branch_depth, stereo: stereo.pair}
  branch_geometry:
    stage: branch_geometry
    inputs:
      clouds: point_cloud
      branch_depths: branch_depth
      width_masks: score_filter  # the segmenter's masks: widths before any erosion
      depth: depth
      stereo: stereo.pair
  photometric_depth:  # a reference depth for judging the version without truth: once per frame for every version
    stage: photometric_depth
    inputs: {stereo: stereo.pair, masks: score_filter, disparity: disparity}
  branch_quality:
    stage: branch_quality
    inputs: {branch_depths: branch_depth, reference: photometric_depth, disparity: disparity, stereo: stereo.pair}
  metrics:
    stage: metrics
    inputs:
      quality: branch_quality
      branch_depths: branch_depth
      truth: stereo.truth
      geometry: branch_geometry
      disparity: disparity
      segments: segment  # the segmenter's masks: each branch's true instance is judged on them
  figures:
    stage: figures
    inputs:
      stereo: stereo.pair
      masks: score_filter
      depth: depth
      before: branch_depth
      after: branch_depth
      clouds: point_cloud
      geometry: branch_geometry
outputs: [disparity, depth, score_filter, branch_depth, point_cloud, branch_geometry, metrics, figures]
