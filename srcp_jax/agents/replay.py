"""Replay buffers holding `Transition`s.

* `ReplayBuffer` (device-resident, pure): `replay_init(capacity, example)`, `replay_insert(buf,
  batch)`, `replay_sample(buf, rng, batch_size)`. A flax pytree whose only static field is the
  capacity, so it works under `jit`, under `vmap` (one buffer per seed) and round-trips through
  orbax. The capacity is always explicit: memory is capacity * (2 * obs + action + 3) * 4 bytes,
  ~96 MB for 100k transitions of the paper's MDP (112 + 112 + 14 + 3 floats).
* `HostReplay` (numpy, mutable): the same ring for the single-env online loop, with
  `add`/`sample`/`save`/`load` and `to_device()`.

Termination and truncation are stored separately: `terminal` (safety abort, no bootstrap) and
`truncated` (end of the reference trajectory, bootstrap from `next_obs`, which must be the true
last observation, never a reset observation). Flags are float32 0/1.
"""

from __future__ import annotations

import numpy as np
import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transition:
    obs: jax.Array  # (..., obs_size)
    action_u: jax.Array  # (..., action_size), the policy's action in [0, 1]
    reward: jax.Array  # (...,) unscaled MDP reward
    next_obs: jax.Array  # (..., obs_size)
    terminal: jax.Array  # (...,) 1.0 where the episode was aborted (no bootstrap)
    truncated: jax.Array  # (...,) 1.0 where the trajectory ended (bootstrap)


def example_transition(obs_size: int, action_size: int) -> Transition:
    """An unbatched all-zero float32 Transition (the layout `replay_init` expects)."""
    f = jnp.float32
    return Transition(
        obs=jnp.zeros((obs_size,), f),
        action_u=jnp.zeros((action_size,), f),
        reward=jnp.zeros((), f),
        next_obs=jnp.zeros((obs_size,), f),
        terminal=jnp.zeros((), f),
        truncated=jnp.zeros((), f),
    )


class ReplayBuffer(struct.PyTreeNode):
    data: Transition  # every leaf has a leading axis of length `capacity`
    insert_pos: jax.Array  # int32 (), next slot to write
    size: jax.Array  # int32 (), number of filled slots (<= capacity)
    capacity: int = struct.field(pytree_node=False)


def replay_init(capacity: int, example: Transition) -> ReplayBuffer:
    """Empty buffer with `capacity` slots shaped like the unbatched `example` transition."""
    if capacity <= 0:
        raise ValueError(f"capacity must be positive, got {capacity}")
    data = jax.tree.map(lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype), example)
    zero = jnp.zeros((), jnp.int32)
    return ReplayBuffer(data=data, insert_pos=zero, size=zero, capacity=capacity)


def replay_insert(buf: ReplayBuffer, batch: Transition) -> ReplayBuffer:
    """Write a batch (leading axis n <= capacity) into the ring; the oldest entries are overwritten."""
    n = jax.tree.leaves(batch)[0].shape[0]
    if n > buf.capacity:
        raise ValueError(f"cannot insert {n} transitions into a buffer of capacity {buf.capacity}")
    idx = (buf.insert_pos + jnp.arange(n, dtype=jnp.int32)) % buf.capacity
    data = jax.tree.map(lambda d, x: d.at[idx].set(x.astype(d.dtype)), buf.data, batch)
    return buf.replace(
        data=data,
        insert_pos=(buf.insert_pos + n) % buf.capacity,
        size=jnp.minimum(buf.size + n, buf.capacity),
    )


def replay_sample(buf: ReplayBuffer, rng: jax.Array, batch_size: int) -> Transition:
    """Uniform sample with replacement over the filled slots. An empty buffer yields slot 0."""
    idx = jax.random.randint(rng, (batch_size,), 0, jnp.maximum(buf.size, 1))
    return jax.tree.map(lambda d: d[idx], buf.data)


class HostReplay:
    """Numpy ring buffer for the single-environment online loop (same fields as `Transition`)."""

    _FIELDS = ("obs", "action_u", "reward", "next_obs", "terminal", "truncated")

    def __init__(self, capacity: int, obs_size: int, action_size: int):
        if capacity <= 0:
            raise ValueError(f"capacity must be positive, got {capacity}")
        self.capacity = int(capacity)
        f = np.float32
        self.data = {
            "obs": np.zeros((capacity, obs_size), f),
            "action_u": np.zeros((capacity, action_size), f),
            "reward": np.zeros((capacity,), f),
            "next_obs": np.zeros((capacity, obs_size), f),
            "terminal": np.zeros((capacity,), f),
            "truncated": np.zeros((capacity,), f),
        }
        self.insert_pos = 0
        self.size = 0

    def __len__(self):
        return self.size

    def add(self, transition: Transition) -> None:
        """Add one transition (unbatched leaves) or a batch (leading axis)."""
        obs = np.asarray(transition.obs)
        batched = obs.ndim == 2
        n = obs.shape[0] if batched else 1
        if n > self.capacity:
            raise ValueError(f"cannot add {n} transitions to a buffer of capacity {self.capacity}")
        idx = (self.insert_pos + np.arange(n)) % self.capacity
        for name in self._FIELDS:
            value = np.asarray(getattr(transition, name), np.float32)
            self.data[name][idx] = value if batched else value[None]
        self.insert_pos = (self.insert_pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, rng: np.random.Generator, batch_size: int) -> Transition:
        if self.size == 0:
            raise ValueError("cannot sample from an empty buffer")
        idx = rng.integers(0, self.size, size=batch_size)
        return Transition(**{name: self.data[name][idx] for name in self._FIELDS})

    def save(self, path) -> None:
        np.savez(path, insert_pos=self.insert_pos, size=self.size, capacity=self.capacity, **self.data)

    @classmethod
    def load(cls, path) -> "HostReplay":
        with np.load(path) as f:
            buf = cls(int(f["capacity"]), f["obs"].shape[1], f["action_u"].shape[1])
            for name in cls._FIELDS:
                buf.data[name][...] = f[name]
            buf.insert_pos, buf.size = int(f["insert_pos"]), int(f["size"])
        return buf

    def to_device(self) -> ReplayBuffer:
        """The same contents as a device `ReplayBuffer` (same slots, positions and capacity)."""
        data = Transition(**{name: jnp.asarray(self.data[name]) for name in self._FIELDS})
        return ReplayBuffer(
            data=data,
            insert_pos=jnp.asarray(self.insert_pos, jnp.int32),
            size=jnp.asarray(self.size, jnp.int32),
            capacity=self.capacity,
        )
