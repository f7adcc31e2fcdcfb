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


@pytest.mark.parametrize("shards", [2, 3])
def test_sharded_rings_match_separate_python_rings(shards):
    """S shards behave as S independent rings, block d of every insert going to ring d."""
    cap = 4 * shards
    buf = ReplayBuffer(cap, num_shards=shards)
    state = buf.init(_example())
    add = jax.jit(buf.add)
    rings = [[None] * 4 for _ in range(shards)]
    pos = 0
    counter = 0
    for m in [1, 3, 2, 4, 1]:  # rows per shard
        rows = np.arange(counter, counter + m * shards)
        counter += m * shards
        state = add(state, {"obs": jnp.asarray(np.stack([rows, rows, rows], 1), jnp.float32),
                            "flag": jnp.asarray(rows, jnp.int32)})
        for d in range(shards):
            for j, r in enumerate(rows[d * m:(d + 1) * m]):
                rings[d][(pos + j) % 4] = r
        pos = (pos + m) % 4
        assert int(state.insert_index) == pos
        assert int(state.size) == sum(r is not None for ring in rings for r in ring)
        for d, ring in enumerate(rings):
            for i, r in enumerate(ring):
                if r is not None:
                    assert int(state.data["flag"][d * 4 + i]) == r
    # Sampling: block d of the batch comes from ring d only.
    batch = buf.sample(state, jax.random.PRNGKey(1), 600)
    got = np.asarray(batch["flag"]).reshape(shards, -1)
    for d, ring in enumerate(rings):
        assert set(got[d]) == set(ring)
    # Several batches at once: the same layout in every batch, and the same draws as one call
    # of all their rows would give (batch j = rows [j b/S, (j+1) b/S) of each ring's block).
    many = buf.sample(state, jax.random.PRNGKey(2), 60 * shards, num_batches=5)
    assert many["flag"].shape == (5, 60 * shards) and many["obs"].shape == (5, 60 * shards, 3)
    flat = np.asarray(buf.sample(state, jax.random.PRNGKey(2), 300 * shards)["flag"])
    flat = flat.reshape(shards, 5, 60).swapaxes(0, 1).reshape(5, -1)
    np.testing.assert_array_equal(many["flag"], flat)
    for j in range(5):
        blocks = np.asarray(many["flag"][j]).reshape(shards, -1)
        for d, ring in enumerate(rings):
            assert set(blocks[d]) <= set(ring)


def test_sharded_sampling_only_draws_valid_rows():
    buf = ReplayBuffer(40, num_shards=4)
    state = buf.add(buf.init(_example()), {"obs": jnp.zeros((8, 3)), "flag": jnp.arange(8) + 1})
    flags = np.asarray(buf.sample(state, jax.random.PRNGKey(0), 4000)["flag"])
    assert set(flags) == set(range(1, 9))  # never an unwritten row (flag 0)
    with pytest.raises(ValueError, match="split into 4 shards"):
        buf.sample(state, jax.random.PRNGKey(0), 6)
    with pytest.raises(ValueError, match="divide the capacity"):
        ReplayBuffer(10, num_shards=4)


def test_shard_rows_puts_each_shards_envs_in_its_block():
    from srlar_jax.replay import flatten_time, shard_rows

    t, n, s = 3, 6, 2
    x = jnp.arange(t * n).reshape(t, n)  # value = step * n + env
    rows = np.asarray(shard_rows(x, s)).reshape(s, -1)
    for d in range(s):
        envs = {int(v) % n for v in rows[d]}
        assert envs == set(range(d * n // s, (d + 1) * n // s))
    np.testing.assert_array_equal(shard_rows(x, 1), flatten_time(x))


@pytest.mark.parametrize("old,new,adds", [(4, 2, 3), (2, 4, 3), (4, 2, 9), (2, 3, 7), (1, 4, 2)])
def test_reshard_keeps_the_newest_rows_in_age_order(old, new, adds):
    from srlar_jax.replay import reshard

    cap = 24
    a, b = ReplayBuffer(cap, old), ReplayBuffer(cap, new)
    state = a.init(_example())
    per_add = old * 2
    for i in range(adds):
        rows = np.arange(i * per_add, (i + 1) * per_add)
        state = a.add(state, {"obs": jnp.zeros((per_add, 3)), "flag": jnp.asarray(rows, jnp.int32)})
    # Reference age of each valid row: the add it came in, then the step within its block.
    moved = reshard(jax.device_get(state), cap, old, new)
    assert int(moved.size) % new == 0 and int(moved.size) > int(state.size) - new
    # Carry on adding to the new layout: it behaves as a ring of `new` shards, and every
    # sampled row is a row that was written (flag 0 only appears if it was row 0 itself).
    moved = jax.tree.map(jnp.asarray, moved)
    rings = np.asarray(moved.data["flag"]).reshape(new, cap // new)
    local = int(moved.size) // new
    kept = rings[:, :local]
    # Rows kept are the newest ones: all old valid rows with the largest flags.
    valid_old = sorted(int(f) for f in np.asarray(state.data["flag"])[:])[-int(state.size):]
    assert sorted(kept.ravel().tolist()) == valid_old[len(valid_old) - kept.size:]
    # Age order within each new ring: non-decreasing add index.
    assert np.all(np.diff(kept // per_add, axis=1) >= 0)
    nxt = b.add(moved, {"obs": jnp.zeros((new, 3)), "flag": jnp.full((new,), 999, jnp.int32)})
    assert int(nxt.size) == min(int(moved.size) + new, cap)
    assert np.all(np.asarray(nxt.data["flag"]).reshape(new, -1)[:, int(moved.insert_index)] == 999)


@pytest.mark.parametrize("shards", [1, 2])
def test_insert_rows_name_where_add_writes_each_transition(shards):
    from srlar_jax.replay import ReplayBuffer, shard_rows

    buf = ReplayBuffer(12, shards)
    state = buf.init({"x": jnp.zeros(())})
    for start in range(3):  # a wrap around the ring on the last insert
        chunk = {"x": jnp.arange(2 * 4, dtype=jnp.float32).reshape(2, 4) + 100 * start}
        rows = buf.insert_rows(state, 2, 4)
        state = buf.add(state, shard_rows(chunk, shards))
        np.testing.assert_array_equal(np.asarray(state.data["x"])[np.asarray(rows)],
                                      np.asarray(chunk["x"]))
