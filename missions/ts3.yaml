# Test scene 3 (TS3): the training container filled with shapes the policy never trained on: a cube
# hovering at route height, a cylinder, a door (a wall across the container whose opening is off the
# route, so the vehicle must move sideways to pass it) and a sphere behind the door.
name: ts3
description: Test scene 3 - unseen shapes - cube, cylinder, door with an off-route opening, sphere.
container: {length_m: 20.0, width_m: 15.0, height_m: 15.0}
route: {start: [2.0, 0.0, 5.0], goal: [18.0, 0.0, 5.0], goal_radius_m: 1.0}
obstacles:
  - {shape: box, center: [5.0, 0.3, 5.0], size_m: [2.2, 2.2, 2.2], yaw_deg: 20.0}
  - {shape: cylinder, center: [8.3, -0.5], radius_m: 1.0, height_m: 15.0}
  - {shape: door, center: [11.5, 0.0], yaw_deg: 0.0, width_m: 15.0, height_m: 15.0, thickness_m: 0.3,
     opening: {width_m: 3.0, height_m: 3.0, bottom_m: 3.5, offset_m: 2.0}}
  - {shape: sphere, center: [15.0, 1.2, 5.0], radius_m: 1.2}
trials: {count: 100, start_jitter_m: [0.0, 1.0, 0.3], time_limit_s: 90.0}
