"""Recovery environments: collision models, physics of the spawn poses, OOD rules."""

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from srlar_jax import envs

# MuJoCo contacts are soft: an impact pushes a body a few millimetres into the floor before
# the constraint pushes back. Brax's bundled models let a flipped Ant fall ~0.4 m through it.
PENETRATION_TOL = 0.025


def _collides_with_floor(model: mujoco.MjModel) -> np.ndarray:
    floor = np.flatnonzero(model.geom_type == int(mujoco.mjtGeom.mjGEOM_PLANE))
    assert len(floor) == 1
    f = floor[0]
    ct, ca = model.geom_contype, model.geom_conaffinity
    hit = ((ct & ca[f]) != 0) | ((ct[f] & ca) != 0)
    return np.delete(hit, f)


@pytest.mark.parametrize("name", envs.TASKS)
def test_every_body_geom_collides_with_the_floor(name):
    env = envs.make(name, "train")
    assert _collides_with_floor(env.mj_model).all()


def test_brax_bundled_ant_does_not_collide():
    # The reason we ship our own models: the check above fails on Brax's Ant.
    import pathlib

    import brax
    path = pathlib.Path(brax.__file__).parent / "envs" / "assets" / "ant.xml"
    model = mujoco.MjModel.from_xml_path(str(path))
    assert not _collides_with_floor(model).all()


@functools.lru_cache(maxsize=None)
def _zero_action_rollout(name, steps=200):
    env = envs.make(name, "recover")

    @jax.jit
    def run(key):
        state = env.reset(key)

        def one(s, _):
            s = env.step(s, jnp.zeros(env.action_size))
            out = dict(low=env.lowest_point(s.pipeline_state), reward=s.reward,
                       true_reward=s.metrics["true_reward"], ood=s.metrics["ood"],
                       done=s.done, finite=jnp.all(jnp.isfinite(s.pipeline_state.q)))
            return s, out

        s0_low = env.lowest_point(state.pipeline_state)
        _, traj = jax.lax.scan(one, state, None, length=steps)
        return s0_low, traj

    return jax.device_get(run(jax.random.PRNGKey(0)))


@pytest.mark.parametrize("name", envs.TASKS)
def test_spawn_pose_rests_on_the_floor_and_stays_finite(name):
    s0_low, traj = _zero_action_rollout(name)
    # The spawn pose touches the floor without interpenetration ...
    assert 0.0 <= s0_low < 0.01
    # ... and the body stays on (not in, not through) the floor, finite, for 200 steps.
    assert traj["finite"].all()
    assert traj["low"].min() > -PENETRATION_TOL, traj["low"].min()
    assert traj["low"].max() < 1.0


def test_flipped_ant_under_zero_action_earns_zero_but_records_true_reward():
    _, traj = _zero_action_rollout("ant")
    assert traj["ood"].all()  # a passive flipped Ant stays on its back
    assert np.all(traj["reward"] == 0.0)
    # Task reward of a resting Ant: healthy bonus 1, no velocity, no control cost.
    np.testing.assert_allclose(traj["true_reward"][-50:], 1.0, atol=0.05)
    assert not traj["done"].any()  # never returned, so OOD does not end the episode


@pytest.mark.parametrize("name", envs.TASKS)
def test_normal_resets_in_distribution_and_recovery_resets_ood(name):
    keys = jax.random.split(jax.random.PRNGKey(1), 64)
    normal = jax.jit(jax.vmap(envs.make(name, "train").reset))(keys)
    recover = jax.jit(jax.vmap(envs.make(name, "recover").reset))(keys)
    assert np.all(np.asarray(normal.metrics["ood"]) == 0)
    assert np.all(np.asarray(normal.info["returned"]) == 1)
    assert np.all(np.asarray(recover.metrics["ood"]) == 1)
    assert np.all(np.asarray(recover.info["returned"]) == 0)


def test_ant_ood_predicate_on_orientations():
    env = envs.make("ant", "train")
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    ps = state.pipeline_state

    def with_quat(angle, axis):
        half = angle / 2
        quat = np.concatenate([[np.cos(half)], np.sin(half) * np.asarray(axis, float)])
        return ps.replace(q=ps.q.at[3:7].set(quat))

    x_pos = ps.x.pos
    for angle, ood in [(0.0, False), (1.4, False), (1.7, True), (np.pi, True)]:
        for axis in ([1, 0, 0], [0, 1, 0]):
            assert bool(env.is_ood(with_quat(angle, axis))) == ood, (angle, axis)
    # Height rule: torso below 0.2 or above 1.5 is OOD.
    low = ps.replace(x=ps.x.replace(pos=x_pos.at[0, 2].set(0.1)))
    high = ps.replace(x=ps.x.replace(pos=x_pos.at[0, 2].set(1.6)))
    assert bool(env.is_ood(low)) and bool(env.is_ood(high))


def test_halfcheetah_ood_wraps_the_pitch():
    env = envs.make("halfcheetah", "train")
    ps = jax.jit(env.reset)(jax.random.PRNGKey(0)).pipeline_state
    for pitch, ood in [(0.0, False), (1.5, False), (1.6, True), (-1.6, True),
                       (2 * np.pi + 0.3, False), (2 * np.pi - 0.3, False), (np.pi, True)]:
        assert bool(env.is_ood(ps.replace(q=ps.q.at[2].set(pitch)))) == ood, pitch


def test_halfcheetah_spawn_is_seros_pose():
    # SeRO's HalfCheetahOODEnv.init_qpos (rootx, rootz, rooty, bthigh, ...): on its back at
    # rooty -165 degrees with the back thigh bent to 60 degrees, every other joint straight;
    # only the root height is ours (rested on the floor).
    q = np.asarray(envs.make("halfcheetah", "recover")._spawn_q, np.float64)
    np.testing.assert_allclose(q[2:], np.deg2rad([-165.0, 60.0, 0, 0, 0, 0, 0]), atol=1e-6)
    assert q[0] == 0.0


def test_halfcheetah_observes_the_wrapped_pitch():
    # A cheetah turned over backwards has rooty near -2 pi + small; it is observed as the
    # same pose near 0 (SeRO's observation), and other entries are untouched.
    env = envs.make("halfcheetah", "recover")
    ps = jax.jit(env.reset)(jax.random.PRNGKey(0)).pipeline_state
    for pitch in (0.3, -1.2, 2.9):
        for turns in (-1, 0, 1):
            obs = np.asarray(env.observe(ps.replace(q=ps.q.at[2].set(pitch + 2 * np.pi * turns))))
            ref = np.asarray(env.observe(ps.replace(q=ps.q.at[2].set(pitch))))
            np.testing.assert_allclose(obs, ref, atol=1e-5)
            assert abs(obs[1] - pitch) < 1e-5  # obs = q[1:], so the pitch is entry 1


def test_halfcheetah_mass_is_gyms_without_settotalmass():
    # gym's half_cheetah.xml sets settotalmass="14": the masses and inertias computed from the
    # geoms at the default density (1000) are scaled so that the total is 14 kg. MuJoCo 4
    # deprecates the attribute, so our file states the scaled density instead; the compiled
    # model must be the scaled one (float64 rounding apart).
    text = (envs.ASSETS / "half_cheetah.xml").read_text()
    compiler = next(line for line in text.splitlines() if "<compiler" in line)
    assert "settotalmass" not in compiler
    ours = mujoco.MjModel.from_xml_string(text)
    unscaled = mujoco.MjModel.from_xml_string(text.replace('density="660.8849500774736" ', ""))
    scale = 14.0 / unscaled.body_mass.sum()
    assert abs(scale - 0.66088495) < 1e-8  # the attribute above did come out
    assert abs(ours.body_mass.sum() - 14.0) < 1e-12
    np.testing.assert_allclose(ours.body_mass, scale * unscaled.body_mass, rtol=1e-14)
    np.testing.assert_allclose(ours.body_inertia, scale * unscaled.body_inertia, rtol=1e-14)
    np.testing.assert_allclose(ours.body_ipos, unscaled.body_ipos, rtol=1e-14, atol=1e-16)


def _step(env, state):
    return jax.jit(env.step)(state, jnp.zeros(env.action_size))


def test_termination_rules_on_constructed_states():
    train_env, rec_env = envs.make("ant", "train"), envs.make("ant", "recover")
    flipped = jax.jit(rec_env.reset)(jax.random.PRNGKey(0))
    # Recovery, never returned: OOD does not end the episode; reward 0.
    s = _step(rec_env, flipped)
    assert float(s.info["termination"]) == 0 and float(s.done) == 0 and float(s.reward) == 0
    # Recovery, returned earlier in the episode: an OOD state ends it (termination, not
    # truncation).
    s = _step(rec_env, flipped.replace(info={**flipped.info, "returned": jnp.ones(())}))
    assert float(s.info["termination"]) == 1 and float(s.info["truncation"]) == 0
    assert float(s.done) == 1
    # Training phase: any OOD state terminates.
    s = _step(train_env, flipped.replace(info={**flipped.info, "returned": jnp.ones(())}))
    assert float(s.info["termination"]) == 1
    # Termination wins over the time limit: both on the last step -> termination only.
    last = flipped.replace(info={**flipped.info, "returned": jnp.ones(()),
                                 "steps": jnp.asarray(999.0)})
    s = _step(rec_env, last)
    assert float(s.info["termination"]) == 1 and float(s.info["truncation"]) == 0


def test_transition_flags_the_ood_of_both_of_its_states():
    # obs_ood is the state's own flag (the KL of Eq. 3 uses it), ood the next state's (the
    # reward zeroing and the aux rewards use it): a turn-over step is (1, 0), a fall (0, 1).
    flipped = jax.jit(envs.make("ant", "recover").reset)(jax.random.PRNGKey(0))
    upright = jax.jit(envs.make("ant", "train").reset)(jax.random.PRNGKey(0))
    a = jnp.zeros(8)
    for s, s_next, want in ((flipped, upright, (1, 0)), (upright, flipped, (0, 1)),
                            (upright, upright, (0, 0))):
        tr = envs.transition(s, a, s_next)
        assert (float(tr.obs_ood), float(tr.ood)) == want
        np.testing.assert_array_equal(tr.obs, s.obs)
        np.testing.assert_array_equal(tr.next_obs, s_next.obs)


def test_time_limit_truncates_without_terminating():
    # Three steps before the default limit (1000), so that the step is the program the
    # termination test compiled (a shorter episode_length would be another compile).
    env = envs.make("ant", "train")
    s = jax.jit(env.reset)(jax.random.PRNGKey(0))
    s = s.replace(info={**s.info, "steps": s.info["steps"] + (env.episode_length - 3)})
    flags = []
    for _ in range(3):
        s = _step(env, s)
        flags.append((float(s.info["termination"]), float(s.info["truncation"]), float(s.done)))
    assert flags == [(0, 0, 0), (0, 0, 0), (0, 1, 1)]


def test_unknown_env_and_phase_name_the_known_ones():
    with pytest.raises(envs.UnknownEnvError, match="known envs: ant, halfcheetah, hopper, walker2d"):
        envs.make("humanoid", "train")
    with pytest.raises(envs.UnknownEnvError, match="known phases: train, recover"):
        envs.make("ant", "retrain")


def test_register_adds_a_task_everywhere_and_refuses_duplicates():
    from srlar_jax import config as config_lib

    class StrictHopper(envs.Hopper):
        def is_ood(self, ps):
            return ~(ps.x.pos[0, 2] > 0.8)

    with pytest.raises(ValueError, match="already registered"):
        envs.register("hopper", StrictHopper)
    envs.register("strict_hopper_test", StrictHopper, overwrite=True)
    assert "strict_hopper_test" in envs.known_envs()
    cfg = config_lib.Config(env="strict_hopper_test", num_envs=4, batch_size=32, buffer_size=1000,
                            min_replay_size=64)
    assert cfg.env == "strict_hopper_test"
    with pytest.raises(envs.UnknownEnvError, match="strict_hopper_test"):
        envs.make("nope")


def test_the_physics_is_traced_once_per_env_and_computes_what_brax_does(monkeypatch):
    # RecoveryEnv._physics: Brax's physics under a jit of the env's own, so a program that
    # steps the env from several places (other scans, other batch sizes) traces MJX once.
    from brax.envs.base import PipelineEnv

    brax_step, traced = PipelineEnv.pipeline_step, []
    monkeypatch.setattr(PipelineEnv, "pipeline_step",
                        lambda self, ps, a: traced.append(a.shape) or brax_step(self, ps, a))
    env = envs.make("hopper", "recover", 10)
    state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 3))
    action = jax.random.uniform(jax.random.PRNGKey(1), (3, env.action_size), minval=-1, maxval=1)

    def roll(s, n):
        return jax.lax.scan(lambda s, _: (jax.vmap(env.step)(s, action), None), s, None, n)[0]

    jax.eval_shape(lambda s: roll(roll(s, 2), 3), state)
    jax.eval_shape(lambda s: jax.vmap(env.step)(s, action[:2]),
                   jax.tree.map(lambda x: x[:2], state))
    assert traced == [(env.action_size,)]  # one trace, of one env's step
    # The same numbers as Brax's physics called directly.
    ours = jax.jit(jax.vmap(env.pipeline_step))(state.pipeline_state, action)
    theirs = jax.jit(jax.vmap(functools.partial(brax_step, env)))(state.pipeline_state, action)
    for a, b in ((ours.q, theirs.q), (ours.qd, theirs.qd), (ours.x.pos, theirs.x.pos)):
        np.testing.assert_array_equal(a, b)
