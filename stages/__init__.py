"""Stereo and branch operations of the pipeline."""
