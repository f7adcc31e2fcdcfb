"""A replay buffer as pure functions over device arrays.

The buffer is a ring: ``insert_index`` (a device scalar) says where the next row goes and
``size`` how many rows are valid. `add` writes a batch with one scatter at
``(insert_index + arange(n)) % capacity``, so an insert costs O(n), not a copy of the whole
buffer (Brax's queue rolls the full array on overflow). Donate the state at the top-level jit
and XLA updates it in place.

The stored pytree is whatever `init` is given an example of; the trainer stores `Transition`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import chex
import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transition:
    """One environment transition as the trainer stores it.

    ``termination`` (the MDP ended: no bootstrap) and ``truncation`` (the time limit cut the
    episode: bootstrap from ``next_obs``) are kept apart. ``next_obs`` is the true next
    observation, before any reset. ``ood`` says whether the next state is out of the
    training distribution; ``return_to_go`` holds the per-transition return estimate
    Z^pi(s, a) (DESIGN.md, "Returns and bins"; zeros until the abstraction fills it);
    ``uncertainty`` SeRO's u(s) of ``obs`` (zeros unless the method is sero).
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    termination: jax.Array
    truncation: jax.Array
    ood: jax.Array
    return_to_go: jax.Array
    uncertainty: jax.Array  # SeRO's u(obs) under the frozen original actor; 0 otherwise


def flatten_time(tree: Any) -> Any:
    """(T, n_envs, ...) -> (T * n_envs, ...) on every leaf: a collected chunk as buffer rows."""
    return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), tree)


@struct.dataclass
class BufferState:
    data: Any  # pytree, every leaf with a leading `capacity` axis
    insert_index: jax.Array  # int32 scalar: the row the next insert starts at
    size: jax.Array  # int32 scalar: number of valid rows (<= capacity)


@dataclasses.dataclass(frozen=True)
class ReplayBuffer:
    """Uniform ring buffer of fixed `capacity` (rows)."""

    capacity: int

    def __post_init__(self):
        if self.capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {self.capacity}")

    def init(self, example: Any) -> BufferState:
        """An empty buffer whose rows look like `example` (one unbatched item)."""
        data = jax.tree.map(lambda x: jnp.zeros((self.capacity,) + jnp.shape(x), jnp.asarray(x).dtype),
                            example)
        return BufferState(data, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))

    def add(self, state: BufferState, batch: Any) -> BufferState:
        """Writes the rows of `batch` (leading axis n <= capacity), overwriting the oldest."""
        leaves = jax.tree.leaves(batch)
        n = leaves[0].shape[0]
        if n > self.capacity:
            raise ValueError(f"cannot add {n} rows to a buffer of capacity {self.capacity}")
        chex.assert_trees_all_equal_structs(batch, state.data)
        jax.tree.map(lambda b, d: chex.assert_shape(b, (n,) + d.shape[1:]), batch, state.data)
        idx = (state.insert_index + jnp.arange(n, dtype=jnp.int32)) % self.capacity
        data = jax.tree.map(lambda d, b: d.at[idx].set(b.astype(d.dtype), unique_indices=True),
                            state.data, batch)
        return BufferState(data, (state.insert_index + n) % self.capacity,
                           jnp.minimum(state.size + n, self.capacity))

    def sample(self, state: BufferState, key: jax.Array, batch_size: int) -> Any:
        """`batch_size` rows drawn uniformly, with replacement, from the valid rows."""
        idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(state.size, 1))
        return jax.tree.map(lambda d: d[idx], state.data)

    def can_sample(self, state: BufferState, min_size: int = 1) -> jax.Array:
        return state.size >= min_size
