name: tune_v6
description: >
  V6's five depth-stage parameters tuned for the true depth error on four
  training scenes (quarter size), reported on two held-out seeds and on the
  overcast condition, with the paper's defaults beside.
  Run: dagpipe tune benchmarks/specs/tune_v6.yaml  (then dagpipe report out/tune_v6)
base: ../../graphs/v6.yaml
skip: [figures]
space:
  mad_global.tau_mad: {low: 2.0, high: 6.0}                 # the paper: 3.5
  spatial_consensus.min_consensus: {low: 0.1, high: 0.7}    # rho, the paper: 0.3
  local_mad.tau_l: {low: 1.5, high: 6.0}                    # the paper: 3
  guided_filter.eps: {low: 0.0005, high: 0.2, log: true}    # the paper: 0.01
  adaptive_bilateral.alpha_d: {low: 0.5, high: 4.0}         # the paper: 1.5
objective: {minimize: avg_gt_branch_mae_mm}
scenes:
  node: stereo
  seeds: [0, 1, 2, 3]
  set: {scale: 0.25}
  conditions: {paper: {}}
held_out:
  seeds: [20, 21]
  conditions: {overcast: {lighting: overcast}}
trials: 40
seed: 0
slices: 5
