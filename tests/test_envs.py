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


# Every task on each of its models.
TASK_MODELS = [(name, model) for name in envs.TASKS for model in envs.models(name)]
# The same pairs for the tests that compile a pair's MJX physics (~40 s a pair on 2 cores):
# the default run has every task's default model and the brax Ant (the fast protocol's Ant),
# `-m slow` the other brax models.
PHYSICS_PAIRS = [pytest.param(name, model, marks=pytest.mark.slow)
                 if model != envs.default_model(name) and name != "ant" else (name, model)
                 for name, model in TASK_MODELS]


@pytest.mark.parametrize("name,model", TASK_MODELS)
def test_every_body_geom_collides_with_the_floor(name, model):
    env = envs.make(name, "train", model=model)
    assert _collides_with_floor(env.mj_model).all()


def test_brax_bundled_ant_does_not_collide():
    # The reason we ship our own models: the check above fails on Brax's Ant.
    import pathlib

    import brax
    path = pathlib.Path(brax.__file__).parent / "envs" / "assets" / "ant.xml"
    model = mujoco.MjModel.from_xml_path(str(path))
    assert not _collides_with_floor(model).all()


ROLLOUT_STEPS = 200


@functools.lru_cache(maxsize=None)
def _jit(env, method):
    """jax.jit of env.<method>, one per env: jax.jit(env.step) anew would compile again."""
    return jax.jit(getattr(env, method))


@functools.lru_cache(maxsize=None)
def _rollout_program(name, model):
    """The recovery env and a jitted rollout of it from a reset under a given action sequence
    (ROLLOUT_STEPS actions), with the training env's resets from 64 keys beside it: one
    compile per task and model, which the zero-action, random-action and reset tests share."""
    env = envs.make(name, "recover", model=model)
    normal_env = envs.make(name, "train", model=model)

    @jax.jit
    def run(key, actions):
        normal = jax.vmap(normal_env.reset)(jax.random.split(jax.random.PRNGKey(1), 64))
        state = env.reset(key)

        def one(s, a):
            s = env.step(s, a)
            out = dict(low=env.lowest_point(s.pipeline_state), reward=s.reward,
                       true_reward=s.metrics["true_reward"], ood=s.metrics["ood"],
                       done=s.done, finite=jnp.all(jnp.isfinite(s.pipeline_state.q)),
                       q=s.pipeline_state.q, qd=s.pipeline_state.qd, obs=s.obs,
                       x=s.pipeline_state.x.pos[0, 0])
            return s, out

        ps = state.pipeline_state
        start = dict(low=env.lowest_point(ps), q=ps.q, qd=ps.qd, x=ps.x.pos[0, 0],
                     ood=state.metrics["ood"], returned=state.info["returned"],
                     normal_ood=normal.metrics["ood"], normal_returned=normal.info["returned"])
        _, traj = jax.lax.scan(one, state, actions)
        return start, traj

    return env, run


@functools.lru_cache(maxsize=None)
def _zero_action_rollout(name, model=None):
    """(start, trajectory) of the recovery env under zero actions."""
    env, run = _rollout_program(name, model or envs.default_model(name))
    return jax.device_get(run(jax.random.PRNGKey(0), jnp.zeros((ROLLOUT_STEPS, env.action_size))))


@pytest.mark.parametrize("name,model", PHYSICS_PAIRS)
def test_spawn_pose_rests_on_the_floor_and_stays_finite(name, model):
    start, traj = _zero_action_rollout(name, model)
    s0_low = start["low"]
    # The spawn pose touches the floor without interpenetration (SeRO's poses, placed as
    # SeRO places them, start up to a few centimetres above it) ...
    rested = envs.make(name, "recover", model=model).rest_spawn_on_floor
    assert 0.0 <= s0_low < (0.01 if rested else 0.05), s0_low
    # ... and the body stays on (not in, not through) the floor, finite, for 200 steps.
    assert traj["finite"].all()
    assert traj["low"].min() > -PENETRATION_TOL, traj["low"].min()
    assert traj["low"].max() < 1.0


# Max |qpos| difference allowed between the env's MJX step (float32, the env's solver
# settings) and native MuJoCo (float64, the model file's settings) over NATIVE_STEPS
# random-action env steps from the spawn. Mostly float32 rounding grown by the contacts, most
# in HalfCheetah's Euler steps of 0.01 s (MJX in float64 follows native MuJoCo there to 1e-10
# over 30 steps; in float32, under other actions, to 9e-3 at step 20:
# experiments/results/2026-12-21-sero-models). The brax Ant's MJX solver (1 Newton
# iteration, no Euler damping) is far from converged, so its path leaves native MuJoCo's
# (0.65 at step 20; 0.14 with the same settings natively): there the check bounds gross
# errors only.
NATIVE_STEPS = 20
NATIVE_TOL = {("ant", "sero"): 1e-3, ("ant", "brax"): 1.0,
              ("halfcheetah", "sero"): 0.02, ("halfcheetah", "brax"): 0.02,
              ("hopper", "sero"): 1e-5, ("hopper", "brax"): 1e-5,
              ("walker2d", "sero"): 1e-4, ("walker2d", "brax"): 1e-4}


@functools.lru_cache(maxsize=None)
def _random_action_rollout(name, model):
    """(env, actions, start, trajectory) of the recovery env under uniform random actions."""
    env, run = _rollout_program(name, model)
    actions = jax.random.uniform(jax.random.PRNGKey(2), (ROLLOUT_STEPS, env.action_size),
                                 minval=-1, maxval=1)
    start, traj = jax.device_get(run(jax.random.PRNGKey(1), actions))
    return env, np.asarray(actions, np.float64), start, traj


@pytest.mark.parametrize("name,model", PHYSICS_PAIRS)
def test_mjx_step_follows_native_mujoco_on_the_envs_model(name, model):
    env, actions, start, traj = _random_action_rollout(name, model)
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = start["q"], start["qd"]
    err = []
    for a, q in zip(actions[:NATIVE_STEPS], traj["q"]):
        d.ctrl[:] = a
        for _ in range(env._n_frames):
            mujoco.mj_step(m, d)
        err.append(np.abs(q - d.qpos).max())
    assert max(err) < NATIVE_TOL[name, model], err


def test_flipped_ant_under_zero_action_earns_zero_but_records_true_reward():
    _, traj = _zero_action_rollout("ant")
    assert traj["ood"].all()  # a passive flipped Ant stays on its back
    assert np.all(traj["reward"] == 0.0)
    # Task reward of a resting Ant: healthy bonus 1, no velocity, no control cost.
    np.testing.assert_allclose(traj["true_reward"][-50:], 1.0, atol=0.05)
    assert not traj["done"].any()  # never returned, so OOD does not end the episode


@pytest.mark.parametrize("name,model", PHYSICS_PAIRS)
def test_normal_resets_in_distribution_and_recovery_resets_ood(name, model):
    zero_start = _zero_action_rollout(name, model)[0]  # with the training env's 64 resets
    assert np.all(zero_start["normal_ood"] == 0)
    assert np.all(zero_start["normal_returned"] == 1)
    # The recovery reset's only noise is HalfCheetah's velocity: the rollouts' resets (two
    # keys, no compile of their own) stand for it.
    for start in (zero_start, _random_action_rollout(name, model)[2]):
        assert start["ood"] == 1 and start["returned"] == 0


@pytest.mark.parametrize("model", envs.MODELS)
def test_ant_ood_predicate_on_orientations(model):
    env = envs.make("ant", "train", model=model)
    state = _jit(env, "reset")(jax.random.PRNGKey(0))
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
    # (The brax model reads the torso's position, the sero model qpos[2], as SeRO does.)
    def at_height(z):
        return ps.replace(x=ps.x.replace(pos=x_pos.at[0, 2].set(z)), q=ps.q.at[2].set(z))

    assert bool(env.is_ood(at_height(0.1))) and bool(env.is_ood(at_height(1.6)))
    assert not bool(env.is_ood(at_height(0.5)))


def test_halfcheetah_ood_wraps_the_pitch():
    env = envs.make("halfcheetah", "train")
    ps = _jit(env, "reset")(jax.random.PRNGKey(0)).pipeline_state
    for pitch, ood in [(0.0, False), (1.5, False), (1.6, True), (-1.6, True),
                       (2 * np.pi + 0.3, False), (2 * np.pi - 0.3, False), (np.pi, True)]:
        assert bool(env.is_ood(ps.replace(q=ps.q.at[2].set(pitch)))) == ood, pitch


def test_halfcheetah_spawn_is_seros_pose():
    # SeRO's HalfCheetahOODEnv.init_qpos (rootx, rootz, rooty, bthigh, ...): on its back at
    # rooty -165 degrees with the back thigh bent to 60 degrees, every other joint straight;
    # on the brax model only the root height is ours (rested on the floor).
    q = np.asarray(envs.make("halfcheetah", "recover", model="brax")._spawn_q, np.float64)
    np.testing.assert_allclose(q[2:], np.deg2rad([-165.0, 60.0, 0, 0, 0, 0, 0]), atol=1e-6)
    assert q[0] == 0.0


def test_halfcheetah_observes_the_wrapped_pitch():
    # A cheetah turned over backwards has rooty near -2 pi + small; it is observed as the
    # same pose near 0 (SeRO's observation), and other entries are untouched.
    env = envs.make("halfcheetah", "recover")
    ps = _jit(env, "reset")(jax.random.PRNGKey(0)).pipeline_state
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


# ---------------------------------------------------------------------------------------------
# SeRO's models: gymnasium's files with SeRO's values, SeRO's resets, rewards and OOD rules
# (sero-baseline-facts.md).

_DEG = np.pi / 180
# The entries of gymnasium's compiled models that SeRO's files change, (MjModel array, joint
# or actuator) -> SeRO's value; every other entry of SERO_FIELDS must stay gymnasium's.
SERO_EDITS = {
    "ant": {("jnt_range", "ankle_1"): [0, 70 * _DEG], ("jnt_range", "ankle_2"): [-70 * _DEG, 0],
            ("jnt_range", "ankle_3"): [-70 * _DEG, 0], ("jnt_range", "ankle_4"): [0, 70 * _DEG]},
    "halfcheetah": {("jnt_range", "bthigh"): [-0.52, 2.094],
                    ("actuator_gear", "bthigh"): [150, 0, 0, 0, 0, 0]},
    "hopper": {},
    "walker2d": {("jnt_range", "thigh_joint"): [-30 * _DEG, 0],
                 ("jnt_range", "thigh_left_joint"): [-30 * _DEG, 0]},
}
SERO_FIELDS = ("body_pos", "body_quat", "body_mass", "body_inertia", "geom_type", "geom_size",
               "geom_contype", "geom_conaffinity", "geom_condim", "geom_margin", "geom_friction",
               "jnt_range", "jnt_axis", "jnt_stiffness", "dof_damping", "dof_armature",
               "actuator_gear", "actuator_ctrlrange")
# (integrator, timestep, frames per env step) of SeRO's files and envs.
SERO_PHYSICS = {"ant": ("RK4", 0.01, 5), "halfcheetah": ("EULER", 0.01, 5),
                "hopper": ("RK4", 0.002, 4), "walker2d": ("RK4", 0.002, 4)}
# SeRO's OOD envs' init_qpos, the recovery spawns.
SERO_SPAWNS = {
    "ant": [0, 0, 0.25, 0, 1, 0, 0] + [0] * 8,
    "halfcheetah": [0, -0.5, -2.879790833, 1.047196667, 0, 0, 0, 0, 0],
    "hopper": [-1.27287638, 0.10, -1.745327778, 0, 0, 0],
    "walker2d": [-1.27287638, 0.10, 1.5740085, -0.122172944, 0, -0.7853975, -0.122172944, 0,
                 -0.7853975]}


@pytest.mark.parametrize("name", envs.TASKS)
def test_sero_models_are_gymnasiums_files_with_seros_values(name):
    env = envs.make(name, "train", model="sero")
    ours = env.mj_model
    gym = mujoco.MjModel.from_xml_path(str(envs.ASSETS / env.xml))
    gym.jnt_range[gym.jnt_limited == 0] = [-np.inf, np.inf]  # as Brax's load_model writes them
    for field in SERO_FIELDS:
        want = getattr(gym, field).copy()
        for (f, element), value in SERO_EDITS[name].items():
            if f == field:
                want[(ours.joint if f.startswith("jnt") else ours.actuator)(element).id] = value
        np.testing.assert_allclose(getattr(ours, field), want, rtol=0, atol=1e-12, err_msg=field)
    integrator, dt, frames = SERO_PHYSICS[name]
    assert ours.opt.integrator == getattr(mujoco.mjtIntegrator, f"mjINT_{integrator}")
    assert (ours.opt.timestep, env._n_frames) == (dt, frames)
    # MuJoCo's default solver, which SeRO ran (Newton, 100 iterations).
    assert ours.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON and ours.opt.iterations == 100
    body = ours.geom_type != int(mujoco.mjtGeom.mjGEOM_PLANE)
    if name == "ant":
        assert np.all(ours.geom_margin == 0.01)
    if name == "halfcheetah":
        assert abs(ours.body_mass.sum() - 14.0) < 1e-9  # settotalmass="14"
    if name == "hopper":  # body geoms collide with each other too, frictionless among them
        assert np.all(ours.geom_conaffinity[body] == 1) and np.all(ours.geom_condim[body] == 1)


@pytest.mark.parametrize("name", envs.TASKS)
def test_sero_spawns_are_seros_poses_and_normal_resets_start_from_qpos0(name):
    env = envs.make(name, "recover", model="sero")
    np.testing.assert_array_equal(env._spawn_q, np.float32(SERO_SPAWNS[name]))
    np.testing.assert_array_equal(env._init_q, env.mj_model.qpos0)
    if name in ("hopper", "walker2d"):
        # gymnasium's rootz has ref 1.25, as gym's: qpos[1] is the torso height, which SeRO's
        # spawn, observation and OOD rule mean by it.
        d = mujoco.MjData(env.mj_model)
        d.qpos[:] = SERO_SPAWNS[name]
        mujoco.mj_kinematics(env.mj_model, d)
        assert abs(d.xpos[env.mj_model.body("torso").id, 2] - 0.10) < 1e-12
        assert env._init_q[1] == 1.25


@pytest.mark.parametrize("name", envs.TASKS)
def test_sero_rewards_observations_and_ood_are_seros_formulas(name):
    # SeRO's env code (envs/*_ood.py) recomputed from the recovery env's random-action
    # trajectory: the true reward, the observation (the Ant's without its 84 contact forces,
    # zeros under SeRO's MuJoCo) and the OOD test.
    env, a, start, traj = _random_action_rollout(name, "sero")
    q, qd = np.asarray(traj["q"], np.float64), np.asarray(traj["qd"], np.float64)
    # SeRO's forward velocity: the torso's xpos for the Ant (get_body_com, which lags qpos by
    # a substep after mj_step, as Brax's x.pos does), rootx (qpos[0]) for the others.
    x0, x = (start["x"], traj["x"]) if name == "ant" else (start["q"][0], q[:, 0])
    v = np.diff(np.concatenate([[x0], x])) / env.dt
    ctrl = (a**2).sum(-1)
    if name == "ant":
        reward, obs = v + 1 - 0.5 * ctrl, np.concatenate([q[:, 2:], qd], 1)
        w, x, y, z = q[:, 3:7].T
        up = (w * w - x * x - y * y + z * z) / (w * w + x * x + y * y + z * z)
        ood = ~((q[:, 2] >= 0.2) & (q[:, 2] <= 1.5)) | (up < 0)  # |roll| > pi/2
    elif name == "halfcheetah":
        pitch = q[:, 2] + np.where(q[:, 2] < -np.pi, 2 * np.pi, 0)
        pitch -= np.where(pitch > np.pi, 2 * np.pi, 0)
        reward = v - 0.1 * ctrl
        obs = np.concatenate([q[:, 1:2], pitch[:, None], q[:, 3:], qd], 1)
        ood = np.abs(pitch) > np.pi / 2
        assert np.abs(start["qd"]).max() > 0  # velocity noise at the spawn
    else:
        reward = v + 1 - 1e-3 * ctrl
        obs = np.concatenate([q[:, 1:], np.clip(qd, -10, 10)], 1)
        h, ang = q[:, 1], q[:, 2]
        if name == "hopper":
            s = np.concatenate([q, qd], 1)
            ood = ~(np.isfinite(s).all(1) & (np.abs(s[:, 2:]) < 100).all(1) & (h > 0.7)
                    & (np.abs(ang) < 0.2))
        else:
            ood = ~((h > 0.9) & (h < 2.0) & (ang > -0.3) & (ang < 0.3))
        assert not np.any(start["qd"])  # SeRO's planar spawns start at rest
    np.testing.assert_allclose(traj["true_reward"], reward, rtol=0, atol=1e-3)
    np.testing.assert_allclose(traj["obs"], obs, rtol=0, atol=1e-5)
    np.testing.assert_array_equal(traj["ood"] > 0, ood)


def _step(env, state):
    return _jit(env, "step")(state, jnp.zeros(env.action_size))


# The phase rules (envs._RecoveryRules) are one code for every task: tested on the probe task,
# whose step compiles in a second (an Ant step takes a minute on 2 cores).
def test_termination_rules_on_constructed_states():
    train_env, rec_env = envs.make("probe", "train"), envs.make("probe", "recover")
    flipped = _jit(rec_env, "reset")(jax.random.PRNGKey(0))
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
    flipped = _jit(envs.make("probe", "recover"), "reset")(jax.random.PRNGKey(0))
    upright = _jit(envs.make("probe", "train"), "reset")(jax.random.PRNGKey(0))
    a = jnp.zeros(envs.make("probe", "train").action_size)
    for s, s_next, want in ((flipped, upright, (1, 0)), (upright, flipped, (0, 1)),
                            (upright, upright, (0, 0))):
        tr = envs.transition(s, a, s_next)
        assert (float(tr.obs_ood), float(tr.ood)) == want
        np.testing.assert_array_equal(tr.obs, s.obs)
        np.testing.assert_array_equal(tr.next_obs, s_next.obs)


def test_time_limit_truncates_without_terminating():
    # Three steps before the default limit (1000).
    env = envs.make("probe", "train")
    s = _jit(env, "reset")(jax.random.PRNGKey(0))
    s = s.replace(info={**s.info, "steps": s.info["steps"] + (env.episode_length - 3)})
    flags = []
    for _ in range(3):
        s = _step(env, s)
        flags.append((float(s.info["termination"]), float(s.info["truncation"]), float(s.done)))
    assert flags == [(0, 0, 0), (0, 0, 0), (0, 1, 1)]


def test_unknown_env_and_phase_name_the_known_ones():
    with pytest.raises(envs.UnknownEnvError, match="known envs: ant, halfcheetah, hopper, walker2d, probe"):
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
    assert envs.env_class("strict_hopper_test") is StrictHopper  # its only model: the default
    assert envs.env_class("hopper", "brax") is envs.Hopper
    with pytest.raises(envs.UnknownEnvError, match="has no model 'nope'; its models: sero, brax"):
        envs.env_class("hopper", "nope")
    cfg = config_lib.Config(env="strict_hopper_test", num_envs=4, batch_size=32, buffer_size=1000,
                            min_replay_size=64)
    assert cfg.env == "strict_hopper_test"
    with pytest.raises(envs.UnknownEnvError, match="strict_hopper_test"):
        envs.make("nope")


# A capsule on a hinge over a floor: the smallest RecoveryEnv, whose MJX step compiles in
# seconds (a task's takes ~30 s on 2 cores).
PENDULUM_XML = """<mujoco>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.1"/>
    <body name="pole" pos="0 0 1">
      <joint name="hinge" type="hinge" axis="0 1 0"/>
      <geom type="capsule" fromto="0 0 0 0 0 -0.5" size="0.05"/>
    </body>
  </worldbody>
  <actuator><motor joint="hinge" gear="10"/></actuator>
</mujoco>
"""


def _pendulum_env(tmp_path):
    """The pendulum in the recovery phase, 10-step episodes."""
    (tmp_path / "pendulum.xml").write_text(PENDULUM_XML)

    class Pendulum(envs.RecoveryEnv):
        xml = str(tmp_path / "pendulum.xml")  # absolute: ASSETS / xml is this path
        rest_spawn_on_floor = False

        def recovery_qpos(self):
            return np.array([np.pi])

        def is_ood(self, ps):
            return jnp.cos(ps.q[0]) < 0

        def task_reward(self, ps0, ps, action):
            return -jnp.square(ps.q[0]), ps.qd[0]

        def observe(self, ps):
            return jnp.concatenate([ps.q, ps.qd])

    return Pendulum("recover", 10)


def test_the_physics_is_traced_once_per_env_and_computes_what_brax_does(monkeypatch, tmp_path):
    # RecoveryEnv._physics: Brax's physics under a jit of the env's own, so a program that
    # steps the env from several places (other scans, other batch sizes) traces MJX once.
    from brax.envs.base import PipelineEnv

    brax_step, traced = PipelineEnv.pipeline_step, []
    monkeypatch.setattr(PipelineEnv, "pipeline_step",
                        lambda self, ps, a: traced.append(a.shape) or brax_step(self, ps, a))
    env = _pendulum_env(tmp_path)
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
