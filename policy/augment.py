"""Mirror augmentation: a transition reflected across the route's axis is another valid transition.

The scenes, the vehicle and the rewards have no preferred side: reflecting the world across the route
frame's x axis (y -> -y) maps every flight onto a flight just as possible, with the same reward
(R_margin, R_towards, R_smooth, R_f and the terminal rewards depend on distances, cosines and |y| only).
In the observation the reflection

    depth     flips left-right (the pixel grid is symmetric about the optical axis, the camera sits on
              the body's centreline and faces along the route)
    velocity  negates its y components (route frame: x along the route, y to its left; the previous
              setpoint's too, where the action pipeline adds it)
    target    negates its y component ('unit_vector'); the 'distance' encoding is unchanged

and the action (a_x, a_y) negates a_y. Training on both a transition and its mirror teaches the actor
the symmetry it otherwise learns only from the sides its episodes happened to visit (an actor trained
without it flew ts3 at 60 % and ts3 mirrored at 29 %).

numpy only, on a `Batch` from the replay buffer; nothing here changes what the buffer stores.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from policy.replay import Batch

ROUTE_Y = 1
"""Index of the route frame's y component in the velocity, the unit-vector target and the action."""


def _negate_y(values: NDArray[np.float32], rows: NDArray[np.bool_]) -> NDArray[np.float32]:
    out = values.copy()
    out[rows, ROUTE_Y] = -out[rows, ROUTE_Y]
    return out


def _negate_velocity_y(values: NDArray[np.float32], rows: NDArray[np.bool_]) -> NDArray[np.float32]:
    """The velocity term holds route-frame (x, y) pairs (the estimate's, then the previous setpoint's)."""
    out = values.copy()
    if values.shape[1] % 2:
        raise ValueError(f"mirror_rows: a velocity term of {values.shape[1]} components is not (x, y) pairs")
    y_columns = slice(ROUTE_Y, None, 2)
    out[rows, y_columns] = -out[rows, y_columns]
    return out


def mirror_rows(batch: Batch, rows: NDArray[np.bool_]) -> Batch:
    """`batch` with the transitions where `rows` is True reflected across the route's axis (y -> -y).

    Depth stacks (B, k, H, W) flip along W; velocity, action and a 2-component (unit vector) target
    negate their y; a 1-component (distance) target is unchanged. Reward and termination are the same
    for a transition and its mirror. Returns new arrays; `batch` is left as it was.
    """
    rows = np.asarray(rows, dtype=bool)
    if rows.shape != (batch.reward.shape[0],):
        raise ValueError(f"mirror_rows: rows must be a bool mask of shape ({batch.reward.shape[0]},), "
                         f"got shape {rows.shape}")

    def flip_depth(depth: NDArray[np.uint8]) -> NDArray[np.uint8]:
        out = depth.copy()
        out[rows] = depth[rows][..., ::-1]
        return out

    def mirror_target(target: NDArray[np.float32]) -> NDArray[np.float32]:
        return _negate_y(target, rows) if target.shape[1] > ROUTE_Y else target.copy()

    return Batch(depth=flip_depth(batch.depth), velocity=_negate_velocity_y(batch.velocity, rows),
                 target=mirror_target(batch.target), action=_negate_y(batch.action, rows),
                 reward=batch.reward.copy(), next_depth=flip_depth(batch.next_depth),
                 next_velocity=_negate_velocity_y(batch.next_velocity, rows),
                 next_target=mirror_target(batch.next_target),
                 terminated=batch.terminated.copy())
