name: bad
container: {length_m: 20.0, width_m: 15.0, height_m: 15.0}
route: {start: [1.0, 0.0, 5.0], goal: [19.0, 0.0, 5.0], goal_radius_m: 1.0}
obstacles:
  - {shape: door, center: [12.0, 0.0], width_m: 15.0, height_m: 15.0, thickness_m: 0.3,
     opening: {width_m: 3.0, height_m: 3.0, bottom_m: 13.0, offset_m: 0.0}}
