"""Branch masks: segmenters (the scene's, files, SAM3) and the refinement of V2-V4."""
