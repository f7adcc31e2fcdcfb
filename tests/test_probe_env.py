"""The probe task (no MuJoCo) that the trainer tests run on: its dynamics against a numpy
loop, and the two phases' rules (the same code as the MuJoCo tasks')."""

import jax
import jax.numpy as jnp
import numpy as np

from srlar_jax import config as config_lib, envs


def _numpy_step(q, qd, a, env):
    a = np.clip(a, -1, 1)
    acc = np.array([env.push * a[0] * max(np.cos(q[1]), 0.0),
                    env.torque * a[1] - env.well * np.sin(2 * q[1])])
    qd = qd + env.dt * (acc - env.damping * qd)
    return q + env.dt * qd, qd


def _rollout(env, actions, state):
    step = jax.jit(env.step)
    out = []
    for a in actions:
        state = step(state, jnp.asarray(a, jnp.float32))
        out.append(jax.device_get(state))
    return out


def test_probe_dynamics_match_a_numpy_loop():
    env = envs.make("probe", "train")
    actions = np.random.default_rng(0).uniform(-1.2, 1.2, size=(30, 2))
    state = env.reset(jax.random.PRNGKey(1))
    q, qd = np.asarray(state.pipeline_state.q, np.float64), np.asarray(state.pipeline_state.qd, np.float64)
    for s, a in zip(_rollout(env, actions, state), actions):
        x0 = q[0]
        q, qd = _numpy_step(q, qd, a, env)
        np.testing.assert_allclose(s.pipeline_state.q, q, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(s.obs, np.concatenate([np.cos(q[1:]), np.sin(q[1:]), qd]),
                                   rtol=1e-4, atol=1e-5)
        v = (q[0] - x0) / env.dt
        np.testing.assert_allclose(s.metrics["true_reward"], v + 1 - 0.5 * np.sum(a**2),
                                   rtol=1e-4, atol=1e-4)


def test_probe_recovers_under_full_torque_and_stays_flipped_without_it():
    env = envs.make("probe", "recover", episode_length=200)
    start = env.reset(jax.random.PRNGKey(0))
    assert float(start.metrics["ood"]) == 1.0 and float(start.info["returned"]) == 0.0
    idle = _rollout(env, np.zeros((100, 2)), start)
    assert all(float(s.metrics["ood"]) == 1.0 and float(s.reward) == 0.0 for s in idle)
    assert all(float(s.done) == 0.0 for s in idle)  # OOD ends an episode only after a return
    up = _rollout(env, np.tile([1.0, -1.0], (100, 1)), start)
    back = [float(s.info["returned"]) for s in up]
    assert 0 < back.index(1.0) < 60 and all(b == 1.0 for b in back[back.index(1.0):])


def test_probe_training_phase_terminates_when_it_tips_over():
    env = envs.make("probe", "train")
    tip = _rollout(env, np.tile([0.0, 1.0], (80, 1)), env.reset(jax.random.PRNGKey(0)))
    ends = [float(s.info["termination"]) for s in tip]
    assert 1.0 in ends and float(tip[ends.index(1.0)].metrics["ood"]) == 1.0


def test_probe_has_presets_on_its_own_model():
    for protocol in config_lib.PROTOCOLS:
        cfg = config_lib.preset("probe", "demo", protocol=protocol)
        assert cfg.model == "point" and cfg.env == "probe"
    assert "probe" in envs.known_envs() and "probe" not in envs.TASKS
