name: bad
container: {length_m: 20.0, width_m: 15.0, height_m: 15.0}
route: {start: [1.0, 0.0, 5.0], goal: [18.0, 0.0, 5.0], goal_radius_m: 1.0}
obstacles:
  - {shape: hex_prism, center: [1.0, 0.0], diameter_m: 2.55, height_m: 15.0}
