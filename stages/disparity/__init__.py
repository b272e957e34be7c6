"""Disparity: OpenCV's semi-global matching, DEFOM-Stereo, and disparity from files."""
