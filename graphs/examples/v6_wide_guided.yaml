extends: ../v6.yaml
name: v6_wide_guided
description: V6 with a wider guided filter (r = 8) and without the local-MAD stage.
nodes:
  guided_filter: {config: {radius: 8}}
drop: [local_mad]
