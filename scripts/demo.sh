#!/usr/bin/env bash
# The main job: set up, run the paper's versions V1-V6 on the bundled synthetic
# forestry scene (outputs in out/v1 ... out/v6), then print the paper's Table II
# with the ground-truth errors beside it (also written to out/table.md), the
# branch geometry's errors (out/geometry.md), each version's depth error
# estimated without truth beside its true error (out/quality.md), and assemble every figure and
# table into out/report.html.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
for v in 1 2 3 4 5 6; do
  .venv/bin/dagpipe run "graphs/v$v.yaml" "$@"
done
mkdir -p out
.venv/bin/dagpipe compare graphs/v1.yaml graphs/v2.yaml graphs/v3.yaml graphs/v4.yaml graphs/v5.yaml graphs/v6.yaml "$@" \
  --quiet --markdown out/table.md \
  --columns avg_sigma_z_mm,avg_range_mm,total_pixels,branches_kept,thin_branches_connected,avg_gt_branch_mae_mm,avg_gt_branch_error_sd_mm,avg_gt_mask_mae_mm,avg_contamination,avg_recall
# the pruning geometry against the truth (cached: nothing runs again)
.venv/bin/dagpipe compare graphs/v1.yaml graphs/v2.yaml graphs/v3.yaml graphs/v4.yaml graphs/v5.yaml graphs/v6.yaml "$@" \
  --quiet --markdown out/geometry.md \
  --columns median_gt_diameter_rel_error,median_gt_diameter_fit_rel_error,median_gt_support_distance_rel_error,avg_gt_diameter_error_mm,avg_gt_support_distance_error_mm,avg_gt_silhouette_distance_error_mm,avg_gt_axis_distance_error_mm,avg_gt_axis_angle_deg,avg_gt_cut_point_error_mm
# the score without truth against the truth (cached: nothing runs again)
.venv/bin/dagpipe compare graphs/v1.yaml graphs/v2.yaml graphs/v3.yaml graphs/v4.yaml graphs/v5.yaml graphs/v6.yaml "$@" \
  --quiet --markdown out/quality.md \
  --columns avg_est_mask_mae_mm,avg_gt_branch_mae_mm,avg_sigma_z_mm,avg_support,avg_est_matched_share,unscored_branches,est_noise_px
.venv/bin/dagpipe report out
