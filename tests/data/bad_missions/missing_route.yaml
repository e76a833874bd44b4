name: bad
container: {length_m: 20.0, width_m: 15.0, height_m: 15.0}
