"""A replay buffer that stores each observation once: depth as uint8, the next observation by index.

Slot i holds an observation; a transition stored at slot i has its next observation in slot i + 1
(modulo the capacity). Within an episode the next observation of one step is the observation of the
following step, so it is written once. At an episode's end (terminated or truncated) the final next
observation takes a slot of its own that starts no transition, and the next episode starts in the slot
after it. So N transitions take N + (number of episodes) slots instead of 2 N.

numpy only: the training loop turns a `Batch` into tensors.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Observation = Mapping[str, np.ndarray]
"""{"depth": uint8 (k, H, W), "velocity": float32 (velocity_dim,), "target": float32 (target_dim,)}."""


@dataclass(frozen=True)
class Batch:
    """A sample of transitions, each array with the batch as its first axis."""

    depth: NDArray[np.uint8]
    velocity: NDArray[np.float32]
    target: NDArray[np.float32]
    action: NDArray[np.float32]
    reward: NDArray[np.float32]
    next_depth: NDArray[np.uint8]
    next_velocity: NDArray[np.float32]
    next_target: NDArray[np.float32]
    terminated: NDArray[np.float32]
    """1.0 where the episode ended in a terminal state (no bootstrap); a time-out (truncation) is 0.0."""


class ReplayBuffer:
    """Ring buffer of transitions (s, a, r, s', terminated) with uint8 depth stacks."""

    def __init__(self, capacity: int, depth_shape: tuple[int, int, int], velocity_dim: int, target_dim: int,
                 action_dim: int = 2, seed: int = 0) -> None:
        if capacity < 2:
            raise ValueError(f"ReplayBuffer: capacity = {capacity!r} must be >= 2 slots")
        self.capacity = capacity
        self.depth_shape = tuple(depth_shape)
        self._depth = np.zeros((capacity, *depth_shape), dtype=np.uint8)
        self._velocity = np.zeros((capacity, velocity_dim), dtype=np.float32)
        self._target = np.zeros((capacity, target_dim), dtype=np.float32)
        self._action = np.zeros((capacity, action_dim), dtype=np.float32)
        self._reward = np.zeros(capacity, dtype=np.float32)
        self._terminated = np.zeros(capacity, dtype=np.float32)
        self._starts_transition = np.zeros(capacity, dtype=bool)
        self._pos = 0  # slot of the next observation to write (or holding the pending next observation)
        self._episode_open = False  # slot _pos holds the last step's next observation, this step's obs
        self._rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        """Number of transitions that can be sampled."""
        return int(self._starts_transition.sum())

    def _write_obs(self, slot: int, obs: Observation) -> None:
        depth = obs["depth"]
        if depth.dtype != np.uint8 or depth.shape != self.depth_shape:
            raise ValueError(f"ReplayBuffer: observation 'depth' must be uint8 {self.depth_shape}, got "
                             f"{depth.dtype} {depth.shape}")
        self._depth[slot] = depth
        self._velocity[slot] = obs["velocity"]
        self._target[slot] = obs["target"]
        # Overwriting slot's observation invalidates the old transition that started there.
        self._starts_transition[slot] = False

    def _slot_equals(self, slot: int, obs: Observation) -> bool:
        return (np.array_equal(self._depth[slot], obs["depth"])
                and np.array_equal(self._velocity[slot], np.asarray(obs["velocity"], dtype=np.float32))
                and np.array_equal(self._target[slot], np.asarray(obs["target"], dtype=np.float32)))

    def add(self, obs: Observation, action: np.ndarray, reward: float, next_obs: Observation, terminated: bool,
            truncated: bool) -> None:
        """Store one transition, in the order the env produced them.

        Within an episode, `obs` must equal the previous call's `next_obs` (it is not stored again; a
        mismatch raises, since it would silently pair wrong observations). After a call with terminated or
        truncated, the next call starts a new episode.
        """
        if self._episode_open:
            if not self._slot_equals(self._pos, obs):
                raise ValueError("ReplayBuffer.add: obs differs from the previous transition's next_obs, but "
                                 "that episode did not end; pass terminated or truncated at episode ends")
        else:
            self._write_obs(self._pos, obs)
        slot = self._pos
        nxt = (slot + 1) % self.capacity
        self._write_obs(nxt, next_obs)
        self._action[slot] = action
        self._reward[slot] = reward
        self._terminated[slot] = float(terminated)
        self._starts_transition[slot] = True
        if terminated or truncated:
            # The final observation keeps its slot; the next episode starts after it.
            self._pos = (nxt + 1) % self.capacity
            self._episode_open = False
        else:
            self._pos = nxt
            self._episode_open = True

    def sample(self, batch_size: int) -> Batch:
        """Uniformly random transitions (with replacement), from the buffer's own seeded generator."""
        n_valid = len(self)
        if n_valid == 0:
            raise ValueError("ReplayBuffer.sample: the buffer holds no transition yet")
        valid = np.flatnonzero(self._starts_transition)
        idx = valid[self._rng.integers(0, n_valid, size=batch_size)]
        nxt = (idx + 1) % self.capacity
        return Batch(depth=self._depth[idx], velocity=self._velocity[idx], target=self._target[idx],
                     action=self._action[idx], reward=self._reward[idx], next_depth=self._depth[nxt],
                     next_velocity=self._velocity[nxt], next_target=self._target[nxt],
                     terminated=self._terminated[idx])

    @property
    def nbytes(self) -> int:
        """Memory held by the stored arrays, bytes."""
        return sum(a.nbytes for a in (self._depth, self._velocity, self._target, self._action, self._reward,
                                      self._terminated, self._starts_transition))
