name: bad
container: {length_m: 20.0, width_m: 15.0, height_m: 15.0}
route: {start: [2.0, 0.0, 5.0], goal: [25.0, 0.0, 5.0], goal_radius_m: 1.0}
