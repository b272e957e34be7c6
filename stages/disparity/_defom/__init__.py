"""DEFOM-Stereo disparity network (torch), loaded only when a DEFOM node runs."""
