"""Stereo and branch operations of the pipeline."""

# What the report draws of these stages' outputs over a dataset's frames (dagpipe.presentation.report.Series):
# per branch track, each quantity that tracking fused, as measured (dots), fused (line) and true (dashed)
REPORT_SERIES = [
    {
        "records": "branches",
        "key": "track",
        "x": "time_s",
        "marker": "fused_",
        "variants": [["", "measured", "points"], ["fused_", "fused", "line"], ["gt_", "truth", "dashed"]],
    }
]
