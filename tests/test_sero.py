"""SeRO: the MC-dropout uncertainty against a NumPy reference of the facts page's formula,
the consolidation term against a hand-computed weighted NLL, and its training phase."""

import dataclasses
import functools
import json
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from srlar_jax import checkpoint, config as config_lib, networks, sero, train
from srlar_jax.config import SeroConfig
from srlar_jax.replay import Transition
from srlar_jax.sac import SACConfig, make_sac


def _actor(rate):
    actor = networks.Actor(2, (8, 6), dropout_rate=rate)
    params = actor.init(jax.random.PRNGKey(0), jnp.zeros((1, 3)))
    return actor, params


def _numpy_u(feats, var_max):
    """The facts page, literally: var_j over passes (ddof 1), v = var / (m + 1e-10),
    w = v / (sum v + 1e-10), u = clip(sum w v, 0, 1)."""
    out = []
    for n in range(feats.shape[1]):
        f = feats[:, n, :]
        mean = sum(f[p] for p in range(f.shape[0])) / f.shape[0]
        var = sum((f[p] - mean) ** 2 for p in range(f.shape[0])) / (f.shape[0] - 1)
        v = var / (var_max + 1e-10)
        w = v / (v.sum() + 1e-10)
        out.append(min(max(float((w * v).sum()), 0.0), 1.0))
    return np.array(out)


def test_uncertainty_matches_a_numpy_reference_on_fixed_activations():
    actor, params = _actor(0.1)
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, 3))
    key, passes = jax.random.PRNGKey(2), 30
    # The same masks, drawn pass by pass: the features the reference works from.
    feats = np.stack([np.asarray(actor.apply(params, obs, deterministic=False,
                                             return_features=True, rngs={"dropout": k})[2])
                      for k in jax.random.split(key, passes)])
    var = sero.feature_variance(actor, params, obs, key, passes)
    np.testing.assert_allclose(var, feats.var(axis=0, ddof=1), rtol=1e-5, atol=1e-7)
    var_max = np.asarray(jnp.max(var, axis=0)) * 1.5 + 1e-3
    np.testing.assert_allclose(sero.uncertainty(var, var_max), _numpy_u(feats, var_max),
                               rtol=1e-5, atol=1e-7)


def test_uncertainty_is_zero_without_dropout_and_within_unit_interval():
    actor, params = _actor(0.0)
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, 3))
    var = sero.feature_variance(actor, params, obs, jax.random.PRNGKey(2), 30)
    # Every pass is the same network: the variance is 0 up to float rounding, and so is u.
    assert float(jnp.abs(var).max()) < 1e-10
    assert float(jnp.abs(sero.uncertainty(var, jnp.full(6, 0.01))).max()) < 1e-8
    # Random variances and maxima, including states more uncertain than any seen.
    var = jax.random.uniform(jax.random.PRNGKey(3), (1000, 6), maxval=3.0)
    var_max = jax.random.uniform(jax.random.PRNGKey(4), (6,), maxval=2.0)
    u = sero.uncertainty(var, var_max)
    assert float(u.min()) >= 0.0 and float(u.max()) <= 1.0
    assert float(u.max()) == 1.0  # clipped where var exceeds the maxima


def _batch(n, obs, uncertainty):
    z = jnp.zeros(n)
    return Transition(obs, jnp.zeros((n, 1)), z, obs, z, z, z, z, uncertainty, z)


def test_consolidation_term_is_the_certainty_weighted_nll():
    # The term's a_orig: the frozen policy's pre-tanh sample from the key the term draws
    # (split in three: the rest, the sample's noise, the dropout masks; no dropout here).
    cfg = SACConfig(policy_hidden=(16,), critic_hidden=(16,), normalize_observations=False)
    sac = make_sac(2, 1, cfg)
    state = sac.init(jax.random.PRNGKey(0))
    state = state.replace(reference_policy_params=sac.init(jax.random.PRNGKey(5)).policy_params)
    obs = jax.random.normal(jax.random.PRNGKey(1), (64, 2))
    u = jax.random.uniform(jax.random.PRNGKey(3), (64,))
    key = jax.random.PRNGKey(4)
    prepare = sero.consolidation_term(sac, 0.7)
    rest, term = prepare(state, _batch(64, obs, u), key)
    k_rest, k_orig, _ = jax.random.split(key, 3)
    np.testing.assert_array_equal(rest, k_rest)
    o_mean, o_log_std = sac.actor.apply(state.reference_policy_params, obs)
    u_orig = o_mean + jnp.exp(o_log_std) * jax.random.normal(k_orig, o_mean.shape)
    mean, log_std = sac.actor.apply(state.policy_params, obs)
    extra, aux = term(state.policy_params, mean, log_std)
    # Reference: -log of the tanh-Gaussian density at a = tanh(u_orig), by hand.
    mean, log_std = (np.asarray(x, np.float64) for x in (mean, log_std))
    x, std = np.asarray(u_orig, np.float64), np.exp(log_std)
    log_n = -0.5 * ((x - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    nll = -(log_n - np.log(1 - np.tanh(x) ** 2)).sum(-1)
    ref = np.mean((1 - np.asarray(u)) * 0.7 * nll)
    np.testing.assert_allclose(aux["consolidation"], ref, rtol=1e-4)
    np.testing.assert_allclose(extra, ref, rtol=1e-4)
    # The actor loss with the term is SAC's plus the term.
    args = (state.policy_params, state.q_params, jnp.asarray(0.1), obs, jax.random.PRNGKey(6))
    np.testing.assert_allclose(sac.losses.actor(*args, term)[0] - sac.losses.actor(*args)[0],
                               ref, rtol=1e-4)
    # Where u = 1 the term vanishes.
    _, term1 = prepare(state, _batch(64, obs, jnp.ones(64)), key)
    assert float(term1(state.policy_params, *sac.actor.apply(state.policy_params, obs))[1]
                 ["consolidation"]) == 0.0


def test_sac_update_consolidates_towards_the_frozen_policy_where_certain():
    # Q flat and no entropy pressure: with u = 0 everywhere the actor is pulled to pi_orig's
    # actions; with u = 1 everywhere nothing pulls and the policy stays where it was.
    cfg = SACConfig(learning_rate=3e-3, init_alpha=1e-6, autotune_alpha=False,
                    policy_hidden=(16,), critic_hidden=(16,), normalize_observations=False)
    sac = make_sac(2, 1, cfg)
    state = sac.init(jax.random.PRNGKey(0))
    ref = sac.init(jax.random.PRNGKey(1)).policy_params
    state = state.replace(reference_policy_params=ref)
    obs = jax.random.normal(jax.random.PRNGKey(2), (64, 2))
    gap = lambda s: float(jnp.mean(jnp.abs(sac.actor.apply(s.policy_params, obs)[0]
                                           - sac.actor.apply(ref, obs)[0])))
    step = jax.jit(functools.partial(sac.update, actor_term=sero.consolidation_term(sac, 1.0)))
    for u, shrinks in ((0.0, True), (1.0, False)):
        s, batch = state, _batch(64, obs, jnp.full(64, u))
        for k in jax.random.split(jax.random.PRNGKey(3), 300):
            s, _ = step(s, batch, k)
        assert (gap(s) < 0.5 * gap(state)) == shrinks, (u, gap(s), gap(state))


def test_retraining_plugin_labels_a_chunk_with_u_and_the_ood_penalty():
    # u(s) into `uncertainty`, c_aux * -u(s') added to the reward where s' is OOD, both from
    # the frozen original actor (the reference policy, here unlike the live one); the formula
    # is the NumPy reference's, on the actor's dropout features.
    sac = make_sac(3, 2, SACConfig(policy_hidden=(8, 6), critic_hidden=(4,),
                                   normalize_observations=False), actor_dropout=0.3)
    state = sac.init(jax.random.PRNGKey(0))
    state = state.replace(reference_policy_params=sac.init(jax.random.PRNGKey(1)).policy_params)
    vm = np.linspace(0.01, 0.1, 6).astype(np.float32)
    cfg = SeroConfig(num_passes=4, aux_coef=2.0)
    plugin = sero.make_plugin(cfg, sac, recover=True, variance_max=vm)
    ks = jax.random.split(jax.random.PRNGKey(2), 3)
    obs, next_obs = (jax.random.normal(k, (2, 5, 3)) for k in ks[:2])
    ood = jnp.asarray([[1, 0, 1, 1, 0], [0, 0, 1, 0, 1]], jnp.float32)
    z = jnp.zeros((2, 5))
    trs = Transition(obs, jnp.zeros((2, 5, 2)), jnp.full((2, 5), 0.5), next_obs, z, z, ood, z, z, z)
    st, out = plugin.store(plugin.init(), state, trs, ks[2], False)
    np.testing.assert_array_equal(st.variance_max, vm)

    def u_ref(o, key):
        feats = np.stack([np.asarray(sac.actor.apply(
            state.reference_policy_params, o.reshape(-1, 3), deterministic=False,
            return_features=True, rngs={"dropout": k})[2])
            for k in jax.random.split(key, cfg.num_passes)])
        return _numpy_u(feats, vm).reshape(2, 5)

    k_s, k_next = jax.random.split(ks[2])
    u_s, u_next = u_ref(obs, k_s), u_ref(next_obs, k_next)
    assert np.all(u_next > 0) and np.all(u_next <= 1)
    np.testing.assert_allclose(out.uncertainty, u_s, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(out.reward, 0.5 - 2.0 * u_next * np.asarray(ood),
                               rtol=1e-5, atol=1e-6)
    assert plugin.actor_term is not None and set(plugin.metrics(out)) == {"sero/uncertainty"}


def test_sero_config_is_validated_and_preset_per_task():
    assert config_lib.preset("halfcheetah", "demo", protocol="fast").retrain.sero.aux_coef == 3.0
    assert config_lib.preset("walker2d", "demo", protocol="fast").retrain.sero.consol_coef == 0.3
    with pytest.raises(config_lib.ConfigError, match="'retrain.sero.dropout'"):
        config_lib.preset("ant", "demo", retrain=config_lib.RetrainConfig(
            sero=SeroConfig(dropout=1.0)), protocol="fast")


def test_training_phase_records_the_variance_map_and_retraining_needs_it():
    cfg = config_lib.Config(
        env="probe", phase="train", num_envs=4, total_env_steps=4 * 2 * 8 + 32,
        episode_length=30, unroll_length=2, grad_updates_per_iteration=1, batch_size=16,
        buffer_size=256, min_replay_size=32, num_evals=1, num_eval_envs=2,
        sac=SACConfig(policy_hidden=(16, 16), critic_hidden=(16,)),
        retrain=config_lib.RetrainConfig(method="sero", sero=SeroConfig(num_passes=8)), model="point")
    # The prefill (random actions, fresh networks, an unsettled normaliser) leaves m_j alone.
    prefilled = jax.device_get(jax.jit(train.make_trainer(cfg).init)(jax.random.PRNGKey(0)))
    np.testing.assert_array_equal(prefilled.sero.variance_max,
                                  np.full(16, sero.VARIANCE_MAX_INIT, np.float32))
    # So does the CLI's prefill, the chunk program's first call (its traced flag on); the
    # next call, a training chunk, records m_j.
    trainer = train.make_trainer(cfg)
    start, chunk = train.compiled_seed_functions(trainer)
    rs, _ = chunk(start(train.seed_keys(cfg)), train.prefill_flag(trainer, True))
    np.testing.assert_array_equal(np.asarray(rs.sero.variance_max)[0],
                                  np.full(16, sero.VARIANCE_MAX_INIT, np.float32))
    rs, _ = chunk(rs, train.prefill_flag(trainer, False))
    assert np.any(np.asarray(rs.sero.variance_max) != sero.VARIANCE_MAX_INIT)
    rs = jax.device_get(jax.tree.map(lambda x: x[0], rs))  # the one seed
    vm = np.asarray(rs.sero.variance_max)
    assert vm.shape == (16,) and np.all(np.isfinite(vm))
    assert np.all(vm >= 0) and np.any(vm > 0)  # every unit seen at least once; live ones vary
    with pytest.raises(ValueError, match="sero_variance_max"):
        train.make_trainer(dataclasses.replace(cfg, phase="recover"),
                           checkpoint.pretrained_networks(rs.sac))


def test_a_variance_map_recorded_with_the_prefill_is_flagged_as_stale():
    cfg = SACConfig(policy_hidden=(4, 4))
    meta = {"sero_variance_max": [1.0, 2.0, 3.0, 4.0]}
    with pytest.warns(checkpoint.StaleVarianceMapWarning, match="prefill"):
        assert checkpoint.sero_variance_max(meta, "old", cfg) == [1.0, 2.0, 3.0, 4.0]
    with warnings.catch_warnings():
        warnings.simplefilter("error", checkpoint.StaleVarianceMapWarning)
        checkpoint.sero_variance_max({**meta, "sero_variance_from": checkpoint.SERO_VARIANCE_FROM},
                                     "new", cfg)
    # The shipped SeRO Ant was trained under the rule: it loads silently.
    shipped = json.loads((checkpoint.shipped_dir("ant", "sero") / "pretrained.json").read_text())
    with warnings.catch_warnings():
        warnings.simplefilter("error", checkpoint.StaleVarianceMapWarning)
        vm = checkpoint.sero_variance_max(shipped, "ant-sero", SACConfig())
    assert len(vm) == SACConfig().policy_hidden[-1] and min(vm) > 0
