"""The vehicle on the wire: the SITL's MAVLink 2 endpoint, message signing, PX4's MAVLink vocabulary.

`px4` holds the numbers PX4 speaks (custom modes, setpoint type masks) for the SITL and the bridge alike;
`signing` is MAVLink 2 message signing. `endpoint` makes an autopilot look like a PX4 quadrotor over UDP,
as PX4's mavlink module does, from one module per idea:

* `instance`: one MAVLink instance (PX4: one per `mavlink start`), a UDP link; PX4 SITL's port layout;
* `streams`: PX4's default stream rates and their schedule; `telemetry`: the message builders;
* `command_protocol`, `mission_protocol`, `param_protocol`: the Command, Mission and Parameter microservices;
* `framing`: the fast frame packer of the high-rate streams; `identity`: who the vehicle is.
"""
