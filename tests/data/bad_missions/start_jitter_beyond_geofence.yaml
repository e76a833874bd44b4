name: bad
container: {length_m: 20.0, width_m: 8.0, height_m: 15.0}
route: {start: [2.0, 1.8, 5.0], goal: [18.0, 0.0, 5.0], goal_radius_m: 1.0}
trials: {start_jitter_m: [0.0, 1.0, 0.3]}
