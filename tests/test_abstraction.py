"""Returns-to-go, bins, labels and Eq. 1 against plain Python; the encoder on a toy task."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from srlar_jax import abstraction, networks


def _rtg_reference(r, term, trunc, v, gamma):
    T, N = r.shape
    z = np.zeros((T, N))
    for n in range(N):
        for t in reversed(range(T)):
            nxt = v[t, n] if (t == T - 1 or trunc[t, n]) else z[t + 1, n]
            z[t, n] = r[t, n] + gamma * (1 - term[t, n]) * nxt
    return z


def test_returns_to_go_match_a_python_loop():
    rng = np.random.default_rng(0)
    T, N = 13, 6
    r = rng.normal(size=(T, N))
    term = (rng.uniform(size=(T, N)) < 0.15).astype(float)
    trunc = ((rng.uniform(size=(T, N)) < 0.15) & (term == 0)).astype(float)
    v = rng.normal(size=(T, N)) * 10
    z = abstraction.returns_to_go(*(jnp.asarray(x, jnp.float32) for x in (r, term, trunc, v)), 0.9)
    np.testing.assert_allclose(z, _rtg_reference(r, term, trunc, v, 0.9), rtol=1e-5, atol=1e-4)
    # A chunk with no cut is a plain discounted sum plus the discounted bootstrap.
    z1 = abstraction.returns_to_go(jnp.ones((3, 1)), jnp.zeros((3, 1)), jnp.zeros((3, 1)),
                                   jnp.full((3, 1), 5.0), 0.5)
    np.testing.assert_allclose(z1[:, 0], [1 + 0.5 + 0.25 + 0.125 * 5, 1 + 0.5 + 0.25 * 5, 1 + 0.5 * 5])


def test_bins_and_labels_match_a_python_loop():
    rng = np.random.default_rng(1)
    z = rng.uniform(-3, 9, size=200)
    rr = abstraction.ReturnRange.init().update(jnp.asarray(z[:150], jnp.float32))
    K = 7
    bins = np.asarray(abstraction.bin_index(jnp.asarray(z, jnp.float32), rr.r_min, rr.r_max, K))
    lo, hi = z[:150].min(), z[:150].max()
    for x, b in zip(z, bins):
        ref = int(np.floor((x - lo) / ((hi - lo) / K)))
        assert b == min(max(ref, 0), K - 1)
    pos = np.asarray(abstraction.is_positive(jnp.asarray(bins), K, 2))
    assert np.array_equal(pos, bins >= 5)
    y = np.asarray(abstraction.pair_labels(jnp.asarray(bins[:100]), jnp.asarray(bins[100:])))
    assert np.array_equal(y, [float(a != b) for a, b in zip(bins[:100], bins[100:])])
    # An empty or single-point range puts everything in bin 0.
    empty = abstraction.ReturnRange.init()
    assert np.all(abstraction.bin_index(jnp.asarray(z), empty.r_min, empty.r_max, K) == 0)


def test_positive_edge_is_where_bin_index_starts_b_plus():
    rng = np.random.default_rng(3)
    for _ in range(20):
        r_min = rng.uniform(-2000, 0)
        r_max = r_min + rng.uniform(1, 2000)
        K = int(rng.integers(2, 12))
        P = int(rng.integers(1, K))
        edge = float(abstraction.positive_edge(r_min, r_max, K, P))
        eps = 1e-3 * (r_max - r_min)
        z = jnp.asarray([edge - eps, edge + eps])
        pos = np.asarray(abstraction.is_positive(abstraction.bin_index(z, r_min, r_max, K), K, P))
        assert pos.tolist() == [False, True], (r_min, r_max, K, P, edge)


def test_contrastive_loss_matches_a_python_loop():
    enc, disc = networks.Encoder(4, (8,)), networks.Discriminator((8,))
    k = jax.random.split(jax.random.PRNGKey(0), 4)
    obs = jax.random.normal(k[0], (10, 3))
    act = jax.random.normal(k[1], (10, 2))
    params = {"encoder": enc.init(k[2], obs, act),
              "discriminator": disc.init(k[3], jnp.zeros((1, 4)), jnp.zeros((1, 4)))}
    bins1 = jnp.array([0, 1, 2, 2, 3, 3, 1, 0, 3, 2])
    bins2 = jnp.array([0, 2, 2, 3, 3, 1, 1, 3, 0, 3])
    pos1, pos2 = bins1 >= 2, bins2 >= 2
    loss_fn = abstraction.make_contrastive_loss(enc, disc, lambda1=0.3, lambda2=0.7)
    total, _ = loss_fn(params, obs, act, obs[::-1], act[::-1], bins1, bins2, pos1, pos2)
    phi1 = np.asarray(enc.apply(params["encoder"], obs, act))
    phi2 = np.asarray(enc.apply(params["encoder"], obs[::-1], act[::-1]))
    w = np.asarray(disc.apply(params["discriminator"], phi1, phi2))
    sq, pull, push = [], [], []
    for i in range(10):
        y = float(bins1[i] != bins2[i])
        sq.append((w[i] - y) ** 2)
        d = np.linalg.norm(phi1[i] - phi2[i])
        if pos1[i] and pos2[i]:
            pull.append(d)
        elif pos1[i] != pos2[i]:
            push.append(d)
    ref = np.mean(sq) + 0.3 * np.mean(pull) - 0.7 * np.mean(push)
    np.testing.assert_allclose(total, ref, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("dis", ["euclidean", "cosine"])
def test_permuted_loss_equals_the_pair_loss_in_value_and_gradient(dis):
    # Encoding the rows once and permuting the embeddings is the same loss as encoding the
    # permuted rows again; its embeddings are the encoder's.
    enc, disc = networks.Encoder(4, (8,)), networks.Discriminator((8,))
    k = jax.random.split(jax.random.PRNGKey(3), 5)
    obs, act = jax.random.normal(k[0], (12, 3)), jax.random.normal(k[1], (12, 2))
    params = {"encoder": enc.init(k[2], obs, act),
              "discriminator": disc.init(k[3], jnp.zeros((1, 4)), jnp.zeros((1, 4)))}
    bins = jnp.array([0, 1, 2, 2, 3, 3, 1, 0, 3, 2, 1, 3])
    pos = bins >= 2
    perm = jax.random.permutation(k[4], 12)
    pair = abstraction.make_contrastive_loss(enc, disc, 0.3, 0.7, dis)
    shared = abstraction.make_permuted_contrastive_loss(enc, disc, 0.3, 0.7, dis)
    (v1, m1), g1 = jax.value_and_grad(pair, has_aux=True)(
        params, obs, act, obs[perm], act[perm], bins, bins[perm], pos, pos[perm])
    (v2, (m2, phi)), g2 = jax.value_and_grad(shared, has_aux=True)(params, obs, act, perm, bins, pos)
    np.testing.assert_allclose(v2, v1, rtol=1e-6, atol=1e-7)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6), m2, m1)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6), g2, g1)
    np.testing.assert_allclose(phi, enc.apply(params["encoder"], obs, act), rtol=1e-6, atol=1e-7)


def test_encoder_separates_two_groups_with_different_returns():
    # Toy data: two clusters of (s, a) with returns near 1 and near 9 (bins 0 and 1 of K=2;
    # B+ = the top bin). After training, within-group distances < between-group distances and
    # w predicts "different bins" well above chance.
    rng = np.random.default_rng(2)
    n = 256
    centres = rng.normal(size=(2, 5)) * 0.6
    group = rng.integers(0, 2, size=n)
    sa = centres[group] + 0.5 * rng.normal(size=(n, 5))
    z = np.where(group == 1, 9.0, 1.0) + 0.3 * rng.normal(size=n)
    obs, act = jnp.asarray(sa[:, :3], jnp.float32), jnp.asarray(sa[:, 3:], jnp.float32)
    bins = abstraction.bin_index(jnp.asarray(z, jnp.float32), jnp.min(z), jnp.max(z), 2)
    pos = abstraction.is_positive(bins, 2, 1)
    enc, disc = networks.Encoder(8, (32, 32)), networks.Discriminator((32,))
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(0), 3)
    params = {"encoder": enc.init(k1, obs, act),
              "discriminator": disc.init(k2, jnp.zeros((1, 8)), jnp.zeros((1, 8)))}
    loss_fn = abstraction.make_contrastive_loss(enc, disc, lambda1=0.5, lambda2=0.5)
    opt = optax.adam(3e-3)

    @jax.jit
    def train(params, key):
        def step(carry, k):
            params, opt_state = carry
            perm = jax.random.permutation(k, n)
            grads, m = jax.grad(loss_fn, has_aux=True)(
                params, obs, act, obs[perm], act[perm], bins, bins[perm], pos, pos[perm])
            upd, opt_state = opt.update(grads, opt_state)
            return (optax.apply_updates(params, upd), opt_state), m["encoder/w_accuracy"]
        (params, _), acc = jax.lax.scan(step, (params, opt.init(params)), jax.random.split(key, 400))
        return params, acc

    params, acc = train(params, k3)
    phi = np.asarray(enc.apply(params["encoder"], obs, act))
    d = np.linalg.norm(phi[:, None] - phi[None], axis=-1)
    same = group[:, None] == group[None]
    off_diag = ~np.eye(n, dtype=bool)
    assert d[same & off_diag].mean() < 0.5 * d[~same].mean()
    # Held-out pairs: w predicts y well above chance (0.5).
    perm = rng.permutation(n)
    w = np.asarray(disc.apply(params["discriminator"], phi, phi[perm]))
    y = np.asarray(bins) != np.asarray(bins)[perm]
    assert np.mean((w > 0.5) == y) > 0.9


@pytest.mark.parametrize("n", [2, 6, 8, 16, 8192])
def test_pairing_uses_every_row_once_a_side_and_never_with_itself(n):
    perm = np.asarray(abstraction.pairing(n))
    np.testing.assert_array_equal(np.sort(perm), np.arange(n))
    assert np.all(perm != np.arange(n))
    b = n // 2
    if b % 2 == 0:
        first = np.arange(n) < b  # the replay half
        same_replay = np.sum(first & first[perm])
        same_anchor = np.sum(~first & ~first[perm])
        assert (same_replay, same_anchor, n - same_replay - same_anchor) == (b // 2, b // 2, b)


def test_pairing_of_iid_halves_gives_a_shuffles_pairs():
    # A statistic of the pairs, mean (x_i - x_j)^2, with the replay half ~ N(0, 1) and the anchor
    # half ~ N(3, 1), i.i.d. rows: over pairs of distinct rows of a uniform shuffle it is
    # 1/2 * 2 (same half) + 1/2 * (2 + 9) (across) = 6.5, in closed form. The fixed pairing on
    # fresh draws must give that, as the shuffle's own pairs (self-pairs left out) do.
    rng = np.random.default_rng(0)
    b, draws = 64, 4000
    perm = np.asarray(abstraction.pairing(2 * b))
    rows = np.concatenate([rng.normal(0.0, 1.0, (draws, b)), rng.normal(3.0, 1.0, (draws, b))], 1)
    fixed = np.mean((rows - rows[:, perm]) ** 2, axis=1)
    shuffled = []
    for x in rows[:1000]:
        p = rng.permutation(2 * b)
        keep = p != np.arange(2 * b)
        shuffled.append(np.mean(((x - x[p]) ** 2)[keep]))
    se = fixed.std() / np.sqrt(draws)
    assert abs(fixed.mean() - 6.5) < 4 * se
    assert abs(np.mean(shuffled) - 6.5) < 4 * np.std(shuffled) / np.sqrt(1000)
    # The halves matter: pairing row i with row i + b (always across) would give 11.
    assert abs(np.mean((rows - np.roll(rows, b, axis=1)) ** 2) - 11.0) < 0.1


def _loop_episode_returns(r, n, boot, gamma):
    z = np.zeros_like(r)
    for e in range(r.shape[0]):
        g = boot[e]
        for k in reversed(range(n[e])):
            g = r[e, k] + gamma * g
            z[e, k] = g
    return z


@pytest.mark.parametrize("gamma", [0.9, 0.99])
def test_episode_returns_match_a_python_loop(gamma):
    rng = np.random.default_rng(0)
    L = 1000
    r = rng.normal(1.0, 2.0, (5, L)).astype(np.float32)
    n = np.array([1, 7, 500, 999, 1000])
    boot = np.array([0.0, 3.0, -2.0, 0.0, 40.0], np.float32)
    r[1, 7:] = 1e6  # beyond an episode's length: ignored
    got = np.asarray(abstraction.episode_returns(jnp.asarray(r), jnp.asarray(n), jnp.asarray(boot),
                                                 gamma))
    want = _loop_episode_returns(r.astype(np.float64), n, boot.astype(np.float64), gamma)
    np.testing.assert_allclose(got, want, rtol=2e-4, atol=2e-3)
    assert np.all(got[1, 7:] == 0)
