"""Metrics against the paper's Table II and the ground truth, and the figures."""
