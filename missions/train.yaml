# The paper's training scene (section III): a 20 m x 15 m x 15 m container with four hexagonal prisms
# of 2.55 m diameter standing on the predefined route. Offsets alternate so that the straight route is
# blocked (each prism covers y = 0 with more than a vehicle radius to spare) while a smooth slalom exists.
name: train
description: Training scene - four hexagonal prisms (2.55 m) block the straight route.
container: {length_m: 20.0, width_m: 15.0, height_m: 15.0}
route: {start: [2.0, 0.0, 5.0], goal: [18.0, 0.0, 5.0], goal_radius_m: 1.0}
obstacles:
  - {shape: hex_prism, center: [5.0, 0.5], diameter_m: 2.55, height_m: 15.0, yaw_deg: 0.0}
  - {shape: hex_prism, center: [8.3, -0.6], diameter_m: 2.55, height_m: 15.0, yaw_deg: 30.0}
  - {shape: hex_prism, center: [11.6, 0.4], diameter_m: 2.55, height_m: 15.0, yaw_deg: 0.0}
  - {shape: hex_prism, center: [14.9, -0.3], diameter_m: 2.55, height_m: 15.0, yaw_deg: 30.0}
trials: {count: 100, start_jitter_m: [0.0, 1.0, 0.3], time_limit_s: 90.0}
