# make reproduce-paper: the authors' simulation (../shared/data/mu2016_simulation, preset mu2016) on seeds 0-9,
# every method; the paper's acceptance criteria per method in the report and the printed tables.
inputs:
  - simulate: {preset: mu2016, seeds: 0-9}
methods: [ol, r-slam, nn, mu2016, np-graph, oracle]
heatmap: {x: method, y: input}
