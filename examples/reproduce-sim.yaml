# make reproduce-sim: every method on 10 seeds of each simulation preset (240 cells); the report and the
# printed tables give the presets' acceptance criteria (npslam_cli/reproduce.py) per method.
inputs:
  - simulate: {preset: paper, seeds: 0-9}
  - simulate: {preset: hard, seeds: 0-9}
  - simulate: {preset: aliasing, seeds: 0-9}
  - simulate: {preset: tiles, tiles: 10, seeds: 0-9}   # K = 10 copies of the scene, 150 objects
methods: [ol, r-slam, nn, mu2016, np-graph, oracle]
heatmap: {x: method, y: input}
