"""The anchor-sampling kernel and Eq. 2 against plain Python."""

import jax
import jax.numpy as jnp
import numpy as np

from srlar_jax import aux_reward


def test_sampled_anchors_lie_in_their_bins_uniformly():
    K, P, N = 5, 2, 4000
    bins = jnp.array([0, 1, 4, 4, 2, 4, 1, 0, 3, 3, 4, 2])
    valid = jnp.ones(12, bool).at[5].set(False)  # row 5 (bin 4) is not a candidate
    a = aux_reward.sample_anchors(jax.random.PRNGKey(0), bins, valid, K, P, N)
    assert a.positive.shape == (P, N) and a.negative.shape == (N,)
    b = np.asarray(bins)
    assert np.all(b[np.asarray(a.positive[0])] == 3) and np.all(b[np.asarray(a.positive[1])] == 4)
    assert 5 not in set(np.asarray(a.positive[1]).tolist())
    assert np.all(b[np.asarray(a.negative)] < 3)
    assert bool(a.positive_mask.all()) and bool(a.negative_mask)
    # Uniform within a bin: bin 4's valid rows are 2, 3, 10.
    freq = np.bincount(np.asarray(a.positive[1]), minlength=12)[[2, 3, 10]] / N
    np.testing.assert_allclose(freq, 1 / 3, atol=0.03)


def test_an_empty_bin_is_masked():
    bins = jnp.array([0, 0, 4, 4])
    a = aux_reward.sample_anchors(jax.random.PRNGKey(1), bins, jnp.ones(4, bool), 5, 2, 8)
    assert np.array_equal(np.asarray(a.positive_mask), [False, True])  # bin 3 is empty


def test_negatives_can_be_restricted_to_some_rows():
    # B- drawn only where negative_valid is set (the replay rows); B+ is unaffected.
    bins = jnp.array([0, 1, 0, 4, 1, 4, 2, 3])
    replay = jnp.arange(8) >= 4
    a = aux_reward.sample_anchors(jax.random.PRNGKey(2), bins, jnp.ones(8, bool), 5, 2, 500,
                                  negative_valid=replay)
    assert set(np.asarray(a.negative).tolist()) == {4, 6}  # bins 1 and 2 among rows 4-7
    assert set(np.asarray(a.positive[1]).tolist()) == {3, 5}  # bin 4 from every row
    none = aux_reward.sample_anchors(jax.random.PRNGKey(2), bins, jnp.ones(8, bool), 5, 2, 8,
                                     negative_valid=jnp.zeros(8, bool))
    assert not bool(none.negative_mask)


def test_reward_is_zero_where_b_plus_or_b_minus_is_empty():
    # Eq. 2 is undefined without anchors on one side: 0, not the clip maximum.
    dp, dm = jnp.asarray([0.0, 0.0]), jnp.asarray([3.0, 0.0])
    assert np.all(np.asarray(aux_reward.aux_reward(dp, dm, 1.0, 10.0)) == [10.0, 0.0])  # maskless
    bins = jnp.array([0, 1, 2, 2])  # K=5, P=2: bins 3 and 4 empty
    empty_pos = aux_reward.sample_anchors(jax.random.PRNGKey(3), bins, jnp.ones(4, bool), 5, 2, 4)
    assert not bool(jnp.any(empty_pos.positive_mask))
    assert np.all(np.asarray(aux_reward.aux_reward(dp, dm, 1.0, 10.0, anchors=empty_pos)) == 0.0)
    bins = jnp.array([3, 4, 4, 3])  # B- empty
    empty_neg = aux_reward.sample_anchors(jax.random.PRNGKey(3), bins, jnp.ones(4, bool), 5, 2, 4)
    assert not bool(empty_neg.negative_mask)
    r = aux_reward.aux_reward(jnp.asarray([2.0]), jnp.asarray([3.0]), 1.0, 10.0, anchors=empty_neg)
    assert float(r[0]) == 0.0
    both = aux_reward.sample_anchors(jax.random.PRNGKey(3), jnp.array([0, 4, 3]), jnp.ones(3, bool),
                                     5, 2, 4)
    r = aux_reward.aux_reward(jnp.asarray([2.0]), jnp.asarray([3.0]), 1.0, 10.0, anchors=both)
    np.testing.assert_allclose(r, 3.0 / (2.0 + 1e-6), rtol=1e-6)


def test_distance_sums_and_reward_match_a_python_loop():
    rng = np.random.default_rng(0)
    B, P, N, D = 5, 3, 4, 6
    phi, pos, neg = rng.normal(size=(B, D)), rng.normal(size=(P, N, D)), rng.normal(size=(N, D))
    pos_mask = np.array([True, False, True])
    dp, dm = aux_reward.distance_sums(*(jnp.asarray(x, jnp.float32) for x in (phi, pos)),
                                      jnp.asarray(pos_mask), jnp.asarray(neg, jnp.float32),
                                      jnp.asarray(True))
    r = aux_reward.aux_reward(dp, dm, alpha=2.0, max_reward=1e9)
    for i in range(B):
        ref_p = sum(np.linalg.norm(phi[i] - pos[p, n]) for p in range(P) if pos_mask[p]
                    for n in range(N))
        ref_m = sum(np.linalg.norm(phi[i] - neg[n]) for n in range(N))
        np.testing.assert_allclose(dp[i], ref_p, rtol=1e-5)
        np.testing.assert_allclose(dm[i], ref_m, rtol=1e-5)
        np.testing.assert_allclose(r[i], 2.0 * ref_m / (ref_p + 1e-6), rtol=1e-5)
    assert float(aux_reward.aux_reward(jnp.asarray(1.0), jnp.asarray(100.0), 1.0, 5.0)) == 5.0


def test_reward_is_larger_near_the_positive_anchors():
    rng = np.random.default_rng(1)
    unit = lambda x: x / np.linalg.norm(x, axis=-1, keepdims=True)
    c_pos, c_neg = unit(rng.normal(size=8)), unit(rng.normal(size=8))
    pos = unit(c_pos + 0.1 * rng.normal(size=(2, 16, 8)))
    neg = unit(c_neg + 0.1 * rng.normal(size=(16, 8)))
    near_pos = unit(c_pos + 0.1 * rng.normal(size=(10, 8)))
    near_neg = unit(c_neg + 0.1 * rng.normal(size=(10, 8)))
    f = lambda phi: aux_reward.aux_reward(*aux_reward.distance_sums(
        jnp.asarray(phi), jnp.asarray(pos), jnp.ones(2, bool), jnp.asarray(neg), jnp.asarray(True)),
        alpha=1.0, max_reward=100.0)
    assert float(jnp.min(f(near_pos))) > float(jnp.max(f(near_neg)))
