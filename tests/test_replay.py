"""Replay buffer against a plain Python reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from srlar_jax.replay import ReplayBuffer


def _example():
    return {"obs": jnp.zeros(3), "flag": jnp.zeros((), jnp.int32)}


def test_wraparound_matches_a_python_ring():
    cap = 7
    buf = ReplayBuffer(cap)
    state = buf.init(_example())
    add = jax.jit(buf.add)
    ref_rows, ref_pos = [None] * cap, 0
    counter = 0
    for n in [3, 2, 4, 7, 1, 5]:
        rows = np.arange(counter, counter + n)
        counter += n
        batch = {"obs": jnp.asarray(np.stack([rows, rows * 2, -rows], 1), jnp.float32),
                 "flag": jnp.asarray(rows % 2, jnp.int32)}
        state = add(state, batch)
        for r in rows:  # the reference: one row at a time
            ref_rows[ref_pos] = r
            ref_pos = (ref_pos + 1) % cap
        valid = [r for r in ref_rows if r is not None]
        assert int(state.size) == len(valid)
        assert int(state.insert_index) == ref_pos
        for i, r in enumerate(ref_rows):
            if r is not None:
                np.testing.assert_array_equal(state.data["obs"][i], [r, 2 * r, -r])
                assert int(state.data["flag"][i]) == r % 2


def test_sample_draws_only_valid_rows_uniformly():
    buf = ReplayBuffer(100)
    state = buf.init(_example())
    rows = jnp.arange(10, dtype=jnp.float32)
    state = buf.add(state, {"obs": jnp.stack([rows] * 3, 1), "flag": jnp.arange(10)})
    batch = jax.jit(buf.sample, static_argnums=2)(state, jax.random.PRNGKey(0), 20000)
    drawn = np.asarray(batch["obs"][:, 0]).astype(int)
    assert set(drawn) == set(range(10))  # never an unwritten (zero-padded) row beyond 10
    np.testing.assert_array_equal(batch["obs"][:, 0], batch["flag"])  # rows stay whole
    freq = np.bincount(drawn, minlength=10) / len(drawn)
    np.testing.assert_allclose(freq, 0.1, atol=0.015)


def test_add_checks_shapes_and_capacity():
    buf = ReplayBuffer(4)
    state = buf.init(_example())
    with pytest.raises(AssertionError):
        buf.add(state, {"obs": jnp.zeros((2, 5)), "flag": jnp.zeros(2, jnp.int32)})
    with pytest.raises(ValueError, match="capacity 4"):
        buf.add(state, {"obs": jnp.zeros((5, 3)), "flag": jnp.zeros(5, jnp.int32)})
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(0)
