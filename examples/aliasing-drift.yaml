# npslam sweep examples/aliasing-drift.yaml --out runs/aliasing-drift
# The aliasing office (rows of identical chairs 1.2 m apart, three laps) with the paper's odometry noise, more
# drift between laps than the chairs' spacing: np-graph against the oracle and dead reckoning, seeds 0-9.
inputs:
  - simulate: {preset: aliasing, seeds: 0-9, odom_sigma_xy: 0.02, odom_sigma_theta: 0.01}
methods: [ol, np-graph, oracle]
