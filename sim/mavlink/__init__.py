"""The vehicle on the wire: the SITL's MAVLink 2 endpoint, message signing, PX4's MAVLink vocabulary.

`px4` holds the numbers PX4 speaks (custom modes, setpoint type masks) for the SITL and the bridge alike;
`endpoint` makes an autopilot look like a PX4 quadrotor over UDP; `signing` is MAVLink 2 message signing.
"""
