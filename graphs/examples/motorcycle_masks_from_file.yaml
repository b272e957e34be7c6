extends: ../v6.yaml
name: v6_motorcycle_file_masks
description: >
  V6 on the Middlebury Motorcycle pair with its masks read from a file
  (COCO RLE; a PNG label image or an .npz with masks and scores works the same).
nodes:
  stereo: {stage: motorcycle}
  segment:
    stage: masks_from_file
    inputs: {stereo: stereo.pair}
    config: {path: ../../stages/data/motorcycle_masks.json}
