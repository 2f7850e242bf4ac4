# npslam sweep examples/sweep-grid.yaml --out runs/sweep-grid
# The hard preset (label confusions and false positives) on three seeds x np-graph x a 4 x 4 grid over the
# false-positive threshold tau and the fewest measurements an object keeps: 48 cells, heat maps over the two.
inputs:
  - simulate: {preset: hard, seeds: [0, 1, 2]}
methods: [np-graph]
grid:
  optimize.tau: [0.3, 0.5, 0.7, 0.9]
  optimize.min_measurements: [1, 2, 3, 5]
heatmap: {x: optimize.tau, y: optimize.min_measurements}
