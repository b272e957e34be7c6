"""Reading and writing what the pipeline exchanges with the world: stereo pairs and their sources, calibration, datasets, disparity, mask and point-cloud files."""
