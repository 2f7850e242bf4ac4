# npslam sweep examples/sweep-logs.yaml --out runs/sweep-logs
# Recorded logs (any measurement log folder, or a dataset folder a dataloader reads, here the authors' Stata
# office data) beside a simulation, over the false-positive threshold. Paths are relative to the current folder.
inputs:
  - log: ../shared/data/mu2016_stata_objects
    name: stata-office
  - simulate: {preset: aliasing, seeds: [0]}
methods: [r-slam, np-graph]
grid:
  optimize.tau: [0.4, 0.5, 0.6, 0.7]
