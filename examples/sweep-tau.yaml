# npslam sweep examples/sweep-tau.yaml --out runs/sweep-tau
# Two seeds of the paper's scene and of the aliasing office x np-graph and the oracle x a 3 x 3 grid over
# the DP concentration and the false-positive threshold: 36 cells, heat maps over the two settings.
inputs:
  - simulate: {preset: paper, seeds: [0, 1]}
  - simulate: {preset: aliasing, seeds: [0, 1]}
methods: [np-graph, oracle]
grid:
  optimize.tau: [0.4, 0.5, 0.6]
  optimize.dp_concentration: [0.3, 1.0, 3.0]
heatmap: {x: optimize.tau, y: optimize.dp_concentration}
