"""The companion-computer program: MAVLink link, EKF, depth, actor inference, offboard setpoints, logs."""
