# Test scene 2 (TS2): a 45 m long container with eight prisms of the training size, to test whether a
# policy generalises to a scene of another size (distances to the goal it never saw in training).
name: ts2
description: Test scene 2 - a 45 m container with eight hexagonal prisms (2.55 m).
container: {length_m: 45.0, width_m: 15.0, height_m: 15.0}
route: {start: [2.0, 0.0, 5.0], goal: [43.0, 0.0, 5.0], goal_radius_m: 1.0}
obstacles:
  - {shape: hex_prism, center: [6.0, 0.4], diameter_m: 2.55, height_m: 15.0, yaw_deg: 0.0}
  - {shape: hex_prism, center: [10.5, -0.5], diameter_m: 2.55, height_m: 15.0, yaw_deg: 30.0}
  - {shape: hex_prism, center: [15.0, 0.6], diameter_m: 2.55, height_m: 15.0, yaw_deg: 0.0}
  - {shape: hex_prism, center: [19.5, -0.3], diameter_m: 2.55, height_m: 15.0, yaw_deg: 30.0}
  - {shape: hex_prism, center: [24.0, 0.5], diameter_m: 2.55, height_m: 15.0, yaw_deg: 0.0}
  - {shape: hex_prism, center: [28.5, -0.6], diameter_m: 2.55, height_m: 15.0, yaw_deg: 30.0}
  - {shape: hex_prism, center: [33.0, 0.3], diameter_m: 2.55, height_m: 15.0, yaw_deg: 0.0}
  - {shape: hex_prism, center: [37.5, -0.4], diameter_m: 2.55, height_m: 15.0, yaw_deg: 30.0}
trials: {count: 100, start_jitter_m: [0.0, 1.0, 0.3], time_limit_s: 150.0}
