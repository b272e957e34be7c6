extends: v6.yaml
name: v6_defom
description: >
  V6 with DEFOM-Stereo disparity, the paper's configuration (ViT-L, 32
  iterations, 8 scale iterations). Needs the official weights:
  dagpipe run graphs/v6_defom.yaml --set disparity.checkpoint=PATH/defomstereo_vitl_sceneflow.pth
nodes:
  disparity:
    stage: defom
    config: {encoder: vitl, iters: 32, scale_iters: 8, device: auto, precision: fp32}
