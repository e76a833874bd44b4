"""The physical vehicle: what a real quadrotor would be, without any of its firmware.

`quadrotor` integrates the rigid body with JSBSim (model files in `models/`) and models the rotors;
`sensors` reads the truth as an IMU, magnetometer, barometer, GPS and battery monitor with their errors;
`faults` schedules sensor faults. The firmware that flies it is `sim.autopilot` (or real PX4).
"""
