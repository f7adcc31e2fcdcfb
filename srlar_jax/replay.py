"""A replay buffer as pure functions over device arrays.

The buffer is a ring: ``insert_index`` (a device scalar) says where the next row goes and
``size`` how many rows are valid. `add` writes a batch with one scatter at
``(insert_index + arange(n)) % capacity``, so an insert costs O(n), not a copy of the whole
buffer (Brax's queue rolls the full array on overflow). Donate the state at the top-level jit
and XLA updates it in place.

The stored pytree is whatever `init` is given an example of; the trainer stores `Transition`.

Data parallelism: with ``num_shards`` = S > 1 the ``capacity`` rows are S rings of
``capacity / S`` rows laid end to end, one per device when the leading axis is sharded over S
devices. ``add`` takes S equal row blocks (block d from device d's envs) and writes each into
its own ring, ``sample`` draws ``batch / S`` rows from each ring; so neither moves a row between
devices. ``insert_index`` is then the ring-local row and ``size`` the valid rows of all rings.
S = 1 is the plain ring above. `reshard` re-lays a buffer out for another S (resuming a run on
another device count).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import chex
import jax
import numpy as np
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transition:
    """One environment transition as the trainer stores it.

    ``termination`` (the MDP ended: no bootstrap) and ``truncation`` (the time limit cut the
    episode: bootstrap from ``next_obs``) are kept apart. ``next_obs`` is the true next
    observation, before any reset. ``ood`` says whether the next state is out of the
    training distribution (the env zeroes the reward of such a transition: the aux rewards
    replace it there); ``obs_ood`` whether the state of ``obs`` is (the states the KL of Eq. 3
    keeps to pi_pre are those with ``obs_ood == 0``); ``return_to_go`` holds the
    per-transition return estimate Z^pi(s, a) (DESIGN.md, "Returns and bins"; zeros until the
    abstraction fills it); ``uncertainty`` SeRO's u(s) of ``obs`` (zeros unless the method is
    sero).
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
    obs_ood: jax.Array  # whether the state of obs (not of next_obs) is out of distribution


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
    """Uniform ring buffer of fixed `capacity` (rows), split into `num_shards` rings."""

    capacity: int
    num_shards: int = 1

    def __post_init__(self):
        if self.capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {self.capacity}")
        if self.num_shards < 1 or self.capacity % self.num_shards:
            raise ValueError(f"num_shards ({self.num_shards}) must be >= 1 and divide the "
                             f"capacity ({self.capacity})")

    @property
    def shard_capacity(self) -> int:
        return self.capacity // self.num_shards

    def _split(self, x, what: str):
        """(n, ...) -> (S, n / S, ...): block d of the rows is ring d's."""
        if x.shape[0] % self.num_shards:
            raise ValueError(f"{what} of {x.shape[0]} rows does not split into "
                             f"{self.num_shards} shards")
        return x.reshape((self.num_shards, x.shape[0] // self.num_shards) + x.shape[1:])

    def init(self, example: Any) -> BufferState:
        """An empty buffer whose rows look like `example` (one unbatched item)."""
        data = jax.tree.map(lambda x: jnp.zeros((self.capacity,) + jnp.shape(x), jnp.asarray(x).dtype),
                            example)
        return BufferState(data, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))

    def add(self, state: BufferState, batch: Any) -> BufferState:
        """Writes the rows of `batch` (leading axis n <= capacity), overwriting the oldest;
        with S shards, block d of n / S rows goes to ring d."""
        leaves = jax.tree.leaves(batch)
        n = leaves[0].shape[0]
        if n > self.capacity:
            raise ValueError(f"cannot add {n} rows to a buffer of capacity {self.capacity}")
        chex.assert_trees_all_equal_structs(batch, state.data)
        jax.tree.map(lambda b, d: chex.assert_shape(b, (n,) + d.shape[1:]), batch, state.data)
        cap, m = self.shard_capacity, n // self.num_shards
        idx = (state.insert_index + jnp.arange(m, dtype=jnp.int32)) % cap

        def write(d, b):
            d, b = self._split(d, "the buffer"), self._split(b.astype(d.dtype), "an insert")
            d = jax.vmap(lambda ring, rows: ring.at[idx].set(rows, unique_indices=True))(d, b)
            return d.reshape((self.capacity,) + d.shape[2:])

        return BufferState(jax.tree.map(write, state.data, batch), (state.insert_index + m) % cap,
                           jnp.minimum(state.size + n, self.capacity))

    def sample(self, state: BufferState, key: jax.Array, batch_size: int,
               num_batches: int | None = None) -> Any:
        """`batch_size` rows drawn uniformly, with replacement, from the valid rows (with S
        shards: block d of batch_size / S rows from ring d). With `num_batches`, that many
        such batches at once, stacked on a leading axis (one draw of all their rows)."""
        s, n = self.num_shards, num_batches or 1
        if batch_size % s:
            raise ValueError(f"a batch of {batch_size} does not split into {s} shards")
        total = n * batch_size
        local = jnp.maximum(state.size // s, 1)
        idx = jax.random.randint(key, (total,), 0, local).reshape(s, total // s)

        def take(d):
            rows = jax.vmap(lambda ring, i: ring[i])(self._split(d, "the buffer"), idx)
            # (S, n * b/S) -> (n, S, b/S) -> (n, b): batch j holds b/S rows of every ring.
            rows = rows.reshape((s, n, batch_size // s) + d.shape[1:]).swapaxes(0, 1)
            rows = rows.reshape((n, batch_size) + d.shape[1:])
            return rows if num_batches is not None else rows[0]

        return jax.tree.map(take, state.data)

    def insert_rows(self, state: BufferState, steps: int, num_envs: int) -> jax.Array:
        """(steps, num_envs) rows the next `add` of `shard_rows` of a (steps, num_envs) chunk
        writes each transition to."""
        per = num_envs // self.num_shards
        env = jnp.arange(num_envs, dtype=jnp.int32)[None, :]
        t = jnp.arange(steps, dtype=jnp.int32)[:, None]
        local = (state.insert_index + t * per + env % per) % self.shard_capacity
        return (env // per) * self.shard_capacity + local

    def can_sample(self, state: BufferState, min_size: int = 1) -> jax.Array:
        return state.size >= min_size


def shard_rows(tree: Any, num_shards: int) -> Any:
    """A time-major chunk (T, n_envs, ...) as buffer rows for `num_shards` rings: block d
    holds the T steps of envs [d n/S, (d+1) n/S), the envs device d steps. S = 1 is
    `flatten_time`."""
    def f(x):
        t, n = x.shape[:2]
        x = x.reshape((t, num_shards, n // num_shards) + x.shape[2:])
        return jnp.swapaxes(x, 0, 1).reshape((t * n,) + x.shape[3:])

    return jax.tree.map(f, tree)


def reshard(state: BufferState, capacity: int, old_shards: int, new_shards: int) -> BufferState:
    """The rows of a buffer of `old_shards` rings re-laid out as `new_shards` rings (on the
    host, in NumPy). Rows keep their age order; the newest multiple of `new_shards` valid
    rows is kept (at most new_shards - 1 of the oldest are dropped)."""
    if old_shards == new_shards:
        return state
    cap_old, cap_new = capacity // old_shards, capacity // new_shards
    size, idx = int(state.size), int(state.insert_index)
    local = size // old_shards
    # Ring-local positions in age order (oldest first), the same for every old ring.
    order = (np.arange(idx - local, idx) % cap_old) if local == cap_old else np.arange(local)
    keep = (local * old_shards) // new_shards * new_shards
    t_new = keep // new_shards

    def f(d):
        d = np.asarray(d)
        rings = d.reshape((old_shards, cap_old) + d.shape[1:])[:, order]  # (S_old, local, ...)
        # Age order across rings: step t of every ring, then step t + 1.
        rows = np.swapaxes(rings, 0, 1).reshape((local * old_shards,) + d.shape[1:])
        rows = rows[rows.shape[0] - keep:]
        new = np.zeros((new_shards, cap_new) + d.shape[1:], d.dtype)
        new[:, :t_new] = np.swapaxes(rows.reshape((t_new, new_shards) + d.shape[1:]), 0, 1)
        return new.reshape((capacity,) + d.shape[1:])

    return BufferState(jax.tree.map(f, state.data), np.asarray(t_new % cap_new, np.int32),
                       np.asarray(keep, np.int32))
