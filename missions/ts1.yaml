# Test scene 1 (TS1): the training container with two more prisms of the same shape and size
# (six in all), so the way around is more crowded: two prisms flank the route where a detour would go.
name: ts1
description: Test scene 1 - six hexagonal prisms (2.55 m) in the training container.
container: {length_m: 20.0, width_m: 15.0, height_m: 15.0}
route: {start: [2.0, 0.0, 5.0], goal: [18.0, 0.0, 5.0], goal_radius_m: 1.0}
obstacles:
  - {shape: hex_prism, center: [4.8, 0.3], diameter_m: 2.55, height_m: 15.0, yaw_deg: 0.0}
  - {shape: hex_prism, center: [7.4, -2.8], diameter_m: 2.55, height_m: 15.0, yaw_deg: 30.0}
  - {shape: hex_prism, center: [8.2, 0.7], diameter_m: 2.55, height_m: 15.0, yaw_deg: 0.0}
  - {shape: hex_prism, center: [11.2, -0.5], diameter_m: 2.55, height_m: 15.0, yaw_deg: 30.0}
  - {shape: hex_prism, center: [12.4, 3.0], diameter_m: 2.55, height_m: 15.0, yaw_deg: 0.0}
  - {shape: hex_prism, center: [14.8, 0.4], diameter_m: 2.55, height_m: 15.0, yaw_deg: 30.0}
trials: {count: 100, start_jitter_m: [0.0, 1.0, 0.3], time_limit_s: 90.0}
