name: flight_demo
description: >
  V6 over a small synthetic flight: eight frames of the forestry scene, one
  seed per frame (seeds 0-7). Each frame's outputs go to out/flight_demo/<frame>/,
  the per-frame and aggregated metrics to out/flight_demo/dataset.json.
  The run ends with each frame's latency (the first frame apart: it pays the
  imports and compilations) and the frames per second after it.
  On a cluster: dagpipe run graphs/flight_demo.yaml --executor dask --workers 2
extends: v6.yaml
nodes:
  stereo:
    config: {frames: 8}
