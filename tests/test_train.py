"""The trainer: determinism, seeds as a vmap, no recompiles, presets (the CLI: test_train_cli.py)."""

import dataclasses
import functools

import jax
import numpy as np
import pytest

from srlar_jax import config as config_lib, train
from srlar_jax.sac import SACConfig

TINY = config_lib.Config(
    env="probe", phase="train", num_envs=4, num_seeds=2, total_env_steps=4 * 2 * 24 + 64,
    episode_length=40, unroll_length=2, grad_updates_per_iteration=2, batch_size=32,
    buffer_size=512, min_replay_size=64, num_evals=2, num_eval_envs=2,
    sac=SACConfig(policy_hidden=(16,), critic_hidden=(16,)), model="point")


@pytest.fixture(scope="module")
def runs():
    """Each seed run alone through init + chunks (one compile), twice, and all seeds through
    the pure `make_train(config)` vmapped over keys (a second compile)."""
    trainer = train.make_trainer(TINY)
    init, chunk = jax.jit(trainer.init), jax.jit(trainer.run_chunk)
    keys = train.seed_keys(TINY)
    before = train.TRACE_COUNTS["run_chunk"]

    def chunked(key):
        rs, ms = init(key), []
        for _ in range(TINY.num_chunks):
            rs, m = chunk(rs)
            ms.append(m)
        return jax.device_get((rs, jax.tree.map(lambda *x: np.stack(x), *ms)))

    singles = [chunked(k) for k in keys]
    again = chunked(keys[0])
    traces = train.TRACE_COUNTS["run_chunk"] - before
    vmapped = jax.device_get(jax.jit(jax.vmap(train.make_train(TINY)))(keys))
    # The CLI's path: all seeds from `start`, the prefill as the chunk program's first call,
    # the chunk's training and its evaluation as two programs.
    v_start, _ = train.compiled_seed_functions(trainer)
    train_chunk, evaluate = train.compiled_chunk_parts(trainer)
    before = dict(train.TRACE_COUNTS)
    rs, ms = v_start(keys), []
    started = jax.device_get(rs)
    rs, prefill_metrics, _ = train_chunk(rs, train.prefill_flag(trainer, True))
    prefilled = jax.device_get(rs)
    for _ in range(TINY.num_chunks):
        rs, m, k_eval = train_chunk(rs, train.prefill_flag(trainer, False))
        m.update(evaluate(rs.sac, k_eval))
        ms.append(m)
    parts = jax.device_get((rs, jax.tree.map(lambda *x: np.stack(x, axis=1), *ms)))
    part_traces = {k: train.TRACE_COUNTS[k] - before.get(k, 0) for k in ("run_chunk", "evaluate")}
    return dict(singles=singles, again=again, vmapped=vmapped, traces=traces, parts=parts,
                part_traces=part_traces, started=started, prefilled=prefilled,
                prefill_metrics=jax.device_get(prefill_metrics),
                inits=[jax.device_get(init(k)) for k in keys])


def test_config_sizes_are_consistent():
    assert TINY.num_chunks == 2 and TINY.iterations_per_chunk == 12
    assert TINY.prefill_iterations * TINY.steps_per_iteration >= TINY.min_replay_size


def test_chunk_is_traced_once(runs):
    # Three runs of 2 chunks each called the jitted chunk 6 times: one trace, no recompiles.
    assert runs["traces"] == 1


def test_same_key_gives_identical_parameters(runs):
    jax.tree.map(np.testing.assert_array_equal, runs["singles"][0], runs["again"])


def test_vmapped_seeds_equal_single_runs(runs):
    rs_v, m_v = runs["vmapped"]
    for i, (rs, m) in enumerate(runs["singles"]):
        mine = jax.tree.map(lambda x: x[i], rs_v.sac.policy_params)
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5),
                     mine, rs.sac.policy_params)
        np.testing.assert_allclose(m_v["eval/return"][i], m["eval/return"], rtol=1e-3, atol=1e-3)
        assert int(m_v["env_steps"][i][-1]) == int(m["env_steps"][-1])
    # Different seeds really differ.
    p0, p1 = (jax.tree.leaves(r[0].sac.policy_params)[0] for r in runs["singles"])
    assert not np.allclose(p0, p1)


def test_chunk_in_two_programs_equals_the_chunk(runs):
    # train_chunk then evaluate_chunk (compiled apart, as the CLI runs them) compute what
    # run_chunk computes: the same final networks and the same metrics, chunk by chunk.
    (rs_p, m_p), (rs_v, m_v) = runs["parts"], runs["vmapped"]
    assert runs["part_traces"] == {"run_chunk": 1, "evaluate": 1}
    assert set(m_p) == set(m_v)
    close = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    jax.tree.map(close, rs_p.sac.policy_params, rs_v.sac.policy_params)
    for k in m_v:
        np.testing.assert_allclose(m_p[k], m_v[k], rtol=1e-3, atol=1e-3, err_msg=k)


@pytest.mark.parametrize("episode_length", [40, 16])
def test_riding_evaluation_equals_the_evaluation_and_leaves_training_unchanged(episode_length):
    # 40: the chunk's 24 env steps per env leave 16 for the evaluation to finish alone; 16:
    # the chunk outlasts an episode and the steps after it are not counted.
    cfg = dataclasses.replace(TINY, num_seeds=1, episode_length=episode_length)
    trainer = train.make_trainer(cfg)
    rs = jax.jit(trainer.init)(jax.random.PRNGKey(3))
    rs = jax.jit(trainer.run_chunk)(rs)[0]  # a policy that has trained a chunk
    plain, plain_metrics, _ = jax.jit(trainer.train_chunk)(rs)
    alone = jax.jit(trainer.evaluate_chunk)(rs.sac, train.riding_key(rs))
    riding, riding_metrics, evaluation = jax.jit(trainer.train_chunk_riding)(rs)
    equal = functools.partial(jax.tree.map, np.testing.assert_array_equal)
    equal(jax.device_get(riding), jax.device_get(plain))
    equal(jax.device_get(riding_metrics), jax.device_get(plain_metrics))
    # The same episodes; the sums may round apart in the last bit (other fusions).
    jax.tree.map(functools.partial(np.testing.assert_allclose, rtol=1e-5, atol=1e-6),
                 jax.device_get(evaluation), jax.device_get(alone))
    assert 0 < float(alone["eval/episode_length"]) <= episode_length


def test_prefill_in_the_chunk_program_equals_init(runs):
    # The CLI prefills with the chunk's own program (its prefill flag True) from `start`'s
    # state; `init` prefills in a program of its own. Same buffer, envs, networks and key.
    started, prefilled = runs["started"], runs["prefilled"]
    assert np.all(started.env_steps == 0) and np.all(started.buffer.size == 0)
    n = TINY.prefill_iterations * TINY.steps_per_iteration
    assert np.all(prefilled.env_steps == n) and np.all(prefilled.buffer.size == n)
    assert np.all(runs["prefill_metrics"]["sac/critic_loss"] == 0)  # no update ran
    for i, init in enumerate(runs["inits"]):
        mine = jax.tree.map(lambda x: x[i], prefilled)
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6),
                     mine, init)
    # The prefill leaves the networks as `start` made them.
    jax.tree.map(np.testing.assert_array_equal, started.sac.policy_params,
                 prefilled.sac.policy_params)


def test_metrics_are_finite_and_counted(runs):
    rs, m = runs["singles"][0]
    assert int(m["env_steps"][-1]) == TINY.total_env_steps
    assert int(rs.sac.num_updates) == TINY.num_chunks * TINY.iterations_per_chunk * 2
    for k, v in m.items():
        assert np.all(np.isfinite(v)), k
    assert np.all(m["eval/episode_length"] >= 1)


@pytest.mark.parametrize("field,value", [
    ("batch_size", 100_000), ("num_envs", 0), ("episode_length", 0), ("env", "humanoid"),
    ("min_replay_size", -1), ("total_env_steps", 0)])
def test_invalid_config_names_the_field(field, value):
    with pytest.raises(config_lib.ConfigError, match=f"'{field}'"):
        dataclasses.replace(config_lib.preset("hopper", "demo", protocol="fast"), **{field: value})


@pytest.mark.parametrize("field,value", [("learning_rate", 0.0), ("learning_rate", -1e-3),
                                         ("discount", 1.5), ("tau", 0.0)])
def test_invalid_sac_config_names_the_field(field, value):
    with pytest.raises(config_lib.ConfigError, match=f"'sac.{field}'"):
        config_lib.preset("hopper", "demo", sac=SACConfig(**{field: value}), protocol="fast")


def test_presets_pick_size_from_devices():
    assert config_lib.detect_size() == ("demo" if jax.default_backend() == "cpu" else "full")
    demo = config_lib.preset("ant", "demo", protocol="fast")
    assert demo.num_envs < config_lib.preset("ant", "full", protocol="fast").num_envs


@pytest.mark.parametrize("size", ["full", "demo"])
@pytest.mark.parametrize("phase", ["train", "recover"])
def test_paper_protocol_is_seros_scripts(size, phase):
    # One update of batch 256 per env step, a 10k (demo: 1k) uniform random warm-up without
    # action hold, alpha lr 3e-5, no normaliser, SeRO's model, the actor-only retraining start.
    cfg = config_lib.preset("ant", size, phase)
    assert cfg.grad_updates_per_iteration == cfg.num_envs * cfg.unroll_length
    assert cfg.batch_size == 256 and cfg.prefill_action_repeat == 1
    assert (cfg.sac.learning_rate, cfg.sac.alpha_learning_rate, cfg.sac.discount,
            cfg.sac.tau, cfg.sac.init_alpha) == (3e-4, 3e-5, 0.99, 0.005, 1.0)
    assert not cfg.sac.normalize_observations
    assert (cfg.retrain.load_critic, cfg.retrain.reset_temperature) == (False, True)
    assert cfg.model == "sero"
    if size == "full":
        assert (cfg.total_env_steps, cfg.buffer_size, cfg.min_replay_size) == (10**6, 10**6, 10**4)
        assert cfg.prefill_iterations * cfg.steps_per_iteration == 10**4
        assert cfg.episode_length == 1000
    with pytest.raises(config_lib.ConfigError, match="'protocol'"):
        config_lib.preset("ant", size, phase, protocol="slow")


def test_full_planar_training_phase_takes_one_update_per_4_env_steps():
    """The Hopper's and Walker2d's training-phase row (_TRAIN_FULL) applies to their training
    phase only; the Ant keeps its _FULL row."""
    def updates_per_env_step(cfg):
        return cfg.grad_updates_per_iteration / (cfg.num_envs * cfg.unroll_length)

    train_cfg = config_lib.preset("hopper", "full", "train", protocol="fast")
    assert updates_per_env_step(train_cfg) == 1 / 4
    assert (train_cfg.num_envs, train_cfg.batch_size) == (128, 256)
    recover = config_lib.preset("hopper", "full", "recover", protocol="fast")
    assert (recover.num_envs, recover.batch_size, recover.grad_updates_per_iteration) == \
        (2048, 4096, 8)
    walker = config_lib.preset("walker2d", "full", "train", protocol="fast")
    assert updates_per_env_step(walker) == 1 / 4
    assert config_lib.preset("walker2d", "full", "recover", protocol="fast").num_envs == 2048
    ant = config_lib.preset("ant", "full", "train", protocol="fast")
    assert updates_per_env_step(ant) == 8 / 1024


def test_prefill_holds_each_random_action_for_its_repeat():
    cfg = config_lib.preset("probe", "demo", "train", num_envs=4, min_replay_size=24,
                            total_env_steps=400, num_evals=2, episode_length=100,
                            batch_size=8, buffer_size=1000, prefill_action_repeat=3,
                            sac=SACConfig(policy_hidden=(8,), critic_hidden=(8,)), protocol="fast")
    trainer = train.make_trainer(cfg)
    rs = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    n = int(rs.buffer.size)
    assert n == 24
    a = np.asarray(rs.buffer.data.action[:n]).reshape(n // 4, 4, -1)  # (step, env, action)
    for t in range(a.shape[0]):
        np.testing.assert_array_equal(a[t], a[3 * (t // 3)])  # held within a block of 3
    assert np.all(np.abs(a[3] - a[0]) > 0)  # and drawn anew for the next block
    assert np.all(np.abs(a) <= 1)
