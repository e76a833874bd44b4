<?xml version="1.0"?>
<!--
  A non-rotating spherical planet for clean local physics (no Coriolis, no Earth rate in the gyros, no
  J2 gravity anomaly). Radius: WGS84 equatorial radius (the one PX4's map projection uses, sim/frames.py).
  GM is chosen so that gravity at the surface is standard gravity g0 = 9.80665 m/s^2:
  GM = g0 * R^2 = 9.80665 * 6378137^2 = 3.989407158e14 m^3/s^2.
-->
<planet name="snakefly_local_sphere">
  <semimajor_axis unit="M">6378137.0</semimajor_axis>
  <semiminor_axis unit="M">6378137.0</semiminor_axis>
  <rotation_rate unit="RAD/SEC">0.0</rotation_rate>
  <GM unit="M3/SEC2">398940715789614.8</GM>
  <J2>0.0</J2>
</planet>
