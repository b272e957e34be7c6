extends: v6.yaml
name: v6_sam3
description: >
  V6 with SAM3 text-prompted branch masks (prompt "tree branch", s_k > 0.7)
  instead of the scene's masks. Needs a local transformers SAM3 model directory:
  dagpipe run graphs/v6_sam3.yaml --set segment.model_path=PATH/sam3
nodes:
  segment:
    stage: sam3
    inputs: {stereo: stereo.pair}
    config: {prompt: tree branch, score_threshold: 0.7, mask_threshold: 0.5, device: auto}
