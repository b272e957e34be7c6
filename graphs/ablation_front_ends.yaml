name: ablation_front_ends
description: >
  The paper's Table II front end on every version: V1-V6 x {SGBM, DEFOM-Stereo}
  x {the scene's masks, SAM3}, 24 variants named VERSION+FRONT_END. DEFOM and
  SAM3 need their weights, given once for every variant through the
  environment (nothing is downloaded):
  DAGPIPE_DEFOM_CHECKPOINT=PATH/defomstereo_vitl_sceneflow.pth
  DAGPIPE_SAM3_MODEL=PATH/sam3 dagpipe ablate graphs/ablation_front_ends.yaml
include: [v1.yaml, v2.yaml, v3.yaml, v4.yaml, v5.yaml, v6.yaml]
across:  # the stages' defaults are the paper's: ViT-L, 32 iterations, 8 scale ones; "tree branch", s_k > 0.7
  - {name: sgbm}
  - {name: defom, replace: {disparity: {stage: defom}}}
  - {name: sam3, replace: {segment: {stage: sam3}}}
  - {name: defom_sam3, replace: {disparity: {stage: defom}, segment: {stage: sam3}}}
