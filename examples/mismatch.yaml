# make reproduce-mismatch: logs that lie about their noise (drawn at a multiple of what dataset.json states;
# npslam simulate's meas_noise_scale, odom_noise_scale, detection_offset) on every preset: np-graph (which
# estimates its noise from the data), the oracle (told the stated noise) and dead reckoning (ol).
# 11 settings per seed: true/stated 0.5, 1.5, 2 for the measurements alone and the odometry alone, (1.5, 1.5),
# (2, 2), 1 (the control), and a detection offset of 1 frame at (1, 1) and (1.5, 1.5).
# Seeds 0-9 (tiles K = 10: 0-4): 1,485 cells. `python -m npslam_cli.mismatch DIR/cells.parquet` prints the
# acceptance table (docs/reproductions.md, "Noise that is not what the log says").
# input names: PRESET m=MEAS_SCALE o=ODOM_SCALE off=OFFSET (true / stated)
inputs:
  - {name: 'paper m=1 o=1 off=0', simulate: {preset: paper, seeds: 0-9}}
  - {name: 'paper m=0.5 o=1 off=0', simulate: {preset: paper, seeds: 0-9, meas_noise_scale: 0.5}}
  - {name: 'paper m=1.5 o=1 off=0', simulate: {preset: paper, seeds: 0-9, meas_noise_scale: 1.5}}
  - {name: 'paper m=2 o=1 off=0', simulate: {preset: paper, seeds: 0-9, meas_noise_scale: 2}}
  - {name: 'paper m=1 o=0.5 off=0', simulate: {preset: paper, seeds: 0-9, odom_noise_scale: 0.5}}
  - {name: 'paper m=1 o=1.5 off=0', simulate: {preset: paper, seeds: 0-9, odom_noise_scale: 1.5}}
  - {name: 'paper m=1 o=2 off=0', simulate: {preset: paper, seeds: 0-9, odom_noise_scale: 2}}
  - {name: 'paper m=1.5 o=1.5 off=0', simulate: {preset: paper, seeds: 0-9, meas_noise_scale: 1.5, odom_noise_scale: 1.5}}
  - {name: 'paper m=2 o=2 off=0', simulate: {preset: paper, seeds: 0-9, meas_noise_scale: 2, odom_noise_scale: 2}}
  - {name: 'paper m=1 o=1 off=1', simulate: {preset: paper, seeds: 0-9, detection_offset: 1}}
  - {name: 'paper m=1.5 o=1.5 off=1', simulate: {preset: paper, seeds: 0-9, meas_noise_scale: 1.5, odom_noise_scale: 1.5, detection_offset: 1}}
  - {name: 'hard m=1 o=1 off=0', simulate: {preset: hard, seeds: 0-9}}
  - {name: 'hard m=0.5 o=1 off=0', simulate: {preset: hard, seeds: 0-9, meas_noise_scale: 0.5}}
  - {name: 'hard m=1.5 o=1 off=0', simulate: {preset: hard, seeds: 0-9, meas_noise_scale: 1.5}}
  - {name: 'hard m=2 o=1 off=0', simulate: {preset: hard, seeds: 0-9, meas_noise_scale: 2}}
  - {name: 'hard m=1 o=0.5 off=0', simulate: {preset: hard, seeds: 0-9, odom_noise_scale: 0.5}}
  - {name: 'hard m=1 o=1.5 off=0', simulate: {preset: hard, seeds: 0-9, odom_noise_scale: 1.5}}
  - {name: 'hard m=1 o=2 off=0', simulate: {preset: hard, seeds: 0-9, odom_noise_scale: 2}}
  - {name: 'hard m=1.5 o=1.5 off=0', simulate: {preset: hard, seeds: 0-9, meas_noise_scale: 1.5, odom_noise_scale: 1.5}}
  - {name: 'hard m=2 o=2 off=0', simulate: {preset: hard, seeds: 0-9, meas_noise_scale: 2, odom_noise_scale: 2}}
  - {name: 'hard m=1 o=1 off=1', simulate: {preset: hard, seeds: 0-9, detection_offset: 1}}
  - {name: 'hard m=1.5 o=1.5 off=1', simulate: {preset: hard, seeds: 0-9, meas_noise_scale: 1.5, odom_noise_scale: 1.5, detection_offset: 1}}
  - {name: 'aliasing m=1 o=1 off=0', simulate: {preset: aliasing, seeds: 0-9}}
  - {name: 'aliasing m=0.5 o=1 off=0', simulate: {preset: aliasing, seeds: 0-9, meas_noise_scale: 0.5}}
  - {name: 'aliasing m=1.5 o=1 off=0', simulate: {preset: aliasing, seeds: 0-9, meas_noise_scale: 1.5}}
  - {name: 'aliasing m=2 o=1 off=0', simulate: {preset: aliasing, seeds: 0-9, meas_noise_scale: 2}}
  - {name: 'aliasing m=1 o=0.5 off=0', simulate: {preset: aliasing, seeds: 0-9, odom_noise_scale: 0.5}}
  - {name: 'aliasing m=1 o=1.5 off=0', simulate: {preset: aliasing, seeds: 0-9, odom_noise_scale: 1.5}}
  - {name: 'aliasing m=1 o=2 off=0', simulate: {preset: aliasing, seeds: 0-9, odom_noise_scale: 2}}
  - {name: 'aliasing m=1.5 o=1.5 off=0', simulate: {preset: aliasing, seeds: 0-9, meas_noise_scale: 1.5, odom_noise_scale: 1.5}}
  - {name: 'aliasing m=2 o=2 off=0', simulate: {preset: aliasing, seeds: 0-9, meas_noise_scale: 2, odom_noise_scale: 2}}
  - {name: 'aliasing m=1 o=1 off=1', simulate: {preset: aliasing, seeds: 0-9, detection_offset: 1}}
  - {name: 'aliasing m=1.5 o=1.5 off=1', simulate: {preset: aliasing, seeds: 0-9, meas_noise_scale: 1.5, odom_noise_scale: 1.5, detection_offset: 1}}
  - {name: 'mu2016 m=1 o=1 off=0', simulate: {preset: mu2016, seeds: 0-9}}
  - {name: 'mu2016 m=0.5 o=1 off=0', simulate: {preset: mu2016, seeds: 0-9, meas_noise_scale: 0.5}}
  - {name: 'mu2016 m=1.5 o=1 off=0', simulate: {preset: mu2016, seeds: 0-9, meas_noise_scale: 1.5}}
  - {name: 'mu2016 m=2 o=1 off=0', simulate: {preset: mu2016, seeds: 0-9, meas_noise_scale: 2}}
  - {name: 'mu2016 m=1 o=0.5 off=0', simulate: {preset: mu2016, seeds: 0-9, odom_noise_scale: 0.5}}
  - {name: 'mu2016 m=1 o=1.5 off=0', simulate: {preset: mu2016, seeds: 0-9, odom_noise_scale: 1.5}}
  - {name: 'mu2016 m=1 o=2 off=0', simulate: {preset: mu2016, seeds: 0-9, odom_noise_scale: 2}}
  - {name: 'mu2016 m=1.5 o=1.5 off=0', simulate: {preset: mu2016, seeds: 0-9, meas_noise_scale: 1.5, odom_noise_scale: 1.5}}
  - {name: 'mu2016 m=2 o=2 off=0', simulate: {preset: mu2016, seeds: 0-9, meas_noise_scale: 2, odom_noise_scale: 2}}
  - {name: 'mu2016 m=1 o=1 off=1', simulate: {preset: mu2016, seeds: 0-9, detection_offset: 1}}
  - {name: 'mu2016 m=1.5 o=1.5 off=1', simulate: {preset: mu2016, seeds: 0-9, meas_noise_scale: 1.5, odom_noise_scale: 1.5, detection_offset: 1}}
  - {name: 'tiles m=1 o=1 off=0', simulate: {preset: tiles, seeds: 0-4, tiles: 10}}
  - {name: 'tiles m=0.5 o=1 off=0', simulate: {preset: tiles, seeds: 0-4, tiles: 10, meas_noise_scale: 0.5}}
  - {name: 'tiles m=1.5 o=1 off=0', simulate: {preset: tiles, seeds: 0-4, tiles: 10, meas_noise_scale: 1.5}}
  - {name: 'tiles m=2 o=1 off=0', simulate: {preset: tiles, seeds: 0-4, tiles: 10, meas_noise_scale: 2}}
  - {name: 'tiles m=1 o=0.5 off=0', simulate: {preset: tiles, seeds: 0-4, tiles: 10, odom_noise_scale: 0.5}}
  - {name: 'tiles m=1 o=1.5 off=0', simulate: {preset: tiles, seeds: 0-4, tiles: 10, odom_noise_scale: 1.5}}
  - {name: 'tiles m=1 o=2 off=0', simulate: {preset: tiles, seeds: 0-4, tiles: 10, odom_noise_scale: 2}}
  - {name: 'tiles m=1.5 o=1.5 off=0', simulate: {preset: tiles, seeds: 0-4, tiles: 10, meas_noise_scale: 1.5, odom_noise_scale: 1.5}}
  - {name: 'tiles m=2 o=2 off=0', simulate: {preset: tiles, seeds: 0-4, tiles: 10, meas_noise_scale: 2, odom_noise_scale: 2}}
  - {name: 'tiles m=1 o=1 off=1', simulate: {preset: tiles, seeds: 0-4, tiles: 10, detection_offset: 1}}
  - {name: 'tiles m=1.5 o=1.5 off=1', simulate: {preset: tiles, seeds: 0-4, tiles: 10, meas_noise_scale: 1.5, odom_noise_scale: 1.5, detection_offset: 1}}
methods: [ol, np-graph, oracle]
