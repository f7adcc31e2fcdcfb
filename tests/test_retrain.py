"""The retraining phase: every method runs on the one code path and logs the recovery
metrics; each switch turns on exactly its parts."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from srlar_jax import checkpoint, config as config_lib, envs, methods, train
from srlar_jax.replay import Transition
from srlar_jax.sac import SACConfig

SAC_TINY = SACConfig(policy_hidden=(16,), critic_hidden=(16,))


def _tiny(method):
    return config_lib.Config(
        env="probe", phase="recover", num_envs=4, num_seeds=1, total_env_steps=4 * 2 * 16 + 64,
        episode_length=40, unroll_length=2, grad_updates_per_iteration=2, batch_size=32,
        buffer_size=512, min_replay_size=64, num_evals=2, num_eval_envs=2, sac=SAC_TINY,
        retrain=config_lib.RetrainConfig(method=method, num_bins=4, num_positive_bins=1,
                                         anchors_per_bin=4, embed_dim=8, encoder_hidden=(16,),
                                         discriminator_hidden=(8,), anchor_envs=4,
                                         anchor_steps=16, load_critic=method != "sero",
                                         reset_temperature=method == "sero"), model="point")


def _pi_pre(cfg):
    # A stand-in pi_pre of the tiny widths (the shipped policies are 256x256).
    env = envs.make(cfg.env, "train", cfg.episode_length)
    obs = env.observation_size
    from srlar_jax.sac import make_sac
    state = make_sac(obs, env.action_size, cfg.sac).init(jax.random.PRNGKey(42))
    nets = checkpoint.pretrained_networks(state)
    if cfg.retrain.method == "sero":  # a stand-in variance map (test_sero trains a real one)
        nets["sero_variance_max"] = np.full(cfg.sac.policy_hidden[-1], 0.05, np.float32)
    return nets


# Compiled and run: srlar, whose program has every part that sac, aux_only and kl_only switch
# on or off (aux reward, encoder, KL), and sero, its own. The other three are traced only
# (jax.eval_shape: the metrics they log, without compiling a whole program each, 3-4 minutes
# apiece on a 2-core CPU).
RUN = ("srlar", "sero")


@pytest.fixture(scope="module")
def runs():
    out = {}
    for method in config_lib.METHODS:
        cfg = _tiny(method)
        train_fn, key = train.make_train(cfg, _pi_pre(cfg)), jax.random.PRNGKey(0)
        out[method] = (jax.device_get(jax.jit(train_fn)(key)) if method in RUN
                       else jax.eval_shape(train_fn, key))
    return out


RECOVERY_METRICS = {"eval/return", "eval/true_return", "eval/returned_fraction",
                    "eval/steps_to_return", "train/returned_fraction", "train/return"}


@pytest.mark.parametrize("method", config_lib.METHODS)
def test_each_method_runs_and_logs_the_recovery_metrics(runs, method):
    rs, m = runs[method]
    assert RECOVERY_METRICS <= set(m)
    r = _tiny(method).retrain
    assert ("retrain/aux_reward" in m) == r.uses_aux_reward
    assert ("encoder/loss" in m) == r.uses_aux_reward
    assert ("sac/kl_to_pretrained" in m) == r.uses_kl
    assert ("sac/consolidation" in m) == ("sero/uncertainty" in m) == (method == "sero")
    if method not in RUN:  # traced only: the metrics' names and one value per chunk
        assert all(v.shape[0] == _tiny(method).num_chunks for v in m.values())
        return
    for k, v in m.items():
        assert np.all(np.isfinite(v)), (method, k)
    if method == "sero":
        assert np.all((m["sero/uncertainty"] >= 0) & (m["sero/uncertainty"] <= 1))
    if r.uses_aux_reward:
        assert np.all(m["retrain/aux_reward"] >= 0)
        assert np.all(m["retrain/aux_reward"] <= r.max_aux_reward)
        # The transitions of finished episodes carry their return labels, those of the
        # episodes still running none yet (NaN); the range covers anchors and labels. An
        # episode that stays out of distribution (reward 0) is labelled 0.
        z = rs.buffer.data.return_to_go[: int(rs.buffer.size)]
        ood_next = rs.buffer.data.ood[: int(rs.buffer.size)] > 0
        done = np.isfinite(z)
        assert done.any() and not done.all()
        assert np.all(z[done] == 0) if ood_next[done].all() else np.any(z[done] != 0)
        rng = rs.retrain.return_range
        assert rng.r_min <= z[done].min() and z[done].max() <= rng.r_max
        # The logged range is a chunk mean of the running extremes, so it lies inside the
        # final one and never narrows from chunk to chunk; B+'s edge is (K - P) / K up it.
        lo, hi, edge = m["retrain/return_min"], m["retrain/return_max"], m["retrain/positive_edge"]
        tol = 1e-5 * (abs(rng.r_min) + abs(rng.r_max))  # a float32 mean of equal values
        assert np.all(rng.r_min - tol <= lo) and np.all(hi <= rng.r_max + tol) and np.all(lo < hi)
        assert np.all(np.diff(lo) <= tol) and np.all(np.diff(hi) >= -tol)
        np.testing.assert_allclose(edge, lo + (r.num_bins - r.num_positive_bins) / r.num_bins
                                   * (hi - lo), rtol=1e-5, atol=1e-5)


def test_pi_pre_stays_frozen_while_the_policy_moves(runs):
    cfg = _tiny("srlar")
    pre = _pi_pre(cfg)
    rs, _ = runs["srlar"]
    jax.tree.map(np.testing.assert_array_equal, rs.sac.reference_policy_params, pre["policy_params"])
    moved = jax.tree.leaves(jax.tree.map(lambda a, b: np.abs(a - b).max(), rs.sac.policy_params,
                                         pre["policy_params"]))
    assert max(moved) > 0


def test_retrain_kl_settings_reach_the_sac_update():
    # The retraining step hands SAC Eq. 3 with retrain's beta, start and states as its actor
    # term (kl_only, on from update kl_start_update), or no term (sac): its SAC step is SAC's
    # own step with that term or without one.
    from srlar_jax import retrain

    fields = dict(kl_beta=0.3, kl_start_update=7, kl_where="everywhere")
    key = jax.random.PRNGKey(5)
    close = lambda a, b: jax.tree.map(  # noqa: E731
        lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7), a, b)
    for method in ("kl_only", "sac"):
        retrainer, state, rstate, batch, _ = _srlar_step_inputs(13, method=method, **fields)
        sac = _srlar_parts(method=method, **fields)[2]
        state = state.replace(reference_policy_params=sac.init(jax.random.PRNGKey(99)).policy_params)
        step, plain = jax.jit(retrainer.update), jax.jit(sac.update)
        with_kl = jax.jit(functools.partial(sac.update,
                                            actor_term=retrain.kl_term(sac, 0.3, "everywhere", 7)))
        for n in (6, 7):
            s = state.replace(num_updates=jnp.asarray(n, jnp.int32))
            got, _, m = step(s, rstate, batch, key)
            kl_on = method == "kl_only" and n >= 7
            close(got.policy_params, (with_kl if kl_on else plain)(s, batch, key)[0].policy_params)
            assert ("kl_to_pretrained" in m) == (method == "kl_only")
            if kl_on:  # the term moved the policy
                assert not np.allclose(jax.tree.leaves(got.policy_params)[0],
                                       jax.tree.leaves(plain(s, batch, key)[0].policy_params)[0])


def test_recover_phase_needs_pi_pre():
    with pytest.raises(ValueError, match="initial_networks"):
        train.make_trainer(_tiny("sac"))


@pytest.mark.parametrize("field,value", [("method", "dqn"), ("num_positive_bins", 10),
                                         ("num_bins", 0), ("kl_beta", -1.0),
                                         ("max_aux_reward", 0.0), ("encoder_hidden", (0,)),
                                         ("discriminator_hidden", ()), ("kl_where", "ood"),
                                         ("kl_start_update", -1), ("kl_start_update", 1.5),
                                         ("label_critic", "target"),
                                         ("label_ood_value", "none"),
                                         ("return_range", "quantile"),
                                         ("encoder_update_every", 0),
                                         ("encoder_update_every", 3),
                                         ("pairs", "random")])
def test_invalid_retrain_config_names_the_field(field, value):
    with pytest.raises(config_lib.ConfigError, match=f"'retrain.{field}'"):
        dataclasses.replace(_tiny("srlar"), retrain=dataclasses.replace(
            config_lib.RetrainConfig(), **{field: value}))


def test_a_saved_anchor_set_replaces_the_rollout():
    from srlar_jax import retrain

    cfg = _tiny("srlar")
    env = envs.make(cfg.env, "train", cfg.episode_length)
    from srlar_jax.sac import make_sac
    sac = make_sac(env.observation_size, env.action_size, cfg.sac)
    state = sac.init(jax.random.PRNGKey(0))
    k = jax.random.split(jax.random.PRNGKey(1), 3)
    saved = retrain.AnchorSet(jax.random.normal(k[0], (7, env.observation_size)),
                              jax.random.normal(k[1], (7, env.action_size)),
                              jax.random.normal(k[2], (7,)))
    rstate = retrain.make_retrainer(cfg, env, sac, saved).init(state, jax.random.PRNGKey(2))
    jax.tree.map(np.testing.assert_array_equal, rstate.anchor_set, saved)
    assert float(rstate.return_range.r_min) == float(saved.return_to_go.min())


def _srlar_parts(reward_scaling=1.0, **retrain_fields):
    """The tiny srlar config with `retrain_fields` changed, its normal env and its SAC."""
    from srlar_jax.sac import make_sac

    cfg = _tiny("srlar")
    cfg = dataclasses.replace(cfg, retrain=dataclasses.replace(cfg.retrain, **retrain_fields),
                              sac=dataclasses.replace(cfg.sac, reward_scaling=reward_scaling))
    env = envs.make(cfg.env, "train", cfg.episode_length)
    return cfg, env, make_sac(env.observation_size, env.action_size, cfg.sac)


def test_episode_labels_match_a_loop_over_episodes():
    # "episode" labels through the chunks of a run: episodes that end mid-chunk, at the time
    # limit (bootstrapped with the label critic's V of the last next state) and by a
    # termination (e.g. re-flipping after a return: no bootstrap), and episodes that span
    # several chunks; rows of episodes still running stay unlabelled (NaN).
    from srlar_jax import replay, retrain

    cfg, env, sac = _srlar_parts(label_ood_value="critic")
    cfg = dataclasses.replace(cfg, num_envs=3, episode_length=6)
    retrainer = retrain.make_retrainer(cfg, env, sac, retrain.AnchorSet(
        jnp.zeros((3, env.observation_size)), jnp.zeros((3, env.action_size)),
        jnp.asarray([0.0, 1.0, 2.0])))
    sac_state = sac.init(jax.random.PRNGKey(0))
    rstate = retrainer.init(sac_state, jax.random.PRNGKey(1))
    buffer = replay.ReplayBuffer(64)
    example = jax.tree.map(lambda x: x[0, 0], _synthetic_chunk(env, 1, 1, 0, {}))
    buf = buffer.init(example)
    T, chunks = 2, 6
    # env 0: time limit at 6 steps; env 1: terminates at steps 3 and 5 of its episodes; env 2:
    # terminates after 1 step, then runs to the limit.
    ends = {(0, 5): "trunc", (0, 11): "trunc", (1, 2): "term", (1, 7): "term",
            (2, 0): "term", (2, 6): "trunc"}
    label = jax.jit(retrainer.label_episodes)
    all_trs = []
    for c in range(chunks):
        trs = _synthetic_chunk(env, T, 3, c, ends)
        rows = buffer.insert_rows(buf, T, 3)
        buf = buffer.add(buf, replay.shard_rows(
            trs.replace(return_to_go=jnp.full_like(trs.return_to_go, jnp.nan)), 1))
        rstate, buf = label(sac_state, rstate, buf, trs, rows)
        all_trs.append(trs)
    trs = jax.tree.map(lambda *x: np.concatenate(x), *all_trs)  # (12, 3)
    v = np.asarray(retrain.make_label_value(cfg, sac)(
        sac_state.reference_policy_params, sac_state.reference_normalizer,
        rstate.label_q_params, jax.tree.map(jnp.asarray, trs)))
    got = np.asarray(buf.data.return_to_go)[: T * chunks * 3].reshape(T * chunks, 3)
    gamma = cfg.sac.discount
    for e in range(3):
        start = 0
        for t in range(T * chunks):
            if trs.termination[t, e] or trs.truncation[t, e]:
                g = 0.0 if trs.termination[t, e] else v[t, e]
                for k in range(t, start - 1, -1):
                    g = trs.reward[k, e] + gamma * g
                    np.testing.assert_allclose(got[k, e], g, rtol=1e-5, atol=1e-5)
                start = t + 1
        assert np.all(np.isnan(got[start:, e])), e  # the running episode: not yet labelled
    assert np.isnan(got).any() and np.isfinite(got).sum() > 20
    np.testing.assert_allclose(float(rstate.return_range.r_max),
                               max(2.0, np.nanmax(got)), rtol=1e-6)


def _synthetic_chunk(env, steps, n_envs, chunk, ends):
    """A (steps, n_envs) chunk of transitions with rewards 1..; `ends` maps (env, global step)
    to "term" or "trunc"."""
    k = jax.random.PRNGKey(chunk)
    term = np.zeros((steps, n_envs), np.float32)
    trunc = np.zeros((steps, n_envs), np.float32)
    for (e, t), kind in ends.items():
        if chunk * steps <= t < (chunk + 1) * steps:
            (term if kind == "term" else trunc)[t - chunk * steps, e] = 1.0
    reward = 1.0 + np.arange(steps * n_envs, dtype=np.float32).reshape(steps, n_envs) / 7 + chunk
    z = jnp.zeros((steps, n_envs))
    return Transition(obs=jax.random.normal(k, (steps, n_envs, env.observation_size)),
                      action=jnp.zeros((steps, n_envs, env.action_size)),
                      reward=jnp.asarray(reward),
                      next_obs=jax.random.normal(jax.random.fold_in(k, 1),
                                                 (steps, n_envs, env.observation_size)),
                      termination=jnp.asarray(term), truncation=jnp.asarray(trunc), ood=z,
                      return_to_go=z, uncertainty=z, obs_ood=z)


@pytest.mark.parametrize("return_range", ["running", "anchor_set"])
def test_return_range_follows_the_labels_or_stays_at_the_anchor_sets(return_range):
    from srlar_jax import retrain

    cfg, env, sac = _srlar_parts(return_range=return_range)
    saved = retrain.AnchorSet(jnp.zeros((3, env.observation_size)),
                              jnp.zeros((3, env.action_size)), jnp.asarray([-1.0, 2.0, 5.0]))
    retrainer = retrain.make_retrainer(cfg, env, sac, saved)
    rstate = retrainer.init(sac.init(jax.random.PRNGKey(0)), jax.random.PRNGKey(1))
    labels = jnp.asarray([[-40.0, 3.0], [0.0, 9.0]])  # a chunk of 2 steps x 2 envs
    zeros = jnp.zeros((2, 2))
    trs = Transition(obs=jnp.zeros((2, 2, 1)), action=jnp.zeros((2, 2, 1)), reward=zeros,
                     next_obs=jnp.zeros((2, 2, 1)), termination=zeros, truncation=zeros,
                     ood=zeros, return_to_go=labels, uncertainty=zeros, obs_ood=zeros)
    rng = retrainer.observe_returns(rstate, trs).return_range
    want = (-40.0, 9.0) if return_range == "running" else (-1.0, 5.0)
    assert (float(rng.r_min), float(rng.r_max)) == want


def test_kl_over_the_anchor_set_takes_its_states_from_the_anchor_set():
    # retrain.kl_where="anchor_set": the retraining step hands sac.update anchor-set states for
    # the KL. With every anchor row one state s0, the logged KL is the per-state KL at s0
    # (before the step), whatever the batch holds.
    from srlar_jax import networks, retrain
    from srlar_jax.sac import make_sac

    cfg, env, _ = _srlar_parts(kl_where="anchor_set", kl_beta=0.5)
    sac = make_sac(env.observation_size, env.action_size, dataclasses.replace(
        cfg.sac, normalize_observations=False))
    s0 = jax.random.normal(jax.random.PRNGKey(5), (env.observation_size,))
    saved = retrain.AnchorSet(jnp.tile(s0, (6, 1)), jnp.zeros((6, env.action_size)),
                              jnp.linspace(-1.0, 1.0, 6))
    state = sac.init(jax.random.PRNGKey(0))
    state = state.replace(reference_policy_params=sac.init(jax.random.PRNGKey(1)).policy_params)
    retrainer = retrain.make_retrainer(cfg, env, sac, saved)
    rstate = jax.jit(retrainer.init)(state, jax.random.PRNGKey(2))  # eager runs op by op
    b, k = cfg.batch_size, jax.random.split(jax.random.PRNGKey(3), 3)
    z = jnp.zeros(b)
    batch = Transition(jax.random.normal(k[0], (b, env.observation_size)),
                       jax.random.uniform(k[1], (b, env.action_size), minval=-1, maxval=1), z,
                       jax.random.normal(k[2], (b, env.observation_size)), z, z, jnp.ones(b),
                       z, z, z)
    _, _, m = jax.jit(retrainer.update)(state, rstate, batch, jax.random.PRNGKey(4))
    want = networks.gaussian_kl(*sac.actor.apply(state.policy_params, s0[None]),
                                *sac.actor.apply(state.reference_policy_params, s0[None]))
    np.testing.assert_allclose(m["kl_to_pretrained"], float(want[0]), rtol=1e-5)


@pytest.mark.parametrize("label_critic", ["pretrained", "current"])
def test_return_labels_bootstrap_with_the_chosen_critic(label_critic):
    # "pretrained": V(s') of pi_pre's frozen target critic, action and normaliser, whatever
    # the live networks are; "current": the live ones. Reference: returns_to_go (tested
    # against a Python loop in test_abstraction) with V computed by hand.
    from srlar_jax import abstraction, retrain

    cfg, env, sac = _srlar_parts(label_critic=label_critic)
    pre, live = sac.init(jax.random.PRNGKey(0)), sac.init(jax.random.PRNGKey(1))
    k = jax.random.split(jax.random.PRNGKey(2), 8)
    obs_size = env.observation_size
    shifted = live.normalizer.update(3.0 + jax.random.normal(k[0], (50, obs_size)))
    saved = retrain.AnchorSet(jax.random.normal(k[1], (7, obs_size)),
                              jax.random.normal(k[2], (7, env.action_size)),
                              jax.random.normal(k[3], (7,)))
    retrainer = retrain.make_retrainer(cfg, env, sac, saved)
    rstate = retrainer.init(pre, jax.random.PRNGKey(3))  # init sees pi_pre's networks
    # Retraining moved on: new policy, critic and normaliser; pi_pre stays the reference.
    state = live.replace(normalizer=shifted, reference_policy_params=pre.policy_params,
                         reference_normalizer=pre.normalizer)
    T, n = 5, 3
    trs = Transition(jax.random.normal(k[4], (T, n, obs_size)), jnp.zeros((T, n, env.action_size)),
                     jax.random.normal(k[5], (T, n)), jax.random.normal(k[6], (T, n, obs_size)),
                     (jax.random.uniform(k[7], (T, n)) < 0.2).astype(jnp.float32),
                     jnp.zeros((T, n)), jnp.zeros((T, n)), jnp.zeros((T, n)), jnp.zeros((T, n)),
                     jnp.zeros((T, n)))
    got = retrainer.label_returns(state, rstate, trs).return_to_go
    src = pre if label_critic == "pretrained" else state
    o = sac.normalize(src.normalizer, trs.next_obs)
    mean, _ = sac.actor.apply(src.policy_params, o)
    v = jnp.min(sac.critic.apply(src.target_q_params, o, jnp.tanh(mean)), axis=-1)
    want = abstraction.returns_to_go(trs.reward, trs.termination, trs.truncation, v,
                                     cfg.sac.discount)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    other = state if label_critic == "pretrained" else pre
    o = sac.normalize(other.normalizer, trs.next_obs)
    v_other = jnp.min(sac.critic.apply(other.target_q_params, o,
                                       jnp.tanh(sac.actor.apply(other.policy_params, o)[0])), -1)
    assert float(jnp.max(jnp.abs(v_other - v))) > 1e-3  # the two choices differ here


@pytest.mark.parametrize("label_ood_value,reward_scaling",
                         [("zero", 1.0), ("critic", 1.0), ("critic", 4.0)])
def test_labels_bootstrap_zero_or_the_critic_at_ood_next_states(label_ood_value, reward_scaling):
    # "zero": V(s') = 0 where the next state is OOD (pi_pre's critic was never fitted there: in
    # its training phase such a state ended the episode); "critic": the critic's value anyway.
    # The critic learnt returns of reward x sac.reward_scaling: its V is divided by that scale,
    # so a label stays on the env's reward scale. Reference: a plain Python loop over the
    # chunk, V computed by hand.
    from srlar_jax import retrain

    cfg, env, sac = _srlar_parts(reward_scaling, label_ood_value=label_ood_value)
    pre = sac.init(jax.random.PRNGKey(0))
    k = jax.random.split(jax.random.PRNGKey(4), 6)
    obs_size = env.observation_size
    saved = retrain.AnchorSet(jnp.zeros((3, obs_size)), jnp.zeros((3, env.action_size)),
                              jnp.asarray([-1.0, 2.0, 5.0]))
    retrainer = retrain.make_retrainer(cfg, env, sac, saved)
    rstate = retrainer.init(pre, jax.random.PRNGKey(3))
    state = pre.replace(reference_policy_params=pre.policy_params,
                        reference_normalizer=pre.normalizer)
    T, n = 4, 6
    ood = (jax.random.uniform(k[0], (T, n)) < 0.5).astype(jnp.float32)
    trunc = (jax.random.uniform(k[1], (T, n)) < 0.3).astype(jnp.float32)
    trs = Transition(jnp.zeros((T, n, obs_size)), jnp.zeros((T, n, env.action_size)),
                     jax.random.normal(k[2], (T, n)), jax.random.normal(k[3], (T, n, obs_size)),
                     jnp.zeros((T, n)), trunc, ood, jnp.zeros((T, n)), jnp.zeros((T, n)),
                     jnp.zeros((T, n)))
    got = np.asarray(retrainer.label_returns(state, rstate, trs).return_to_go)
    o = sac.normalize(pre.normalizer, trs.next_obs)
    v = np.asarray(jnp.min(sac.critic.apply(pre.target_q_params, o,
                                            jnp.tanh(sac.actor.apply(pre.policy_params, o)[0])),
                           axis=-1)) / reward_scaling
    assert np.abs(v).max() > 1e-3  # the two choices differ wherever ood is set
    r, g = np.asarray(trs.reward), cfg.sac.discount
    want = np.zeros((T, n))
    for e in range(n):
        z_next = 0.0
        for t in reversed(range(T)):
            boot = 0.0 if (label_ood_value == "zero" and ood[t, e] > 0) else v[t, e]
            nxt = boot if (t == T - 1 or trunc[t, e] > 0) else z_next
            want[t, e] = z_next = r[t, e] + g * nxt
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    ends = (np.arange(T)[:, None] == T - 1) | (np.asarray(trunc) > 0)
    assert (ends & (np.asarray(ood) > 0)).any()  # the data exercise a zeroed bootstrap


def test_the_prefill_is_stored_with_its_labels():
    # The trainer's init labels the prefill before storing it. The probe stays flipped, so
    # with label_ood_value "zero" its labels may all be 0; with "critic" pi_pre's value gives
    # every row a label, which shows the labels reach the buffer.
    cfg, _, _ = _srlar_parts(label_ood_value="critic")
    rs = jax.device_get(jax.jit(train.make_trainer(cfg, _pi_pre(cfg)).init)(jax.random.PRNGKey(0)))
    n = int(rs.buffer.size)
    assert n >= cfg.min_replay_size
    assert np.all(rs.buffer.data.return_to_go[:n] != 0)


def test_retraining_keeps_pi_pres_normaliser(runs):
    # retrain.freeze_normalizer (default): every method leaves the loaded statistics alone.
    for method in RUN:
        pre = _pi_pre(_tiny(method))
        rs, _ = runs[method]
        jax.tree.map(np.testing.assert_array_equal, rs.sac.normalizer, pre["normalizer"])


@pytest.mark.parametrize("reset", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_reset_temperature_starts_at_init_alpha(reset):
    # reset True in the default run: test_paper_start_loads_pi_pres_actor_only.
    cfg = _tiny("srlar")
    cfg = dataclasses.replace(cfg, retrain=dataclasses.replace(cfg.retrain, reset_temperature=reset))
    pre = {**_pi_pre(cfg), "log_alpha": np.log(np.float32(0.05))}
    rs = jax.jit(train.make_trainer(cfg, pre).init)(jax.random.PRNGKey(0))
    expected = cfg.sac.init_alpha if reset else 0.05
    np.testing.assert_allclose(np.exp(float(rs.sac.log_alpha)), expected, rtol=1e-6)
    # The rest of pi_pre is loaded either way.
    jax.tree.map(np.testing.assert_array_equal, rs.sac.policy_params, pre["policy_params"])


def test_paper_start_loads_pi_pres_actor_only():
    # SeRO's retraining start (RetrainConfig's defaults, the paper protocol): pi_pre's actor,
    # a fresh critic, alpha = init_alpha (1); the return labels still bootstrap with pi_pre's
    # target critic. The selection is the same for every method (make_trainer's `keep`).
    method = "srlar"
    cfg = _tiny(method)
    cfg = dataclasses.replace(cfg, retrain=dataclasses.replace(
        cfg.retrain, load_critic=False, reset_temperature=True))
    pre = {**_pi_pre(cfg), "log_alpha": np.log(np.float32(0.05))}
    rs = jax.jit(train.make_trainer(cfg, pre).init)(jax.random.PRNGKey(0))
    jax.tree.map(np.testing.assert_array_equal, rs.sac.policy_params, pre["policy_params"])
    jax.tree.map(np.testing.assert_array_equal, rs.sac.reference_policy_params,
                 pre["policy_params"])
    assert float(np.exp(rs.sac.log_alpha)) == pytest.approx(cfg.sac.init_alpha)
    assert any(np.abs(np.asarray(fresh) - np.asarray(loaded)).max() > 0 for fresh, loaded in
               zip(jax.tree.leaves(rs.sac.q_params), jax.tree.leaves(pre["q_params"])))
    jax.tree.map(np.testing.assert_array_equal, rs.retrain.label_q_params,
                 pre["target_q_params"])


def test_fast_preset_keeps_pi_pres_critic_and_temperature_but_not_for_sero():
    for method, start in [("srlar", (True, False)), ("sac", (True, False)), ("sero", (False, True))]:
        r = config_lib.preset("hopper", "demo", "recover", protocol="fast", method=method).retrain
        assert (r.load_critic, r.reset_temperature) == start, method
        r = config_lib.preset("ant", "full", "recover", protocol="paper", method=method).retrain
        assert (r.load_critic, r.reset_temperature) == (False, True), method


def _srlar_step_inputs(seed, **retrain_fields):
    """A tiny srlar retrainer (with `retrain_fields` changed) on a random anchor set (returns
    0..100), fresh SAC networks as pi_pre, and a random batch whose odd rows are OOD:
    (retrainer, sac state, retrain state, batch, ood)."""
    from srlar_jax import retrain

    cfg, env, sac = _srlar_parts(**retrain_fields)
    m_rows = 64
    k = jax.random.split(jax.random.PRNGKey(seed), 8)
    saved = retrain.AnchorSet(jax.random.normal(k[0], (m_rows, env.observation_size)),
                              jax.random.uniform(k[1], (m_rows, env.action_size), minval=-1, maxval=1),
                              jnp.linspace(0.0, 100.0, m_rows))
    state = sac.init(jax.random.PRNGKey(0))
    state = state.replace(reference_policy_params=state.policy_params)
    retrainer = retrain.make_retrainer(cfg, env, sac, saved)
    rstate = retrainer.init(state, jax.random.PRNGKey(2))
    b = cfg.batch_size
    z = jnp.zeros(b)
    ood = (jnp.arange(b) % 2).astype(jnp.float32)
    batch = Transition(jax.random.normal(k[2], (b, env.observation_size)),
                       jax.random.uniform(k[3], (b, env.action_size), minval=-1, maxval=1), z,
                       jax.random.normal(k[4], (b, env.observation_size)), z, z, ood,
                       jax.random.uniform(k[5], (b,), minval=0.0, maxval=100.0), z, ood)
    return retrainer, state, rstate, batch, ood


def test_aux_rewards_of_a_batch_are_what_the_step_adds_to_its_reward():
    # `Retrainer.aux_rewards` (r_aux of any rows, for probes) on the batch's own rows, with the
    # anchor key the step draws, gives the r_aux the step logs; and the step adds it only
    # where the next state is OOD (retrain.aux_reward_where "ood").
    retrainer, state, rstate, batch, ood = _srlar_step_inputs(7)
    key = jax.random.PRNGKey(4)
    _, _, m = retrainer.update(state, rstate, batch, key)
    k_anchor = jax.random.split(key, 4)[0]
    r_aux = np.asarray(retrainer.aux_rewards(state, rstate, batch, batch.obs, batch.action,
                                             k_anchor))
    assert float(m["retrain/aux_reward_defined"]) == 1.0 and r_aux.min() > 0
    np.testing.assert_allclose(float(m["retrain/aux_reward"]), r_aux.mean(), rtol=1e-5)
    np.testing.assert_allclose(float(m["retrain/aux_reward_applied"]),
                               (r_aux * np.asarray(ood)).mean(), rtol=1e-5)


def test_a_step_without_the_encoder_is_the_step_with_it_less_the_encoder_update():
    # retrain.encoder_update_every's light steps: the same r_aux and SAC update as the full
    # step on the same batch and key (both read the encoder before the step), the encoder and
    # its optimiser left as they were.
    retrainer, state, rstate, batch, _ = _srlar_step_inputs(3)
    key = jax.random.PRNGKey(5)
    full_s, full_r, full_m = retrainer.update(state, rstate, batch, key)
    light_s, light_r, light_m = retrainer.update(state, rstate, batch, key, train_encoder=False)
    assert set(light_m) == {k for k in full_m if not k.startswith("encoder/")}
    assert float(light_m["retrain/aux_reward"]) > 0
    for name, v in light_m.items():
        np.testing.assert_allclose(v, full_m[name], rtol=1e-5, atol=1e-6, err_msg=name)
    jax.tree.map(lambda a, c: np.testing.assert_allclose(a, c, rtol=1e-5, atol=1e-6),
                 light_s.policy_params, full_s.policy_params)
    jax.tree.map(np.testing.assert_array_equal, light_r.encoder_params, rstate.encoder_params)
    jax.tree.map(np.testing.assert_array_equal, light_r.encoder_opt_state, rstate.encoder_opt_state)
    assert any(not np.array_equal(a, c) for a, c in zip(
        jax.tree.leaves(full_r.encoder_params), jax.tree.leaves(rstate.encoder_params)))


def test_encoder_update_every_steps_the_encoder_on_the_first_of_each_group():
    # An iteration's updates (Trainer.stages.updates) with encoder_update_every=2 of 4 updates
    # against a Python loop over the retraining step: full, light, full, light, same keys.
    cfg = _tiny("srlar")
    cfg = dataclasses.replace(cfg, grad_updates_per_iteration=4, retrain=dataclasses.replace(
        cfg.retrain, encoder_update_every=2))
    # pi_pre as test_reset_temperature_starts_at_init_alpha[False] loads it: init's program
    # does not depend on the updates, so it comes from the compilation cache.
    trainer = train.make_trainer(cfg, {**_pi_pre(cfg), "log_alpha": np.log(np.float32(0.05))})
    rs = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    batches = jax.jit(trainer.stages.sample)(rs.buffer, jax.random.PRNGKey(1))
    key = jax.random.PRNGKey(2)
    (got_s, got_r), got_m = jax.jit(trainer.stages.updates)(rs.sac, rs.retrain, batches, key)

    step = jax.jit(trainer.retrainer.update, static_argnums=4)
    s, r, ms = rs.sac, rs.retrain, []
    for i, k in enumerate(jax.random.split(key, 4)):
        s, r, m = step(s, r, jax.tree.map(lambda x: x[i], batches), k, i % 2 == 0)
        ms.append(m)
    for a, c in zip(jax.tree.leaves((got_s, got_r)), jax.tree.leaves((s, r))):
        np.testing.assert_allclose(a, c, rtol=1e-5, atol=1e-6)
    for name, v in got_m.items():
        per_step = [m[name] for m in ms if name in m]
        assert len(per_step) == (2 if name.startswith("encoder/") else 4), name
        np.testing.assert_allclose(v, np.mean(per_step), rtol=1e-5, atol=1e-6, err_msg=name)


def test_pairs_change_only_the_encoders_step():
    # retrain.pairs "rotation" (abstraction.pairing) against "shuffle" (jax.random.permutation
    # of the same key's k_pair): the same batch embedding, so the same r_aux and SAC update;
    # Eq. 1, and with it the encoder's step, differ. The shuffle's loss is Eq. 1 on the pairs
    # (i, perm[i]), checked by rebuilding the step's rows here.
    from srlar_jax import abstraction, networks

    key = jax.random.PRNGKey(6)
    got = {}
    for pairs in ("rotation", "shuffle"):
        retrainer, state, rstate, batch, _ = _srlar_step_inputs(5, pairs=pairs)
        got[pairs] = retrainer.update(state, rstate, batch, key)
    (s_rot, r_rot, m_rot), (s_shuf, r_shuf, m_shuf) = got["rotation"], got["shuffle"]
    for name in m_rot:
        if not name.startswith("encoder/"):
            np.testing.assert_allclose(m_rot[name], m_shuf[name], rtol=1e-6, err_msg=name)
    jax.tree.map(np.testing.assert_array_equal, s_rot.policy_params, s_shuf.policy_params)
    assert float(m_rot["encoder/loss"]) != float(m_shuf["encoder/loss"])
    assert any(not np.array_equal(a, c) for a, c in zip(
        jax.tree.leaves(r_rot.encoder_params), jax.tree.leaves(r_shuf.encoder_params)))
    # The step's Eq. 1 rebuilt: its rows (the batch, then the anchor rows k_rows draws), their
    # bins and B+ flags, and each pairing's perm, through the two-set loss of Eq. 1.
    cfg, env, sac = _srlar_parts()
    r = cfg.retrain
    _, k_pair, k_rows, _ = jax.random.split(key, 4)
    b = batch.obs.shape[0]
    aset = rstate.anchor_set
    rows = jax.random.randint(k_rows, (b,), 0, aset.obs.shape[0])
    obs = sac.normalize(state.normalizer, jnp.concatenate([batch.obs, aset.obs[rows]]))
    act = jnp.concatenate([batch.action, aset.action[rows]])
    rng = rstate.return_range
    bins = abstraction.bin_index(jnp.concatenate([batch.return_to_go, aset.return_to_go[rows]]),
                                 rng.r_min, rng.r_max, r.num_bins)
    pos = abstraction.is_positive(bins, r.num_bins, r.num_positive_bins)
    enc = networks.Encoder(r.embed_dim, tuple(r.encoder_hidden))
    disc = networks.Discriminator(tuple(r.discriminator_hidden))
    loss = abstraction.make_contrastive_loss(enc, disc, r.lambda1, r.lambda2, r.distance)
    for pairs, perm in (("rotation", abstraction.pairing(2 * b)),
                        ("shuffle", jax.random.permutation(k_pair, 2 * b))):
        want, _ = loss(rstate.encoder_params, obs, act, obs[perm], act[perm], bins, bins[perm],
                       pos, pos[perm])
        np.testing.assert_allclose(float(got[pairs][2]["encoder/loss"]), float(want),
                                   rtol=1e-5, err_msg=pairs)


def _methods_step_inputs(seed):
    """`_srlar_step_inputs` with retrain.methods set (srlar's program, the KL of Eq. 3 at beta
    0.1): (retrainer, SAC, Eq. 3's actor term as the program's, sac state, retrain state,
    batch, ood)."""
    from srlar_jax import retrain

    _, state, rstate, batch, ood = _srlar_step_inputs(seed)
    base, env, sac = _srlar_parts()
    cfg = dataclasses.replace(base, num_seeds=4, retrain=dataclasses.replace(
        base.retrain, methods=("srlar", "aux_only", "kl_only", "sac")))
    r = cfg.retrain
    kl = retrain.kl_term(sac, r.kl_beta, r.kl_where, r.kl_start_update, r.kl_log_std_floor)
    retrainer = retrain.make_retrainer(cfg, env, sac, rstate.anchor_set)
    assert retrainer.init(state, jax.random.PRNGKey(2)).switches.tolist() == [1.0, 1.0]
    # pi_pre apart from the policy, so that the KL and its gradient are not 0.
    state = state.replace(reference_policy_params=sac.init(jax.random.PRNGKey(99)).policy_params)
    return retrainer, sac, kl, state, rstate, batch, ood


def test_a_seeds_method_switches_its_aux_reward_and_kl():
    # retrain.methods: one srlar program, each seed's (Eq. 2 on, Eq. 3's beta) from its block.
    # Each seed's SAC step equals SAC's own step on the batch its method would see: the reward
    # with r_aux where the next state is OOD (srlar, aux_only) or without, the actor loss with
    # the KL at the block's beta (srlar, kl_only; srlar again at retrain.kl_betas' 0.01) or
    # without; the key is the one the step hands SAC.
    from srlar_jax import retrain

    retrainer, sac, kl, state, rstate, batch, ood = _methods_step_inputs(11)
    key = jax.random.PRNGKey(6)
    step = jax.jit(retrainer.update)
    k_anchor, _, _, k_sac = jax.random.split(key, 4)
    r_aux = retrainer.aux_rewards(state, rstate, batch, batch.obs, batch.action, k_anchor)
    sac_steps = {0.1: jax.jit(functools.partial(sac.update, actor_term=kl)),
                 0.01: jax.jit(functools.partial(sac.update, actor_term=retrain.kl_term(
                     sac, 0.01, "in_distribution", 0, -5.0))),
                 0.0: jax.jit(sac.update)}
    policies = []
    blocks = [(m, 0.1 if methods.get(m).kl else 0.0) for m in methods.SRLAR_PROGRAM]
    for method, beta in blocks + [("srlar", 0.01)]:
        aux_on = float(methods.get(method).aux_reward)
        got, _, m = step(state, rstate.replace(switches=jnp.asarray([aux_on, beta])), batch, key)
        seen = batch.replace(reward=batch.reward + aux_on * ood * r_aux)
        want, _ = sac_steps[beta](state, seen, k_sac)
        for a, b in zip(jax.tree.leaves((got.policy_params, got.q_params, got.log_alpha)),
                        jax.tree.leaves((want.policy_params, want.q_params, want.log_alpha))):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, err_msg=method)
        np.testing.assert_allclose(float(m["retrain/aux_reward_applied"]),
                                   float(jnp.mean(aux_on * ood * r_aux)), rtol=1e-5, atol=1e-8)
        policies.append(jax.tree.leaves(got.policy_params)[0])
    # The five steps differ: each switch and beta changes the update.
    assert len({np.asarray(p).tobytes() for p in policies}) == 5


def test_srlars_switches_on_leave_its_step_as_it_is_without_methods():
    # A srlar seed of a retrain.methods run takes, bit for bit, the step of a srlar run.
    retrainer, sac, _, state, rstate, batch, _ = _methods_step_inputs(12)
    from srlar_jax import retrain

    cfg, env, _ = _srlar_parts()
    alone = retrain.make_retrainer(cfg, env, sac, rstate.anchor_set)
    key = jax.random.PRNGKey(8)
    got = retrainer.update(state, rstate.replace(switches=jnp.asarray([1.0, cfg.retrain.kl_beta])),
                           batch, key)
    want = alone.update(state, rstate.replace(switches=None), batch, key)
    for a, b in zip(jax.tree.leaves(got[:2]), jax.tree.leaves(want[:2])):
        np.testing.assert_array_equal(a, b)


def test_methods_run_in_blocks_of_seeds_with_the_same_keys():
    cfg = dataclasses.replace(_tiny("srlar"), num_seeds=6, retrain=dataclasses.replace(
        _tiny("srlar").retrain, methods=("srlar", "sac", "kl_only")))
    assert cfg.retrain.seed_methods(6) == ("srlar", "srlar", "sac", "sac", "kl_only", "kl_only")
    keys = np.asarray(train.seed_keys(cfg))
    alone = np.asarray(train.seed_keys(dataclasses.replace(cfg, num_seeds=2, retrain=_tiny("srlar").retrain)))
    for block in range(3):
        np.testing.assert_array_equal(keys[2 * block: 2 * block + 2], alone)
    # The compiled start sets them (with a saved anchor set: no physics in start).
    from srlar_jax import retrain

    env = envs.make(cfg.env, "train", cfg.episode_length, model=cfg.model)
    k = jax.random.split(jax.random.PRNGKey(3), 2)
    anchors = retrain.AnchorSet(jax.random.normal(k[0], (16, env.observation_size)),
                                jax.random.uniform(k[1], (16, env.action_size)), jnp.arange(16.0))
    trainer = train.make_trainer(cfg, {**_pi_pre(cfg), "anchor_set": anchors})
    start = train.compiled_seed_functions(trainer)[0]
    switches = start(train.seed_keys(cfg)).retrain.switches
    b = cfg.retrain.kl_beta
    np.testing.assert_allclose(switches, [[1, b], [1, b], [0, 0], [0, 0], [0, b], [0, b]])
    swept = dataclasses.replace(cfg, retrain=dataclasses.replace(
        cfg.retrain, methods=("srlar", "srlar", "sac"), kl_betas=(0.1, 0.01, 0.0)))
    assert swept.retrain.seed_labels(6) == ("srlar beta 0.1",) * 2 + ("srlar beta 0.01",) * 2 + (
        "sac",) * 2
    np.testing.assert_allclose(train.with_seed_methods(swept, start(train.seed_keys(cfg)))
                               .retrain.switches, [[1, .1], [1, .1], [1, .01], [1, .01], [0, 0], [0, 0]])
    # A checkpoint from before the per-seed beta holds (aux on, KL on) as 0 or 1: a resume
    # sets the config's betas again (runner.run applies with_seed_methods to what it restores).
    old = start(train.seed_keys(cfg))
    old = old.replace(retrain=old.retrain.replace(switches=jnp.asarray([[1.0, 1.0]] * 2 + [[0.0, 0.0]] * 2
                                                                       + [[0.0, 1.0]] * 2)))
    np.testing.assert_allclose(train.with_seed_methods(cfg, old).retrain.switches,
                               [[1, b], [1, b], [0, 0], [0, 0], [0, b], [0, b]])
    with pytest.raises(ValueError, match="retrain.methods"):
        train.make_train(cfg, _pi_pre(cfg))
    with pytest.raises(ValueError, match="retrain.methods"):
        trainer.init(jax.random.PRNGKey(0))


@pytest.mark.parametrize("methods, fields, match", [
    (("srlar", "sero"), {}, "can hold"),
    (("srlar", "srlar"), {}, "once"),
    (("srlar", "sac"), {"num_seeds": 3}, "multiple"),
    (("srlar", "sac"), {"phase": "train"}, "phase recover"),
    (("srlar", "sac"), {"method": "sac"}, "leave retrain.method at srlar"),
    (("srlar", "sac"), {"kl_betas": (0.1,)}, "one beta per method"),
    (("srlar", "aux_only"), {"kl_betas": (0.1, 0.1)}, "aux_only has no KL of Eq. 3: give it 0"),
    (("srlar", "srlar"), {"kl_betas": (0.1, 0.1)}, "once per beta"),
    (("srlar", "srlar"), {"kl_betas": (0.1, 0.1000001)}, "first 6 digits"),
    (("srlar", "kl_only"), {"kl_betas": (0.1, -1.0)}, "finite numbers >= 0"),
    ((), {"kl_betas": (0.1,)}, "retrain.kl_beta"),
])
def test_bad_retrain_methods_are_refused_by_name(methods, fields, match):
    base = _tiny("srlar")
    fields = dict(fields)
    retrain_fields = {"methods": methods, **{k: fields.pop(k) for k in ("method", "kl_betas")
                                             if k in fields}}
    with pytest.raises(config_lib.ConfigError, match=match):
        dataclasses.replace(base, num_seeds=fields.pop("num_seeds", 2),
                            retrain=dataclasses.replace(base.retrain, **retrain_fields), **fields)


def _whole_run(cfg):
    """`cfg` run as the CLI runs it (start, the prefill, each chunk): (final run state, each
    chunk's metrics stacked over chunks, the chunk program's traces)."""
    trainer = train.make_trainer(cfg, _pi_pre(cfg))
    start, chunk = train.compiled_seed_functions(trainer)
    before = train.TRACE_COUNTS["run_chunk"]
    rs, _ = chunk(start(train.seed_keys(cfg)), train.prefill_flag(trainer, True))
    ms = []
    for _ in range(cfg.num_chunks):
        rs, m = chunk(rs, train.prefill_flag(trainer, False))
        ms.append(m)
    out = jax.device_get((rs, jax.tree.map(lambda *x: np.stack(x, axis=1), *ms)))
    return (*out, train.TRACE_COUNTS["run_chunk"] - before)


def test_a_beta_sweep_program_equals_a_run_at_each_of_its_betas():
    # --retrain.methods srlar srlar --retrain.kl-betas 0.1 0.01: one program, one trace for its
    # prefill and chunks; its second block is, to float tolerance, the run of srlar alone at
    # kl_beta 0.01 (same keys), metrics and networks. (Its first block's step is srlar's at
    # kl_beta 0.1 bit for bit: test_srlars_switches_on_leave_its_step_as_it_is_without_methods.)
    base = _tiny("srlar")  # the KL on every state: the probe's flipped runs see few others
    base = dataclasses.replace(base, retrain=dataclasses.replace(base.retrain, kl_where="everywhere"))
    sweep = dataclasses.replace(base, num_seeds=2, retrain=dataclasses.replace(
        base.retrain, methods=("srlar", "srlar"), kl_betas=(0.1, 0.01)))
    alone = dataclasses.replace(base, retrain=dataclasses.replace(base.retrain, kl_beta=0.01))
    rs_s, m_s, traces = _whole_run(sweep)
    rs_a, m_a, _ = _whole_run(alone)
    assert traces == 1
    close = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)  # noqa: E731
    jax.tree.map(lambda s, a: close(s[1], a[0]), rs_s.sac.policy_params, rs_a.sac.policy_params)
    for k in m_a:
        np.testing.assert_allclose(m_s[k][1], m_a[k][0], rtol=1e-3, atol=1e-3, err_msg=k)
    # The two betas make two runs (the same keys otherwise).
    p = jax.tree.leaves(rs_s.sac.policy_params)[0]
    assert not np.allclose(p[0], p[1])
    assert m_s["sac/kl_to_pretrained"][0, -1] != m_s["sac/kl_to_pretrained"][1, -1]
