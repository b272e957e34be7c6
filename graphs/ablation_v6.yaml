name: ablation_v6
description: >
  V6 with each of its five depth stages dropped in turn, and sweeps of the
  MAD threshold and the bilateral range bandwidth.
base: v6.yaml
variants:
  - {name: no_mad_global, drop: [mad_global]}
  - {name: no_spatial_consensus, drop: [spatial_consensus]}
  - {name: no_local_mad, drop: [local_mad]}
  - {name: no_guided_filter, drop: [guided_filter]}
  - {name: no_adaptive_bilateral, drop: [adaptive_bilateral]}
sweeps:
  - {mad_global.tau_mad: [2.5, 3.0, 3.5, 4.0]}
  - {adaptive_bilateral.alpha_d: [1.0, 1.5, 2.0]}
