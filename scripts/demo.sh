#!/usr/bin/env bash
# The main job: set up, run the paper's versions V1-V6 on the bundled synthetic
# forestry scene (outputs in out/v1 ... out/v6), then print the paper's Table II
# with the ground-truth errors beside it (also written to out/table.md), and
# assemble every figure and table into out/report.html.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
for v in 1 2 3 4 5 6; do
  .venv/bin/dagpipe run "graphs/v$v.yaml" "$@"
done
mkdir -p out
.venv/bin/dagpipe compare graphs/v1.yaml graphs/v2.yaml graphs/v3.yaml graphs/v4.yaml graphs/v5.yaml graphs/v6.yaml "$@" \
  --quiet --markdown out/table.md \
  --columns avg_sigma_z_mm,avg_range_mm,total_pixels,branches_kept,thin_branches_connected,avg_gt_mae_mm,avg_gt_rmse_mm,avg_contamination,avg_recall
.venv/bin/dagpipe report out
