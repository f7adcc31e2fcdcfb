"""SAC math and probe tasks with known values, and SAC's actor term with Eq. 3's KL."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from srlar_jax import networks
from srlar_jax.replay import Transition
from srlar_jax.retrain import kl_term
from srlar_jax.sac import SACConfig, make_sac


def test_tanh_gaussian_log_prob_matches_change_of_variables():
    rng = np.random.default_rng(0)
    mean = rng.normal(size=(50, 3)).astype(np.float32)
    log_std = rng.uniform(-1.5, 0.5, size=(50, 3)).astype(np.float32)
    a, logp = networks.sample_tanh_gaussian(jax.random.PRNGKey(0), jnp.asarray(mean),
                                            jnp.asarray(log_std))
    a = np.asarray(a, np.float64)
    # Reference: density of a = tanh(u) is N(u) / |d tanh/du| with u = atanh(a), the
    # derivative by central finite differences, in float64 NumPy.
    u = np.arctanh(a)
    std = np.exp(log_std.astype(np.float64))
    log_n = -0.5 * ((u - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    h = 1e-6
    dtanh = (np.tanh(u + h) - np.tanh(u - h)) / (2 * h)
    ref = np.sum(log_n - np.log(dtanh), axis=-1)
    np.testing.assert_allclose(np.asarray(logp), ref, rtol=2e-4, atol=2e-3)


def test_gaussian_kl_matches_monte_carlo_and_is_zero_with_itself():
    rng = np.random.default_rng(1)
    mp, lp = rng.normal(size=4), rng.uniform(-1, 0.5, size=4)
    mq, lq = rng.normal(size=4), rng.uniform(-1, 0.5, size=4)
    kl = float(networks.gaussian_kl(mp, lp, mq, lq))
    x = mp + np.exp(lp) * rng.normal(size=(400_000, 4))
    logn = lambda x, m, l: np.sum(-0.5 * ((x - m) / np.exp(l)) ** 2 - l - 0.5 * np.log(2 * np.pi), -1)
    mc = np.mean(logn(x, mp, lp) - logn(x, mq, lq))
    assert abs(kl - mc) < 0.02 * max(1.0, kl)
    assert abs(float(networks.gaussian_kl(mp, lp, mp, lp))) < 1e-6


def test_running_stats_match_numpy():
    rng = np.random.default_rng(2)
    chunks = [rng.normal(3.0, 2.0, size=(n, 5)) for n in (1, 7, 100, 33)]
    stats = networks.RunningStats.init(5)
    for c in chunks:
        stats = stats.update(jnp.asarray(c, jnp.float32))
    allx = np.concatenate(chunks)
    np.testing.assert_allclose(stats.mean, allx.mean(0), rtol=1e-4)
    np.testing.assert_allclose(stats.std, allx.std(0), rtol=1e-4)
    z = stats.normalize(jnp.asarray(allx, jnp.float32))
    np.testing.assert_allclose(np.mean(z, 0), 0, atol=1e-4)


def _probe_batch(obs, next_obs, reward, termination, n=64, key=None):
    """n copies of one transition; actions uniform in [-1, 1] so Q is learnt for every a."""
    f = lambda v: jnp.full((n,) + np.shape(v), v, jnp.float32)
    o = jnp.asarray(obs, jnp.float32)
    action = (jnp.zeros((n, 1)) if key is None
              else jax.random.uniform(key, (n, 1), minval=-1, maxval=1))
    return Transition(obs=jnp.broadcast_to(o, (n,) + o.shape), action=action,
                      reward=f(reward), next_obs=jnp.broadcast_to(jnp.asarray(next_obs, jnp.float32), (n,) + o.shape),
                      termination=f(termination), truncation=f(0.0), ood=f(0.0),
                      return_to_go=f(0.0), uncertainty=f(0.0), obs_ood=f(0.0))


# Fixed, negligible temperature: the soft value equals the plain value, so the answers below
# are exact.
PROBE = SACConfig(learning_rate=3e-3, init_alpha=1e-6, autotune_alpha=False, discount=0.9,
                  tau=0.05, policy_hidden=(32,), critic_hidden=(32, 32),
                  normalize_observations=False)


def _train(sac, state, batch_fn, steps, key, actor_term=None):
    @jax.jit
    def run(state, key):
        def one(s, k):
            k1, k2 = jax.random.split(k)
            return sac.update(s, batch_fn(k1), k2, actor_term)[0], None
        return jax.lax.scan(one, state, jax.random.split(key, steps))[0]
    return run(state, key)


def test_probe_one_step_reward_one_gives_q_one():
    sac = make_sac(1, 1, PROBE)
    state = sac.init(jax.random.PRNGKey(0))
    state = _train(sac, state, lambda k: _probe_batch([1.0], [0.0], 1.0, 1.0, key=k), 1500,
                   jax.random.PRNGKey(1))
    q = sac.critic.apply(state.q_params, jnp.ones((4, 1)), jax.random.uniform(
        jax.random.PRNGKey(2), (4, 1), minval=-1, maxval=1))
    np.testing.assert_allclose(q, 1.0, atol=0.05)


def test_probe_two_step_chain_gives_discounted_value():
    # s0 -(r=0)-> s1 -(r=1, terminal). Q(s1, .) = 1, Q(s0, .) = gamma * 1.
    sac = make_sac(1, 1, PROBE)
    state = sac.init(jax.random.PRNGKey(3))

    def both(k):
        k1, k2 = jax.random.split(k)
        first = _probe_batch([0.0], [1.0], 0.0, 0.0, n=32, key=k1)
        second = _probe_batch([1.0], [2.0], 1.0, 1.0, n=32, key=k2)
        return jax.tree.map(lambda a, b: jnp.concatenate([a, b]), first, second)

    state = _train(sac, state, both, 3000, jax.random.PRNGKey(4))
    acts = jax.random.uniform(jax.random.PRNGKey(5), (8, 1), minval=-1, maxval=1)
    q0 = sac.critic.apply(state.q_params, jnp.zeros((8, 1)), acts)
    q1 = sac.critic.apply(state.q_params, jnp.ones((8, 1)), acts)
    np.testing.assert_allclose(q1, 1.0, atol=0.05)
    np.testing.assert_allclose(q0, PROBE.discount, atol=0.05)


def test_probe_actor_finds_the_best_action():
    # One step, reward = -(a - 0.5)^2: the deterministic policy must move to a = 0.5.
    cfg = SACConfig(learning_rate=3e-3, init_alpha=1e-3, autotune_alpha=False, discount=0.9,
                    tau=0.05, policy_hidden=(32,), critic_hidden=(32, 32),
                    normalize_observations=False)
    sac = make_sac(1, 1, cfg)
    state = sac.init(jax.random.PRNGKey(6))

    def batch_fn(k):
        a = jax.random.uniform(k, (128, 1), minval=-1, maxval=1)
        b = _probe_batch([1.0], [0.0], 0.0, 1.0, n=128)
        return b.replace(action=a, reward=-((a[:, 0] - 0.5) ** 2))

    state = _train(sac, state, batch_fn, 3000, jax.random.PRNGKey(7))
    a = sac.policy(state.policy_params, state.normalizer, jnp.ones((1, 1)), deterministic=True)
    np.testing.assert_allclose(a, 0.5, atol=0.1)


def test_update_is_pure():
    sac = make_sac(3, 2, SACConfig(policy_hidden=(8,), critic_hidden=(8,)))
    state = sac.init(jax.random.PRNGKey(0))
    batch = Transition(*(jnp.ones((16,) + s) for s in [(3,), (2,), (), (3,), (), (), (), (), (), ()]))
    s1, m1 = jax.jit(sac.update)(state, batch, jax.random.PRNGKey(1))
    s2, m2 = jax.jit(sac.update)(state, batch, jax.random.PRNGKey(1))
    jax.tree.map(np.testing.assert_array_equal, s1, s2)
    assert int(s1.num_updates) == 1 and int(state.num_updates) == 0
    assert set(m1) >= {"critic_loss", "actor_loss", "alpha", "entropy", "q_mean"}


# Eq. 3's KL as SAC's actor term (retrain.kl_term).


def test_kl_term_pulls_the_policy_to_the_reference():
    # With Q flat (critic lr tiny) and a large beta, the actor's mean moves to pi_pre's.
    cfg = SACConfig(learning_rate=3e-3, init_alpha=1e-6, autotune_alpha=False,
                    policy_hidden=(16,), critic_hidden=(16,), normalize_observations=False)
    sac = make_sac(2, 1, cfg)
    term = kl_term(sac, 10.0)
    state = sac.init(jax.random.PRNGKey(0))
    ref = sac.init(jax.random.PRNGKey(1)).policy_params
    state = state.replace(reference_policy_params=ref)
    obs = jax.random.normal(jax.random.PRNGKey(2), (64, 2))
    batch = Transition(obs, jnp.zeros((64, 1)), jnp.zeros(64), obs, jnp.ones(64), jnp.zeros(64),
                       jnp.zeros(64), jnp.zeros(64), jnp.zeros(64), jnp.zeros(64))
    kl = lambda s: float(jnp.mean(networks.gaussian_kl(*sac.actor.apply(s.policy_params, obs),
                                                       *sac.actor.apply(ref, obs))))
    # One compile for the three updates (eager runs op by op).
    update = jax.jit(functools.partial(sac.update, actor_term=term))
    _, m0 = update(state, batch, jax.random.PRNGKey(3))
    np.testing.assert_allclose(m0["kl_to_pretrained"], kl(state), rtol=1e-5)
    state = _train(sac, state, lambda k: batch, 500, jax.random.PRNGKey(4), term)
    assert kl(state) < 0.05 * m0["kl_to_pretrained"]
    # With itself as the reference the term is exactly 0.
    same = state.replace(reference_policy_params=state.policy_params)
    assert float(update(same, batch, jax.random.PRNGKey(5))[1]["kl_to_pretrained"]) == 0.0


def test_kl_term_starts_at_kl_start_update():
    # Before update kl_start_update the step is exactly SAC's without the KL; from it on, the
    # step with the KL. The KL is logged both times.
    base = dict(policy_hidden=(16,), critic_hidden=(16,), normalize_observations=False)
    obs = jax.random.normal(jax.random.PRNGKey(2), (32, 2))
    batch = Transition(obs, jax.random.uniform(jax.random.PRNGKey(6), (32, 1), minval=-1),
                       jnp.ones(32), obs, jnp.zeros(32), jnp.zeros(32), jnp.zeros(32),
                       jnp.zeros(32), jnp.zeros(32), jnp.zeros(32))
    sac = make_sac(2, 1, SACConfig(**base))
    plain, with_kl, delayed = None, kl_term(sac, 1.0), kl_term(sac, 1.0, start_update=3)
    state = sac.init(jax.random.PRNGKey(0))
    state = state.replace(reference_policy_params=sac.init(jax.random.PRNGKey(1)).policy_params)
    key = jax.random.PRNGKey(3)
    close = lambda a, b: jax.tree.map(  # noqa: E731
        lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7), a, b)
    step, plain_step, kl_step = (jax.jit(functools.partial(sac.update, actor_term=term))
                                 for term in (delayed, plain, with_kl))
    for n, reference in ((0, plain_step), (2, plain_step), (3, kl_step), (7, kl_step)):
        s_n = state.replace(num_updates=jnp.asarray(n, jnp.int32))
        got, m = step(s_n, batch, key)
        want, m_want = reference(s_n, batch, key)
        close(got.policy_params, want.policy_params)
        _, m_kl = kl_step(s_n, batch, key)
        np.testing.assert_allclose(m["kl_to_pretrained"], m_kl["kl_to_pretrained"], rtol=1e-6)
        assert float(m["kl_to_pretrained"]) > 0
    # The switch moved the policy: the two references differ at this state.
    a = plain_step(state, batch, key)[0].policy_params
    b = kl_step(state, batch, key)[0].policy_params
    assert max(float(jnp.max(jnp.abs(x - y))) for x, y in
               zip(jax.tree.leaves(a), jax.tree.leaves(b))) > 1e-5


def test_kl_term_averages_over_in_distribution_states_only_by_default():
    # The logged KL is the mean over rows whose own state is in distribution (obs_ood == 0; a
    # plain NumPy reference), all rows with kl_where="everywhere", and 0 when every row's
    # state is OOD. The next state's flag (ood) is set differently and must not matter.
    base = dict(policy_hidden=(16,), critic_hidden=(16,), normalize_observations=False)
    obs = jax.random.normal(jax.random.PRNGKey(2), (32, 2))
    obs_ood = (jnp.arange(32) % 3 == 0).astype(jnp.float32)
    next_ood = (jnp.arange(32) % 2 == 0).astype(jnp.float32)
    batch = Transition(obs, jnp.zeros((32, 1)), jnp.zeros(32), obs, jnp.zeros(32), jnp.zeros(32),
                       next_ood, jnp.zeros(32), jnp.zeros(32), obs_ood)
    for where in ("in_distribution", "everywhere"):
        sac = make_sac(2, 1, SACConfig(**base))
        term = kl_term(sac, 1.0, where)
        state = sac.init(jax.random.PRNGKey(0))
        ref = sac.init(jax.random.PRNGKey(1)).policy_params
        state = state.replace(reference_policy_params=ref)
        per_state = np.asarray(networks.gaussian_kl(*sac.actor.apply(state.policy_params, obs),
                                                    *sac.actor.apply(ref, obs)))
        keep = np.asarray(obs_ood) == 0 if where == "in_distribution" else np.ones(32, bool)
        _, m = sac.update(state, batch, jax.random.PRNGKey(3), term)
        np.testing.assert_allclose(m["kl_to_pretrained"], per_state[keep].mean(), rtol=1e-5)
        _, m = sac.update(state, batch.replace(obs_ood=jnp.ones(32)), jax.random.PRNGKey(3), term)
        if where == "in_distribution":
            assert float(m["kl_to_pretrained"]) == 0.0
        else:
            np.testing.assert_allclose(m["kl_to_pretrained"], per_state.mean(), rtol=1e-5)


def test_kl_term_over_given_states_with_kl_where_anchor_set():
    # where="anchor_set": the KL is the mean over the states passed as kl_states (NumPy
    # closed form of the diagonal-Gaussian KL), whatever the batch's states and OOD flags;
    # the term refuses a missing kl_states, and kl_states for a batch-state KL.
    import pytest

    base = dict(policy_hidden=(16,), critic_hidden=(16,), normalize_observations=False)
    obs = jax.random.normal(jax.random.PRNGKey(2), (32, 2))
    kl_states = 3.0 + jax.random.normal(jax.random.PRNGKey(4), (8, 2))  # far from the batch's
    z = jnp.zeros(32)
    batch = Transition(obs, jnp.zeros((32, 1)), z, obs, z, z, z, z, z, jnp.ones(32))
    sac = make_sac(2, 1, SACConfig(**base))
    state = sac.init(jax.random.PRNGKey(0))
    ref = sac.init(jax.random.PRNGKey(1)).policy_params
    state = state.replace(reference_policy_params=ref)
    m_p, ls_p = (np.asarray(v, np.float64) for v in sac.actor.apply(state.policy_params, kl_states))
    m_q, ls_q = (np.asarray(v, np.float64) for v in sac.actor.apply(ref, kl_states))
    per_state = np.sum(ls_q - ls_p + (np.exp(2 * ls_p) + (m_p - m_q) ** 2)
                       / (2 * np.exp(2 * ls_q)) - 0.5, axis=-1)
    term = kl_term(sac, 1.0, "anchor_set", kl_states=kl_states)
    _, m = sac.update(state, batch, jax.random.PRNGKey(3), term)
    np.testing.assert_allclose(m["kl_to_pretrained"], per_state.mean(), rtol=1e-5)
    assert per_state.mean() > 1e-3  # two different random policies: the check has content
    with pytest.raises(ValueError, match="kl_states"):
        kl_term(sac, 1.0, "anchor_set")
    with pytest.raises(ValueError, match="pass none"):
        kl_term(sac, 1.0, "in_distribution", kl_states=kl_states)
