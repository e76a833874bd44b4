"""The world of snakefly: missions, exact geometry, the depth renderer, metrics and the SITL vehicle.

Nothing here imports from `policy` or `bridge`: dependencies flow sim <- policy <- bridge.
"""
