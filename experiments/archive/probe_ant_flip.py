"""Can the recovery Ant flip itself back upright, and how often by chance? (CPU, native MuJoCo.)

Runs the env's own MuJoCo model (``envs.make("ant", "recover").mj_model``, copied, with the MJX
solver options the env applies to it: Newton, 1 iteration, 4 line-search iterations, Euler
damping off) from the env's own spawn state (``env._spawn_q``: rolled 180 degrees, resting on
its back, zero velocity), 5 physics steps of 0.01 s per control step, and tests
in-distribution with a NumPy copy of ``Ant.is_ood``: torso body height in [0.2, 1.5] and the
torso's z axis not below the horizon (R[2, 2] >= 0), state finite.

Sections (each prints a Markdown table):

1. random: uniform actions in [-1, 1], each held for k control steps, 1000 control steps per
   episode; fraction of episodes that ever become in-distribution, max torso up-z.
2. cem: cross-entropy search over open-loop action programs (per-actuator sinusoids, and
   piecewise-constant sequences) for the highest torso up-z within 300 control steps.
3. geometry: floor contacts of the flipped Ant at rest, and how far the torso must tilt before
   a lower leg (ankle capsule or foot) can reach the floor at all, given the joint ranges.
4. variants: the random protocol on edited copies of the model (gym-like solver settings,
   a higher spawn, more friction, wider ankle ranges, and SeRO's Ant: its ankle ranges
   reaching 0, its spawn with every joint at 0, or both).

    python experiments/archive/probe_ant_flip.py [--episodes 200] [--variant-episodes 100]
        [--cem-iters 25] [--cem-pop 64] [--sections random cem geometry variants] [--workers 1]
"""

from __future__ import annotations

import argparse
import copy
import time
from concurrent.futures import ProcessPoolExecutor

import mujoco
import numpy as np

CONTROL_STEPS = 1000
CEM_STEPS = 300

# ---------------------------------------------------------------------------------------------
# The env's model, spawn and predicate.

_ENV = None


def _env():
    global _ENV
    if _ENV is None:
        from srlar_jax import envs
        _ENV = envs.make("ant", "recover", model="brax")
    return _ENV


def env_model() -> tuple[mujoco.MjModel, np.ndarray, int, tuple[float, float]]:
    """(model, spawn qpos, n_frames, healthy_z) exactly as the env builds them; the model is a
    copy with the env's MJX options applied (envs.Ant.mjx_opt replaces them in the MJX sys)."""
    env = _env()
    m = copy.deepcopy(env.mj_model)
    for k, v in type(env).mjx_opt.items():
        setattr(m.opt, k, int(v))  # "disableflags" is *set* (replaced), as tree_replace does
    return m, np.asarray(env._spawn_q, np.float64), int(env._n_frames), tuple(env.healthy_z)


def up_z(quat) -> float:
    """R[2, 2] of a (w, x, y, z) quaternion (envs._quat_up_z)."""
    w, x, y, z = quat
    return (w * w - x * x - y * y + z * z) / (w * w + x * x + y * y + z * z)


def in_distribution(d: mujoco.MjData, healthy_z) -> bool:
    """not envs.Ant.is_ood (and finite): torso z = xpos of body 1 (brax x.pos[0])."""
    if not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
        return False
    z = d.xpos[1, 2]
    return bool(healthy_z[0] <= z <= healthy_z[1] and up_z(d.qpos[3:7]) >= 0.0)


# ---------------------------------------------------------------------------------------------
# Model variants (section 4). Each takes and returns (model, spawn qpos).


def _reload_with(xml_edit):
    from srlar_jax import envs
    xml = (envs.ASSETS / "ant.xml").read_text()
    return mujoco.MjModel.from_xml_string(xml_edit(xml))


def v_env(m, q):
    return m, q


def v_gym_solver(m, q):
    """gym Ant-v2's settings where they differ from ours: RK4, MuJoCo's default solver
    iterations (100, line search 50), Euler damping on, geom margin 0.01."""
    m.opt.integrator = int(mujoco.mjtIntegrator.mjINT_RK4)
    m.opt.iterations, m.opt.ls_iterations, m.opt.disableflags = 100, 50, 0
    m.geom_margin[:] = 0.01
    return m, q


def v_xml_solver(m, q):
    """The XML's own options (Newton, 4 iterations, 50 line-search), not the MJX overrides."""
    m.opt.iterations, m.opt.ls_iterations, m.opt.disableflags = 4, 50, 0
    return m, q


def v_spawn_high(m, q):
    """Dropped from 0.30 m above the resting spawn (torso at ~0.55, gym's init height)."""
    q = q.copy()
    q[2] += 0.30
    return m, q


def v_friction2(m, q):
    m.geom_friction[:, 0] = 2.0
    return m, q


def v_ankle_wide(m, q):
    """Ankles may also bend the other way: range +-70 degrees (not gym's; a diagnostic)."""
    for j in range(m.njnt):
        if m.joint(j).name.startswith("ankle"):
            m.jnt_range[j] = np.deg2rad([-70.0, 70.0])
    return m, q


def v_ankle_sero(m, q):
    """SeRO's ant.xml: each ankle's range reaches 0 (straight), 0..70 or -70..0 degrees where
    gym's stops at 30..70 or -70..-30; used by SeRO in both phases."""
    for j in range(m.njnt):
        if m.joint(j).name.startswith("ankle"):
            lo, hi = m.jnt_range[j]
            m.jnt_range[j] = (0.0, hi) if lo > 0 else (lo, 0.0)
    return m, q


def v_spawn_joints0(m, q):
    """SeRO's AntOODEnv spawn: every hip and ankle at 0 (gym's qpos0: legs straight out), not
    Brax's bent-leg init pose; with our ranges the ankles start outside them (as in gym)."""
    q = q.copy()
    q[7:] = 0.0
    from srlar_jax import envs
    return m, envs.rest_on_floor(m, q, 2)


def v_sero(m, q):
    """SeRO's Ant as a whole: its ankle ranges and its spawn (every joint at 0)."""
    return v_spawn_joints0(*v_ankle_sero(m, q))


def v_spawn_legs_down(m, q):
    """Flipped torso but ankles at the other end of their range (30 deg instead of 57):
    the legs' tips as low as the ranges allow."""
    q = q.copy()
    for j in range(m.njnt):
        if m.joint(j).name.startswith("ankle"):
            lo, hi = m.jnt_range[j]
            q[m.jnt_qposadr[j]] = lo if abs(lo) < abs(hi) else hi
    from srlar_jax import envs
    return m, envs.rest_on_floor(m, q, 2)


VARIANTS = {"env": v_env, "xml_solver": v_xml_solver, "gym_solver": v_gym_solver,
            "spawn_high": v_spawn_high, "friction2": v_friction2, "ankle_pm70": v_ankle_wide,
            "spawn_ankles30": v_spawn_legs_down, "ankle_sero": v_ankle_sero,
            "spawn_joints0": v_spawn_joints0, "sero": v_sero}


def build(variant="env"):
    m, q, n_frames, hz = env_model()
    m, q = VARIANTS[variant](m, q)
    return m, q, n_frames, hz


# ---------------------------------------------------------------------------------------------
# Rollouts.


def _lower_leg_geoms(m):
    return np.array([("ankle" in m.geom(g).name or "foot" in m.geom(g).name)
                     for g in range(m.ngeom)])


def rollout(m, q0, n_frames, hz, actions, stop_when_returned=False):
    """Runs a (T, 8) action sequence; per-episode stats."""
    d = mujoco.MjData(m)
    d.qpos[:] = q0
    mujoco.mj_forward(m, d)
    lower = _lower_leg_geoms(m)
    max_up, first, n_in, leg_contact_steps = -2.0, -1, 0, 0
    for t in range(len(actions)):
        d.ctrl[:] = actions[t]
        mujoco.mj_step(m, d, nstep=n_frames)
        u = up_z(d.qpos[3:7])
        max_up = max(max_up, u if np.isfinite(u) else -2.0)
        if in_distribution(d, hz):
            n_in += 1
            if first < 0:
                first = t + 1
                if stop_when_returned:
                    break
        if d.ncon:
            g1, g2 = d.contact.geom1[:d.ncon], d.contact.geom2[:d.ncon]
            floor = (g1 == 0) | (g2 == 0)
            if np.any(lower[np.where(g1 == 0, g2, g1)[floor]]):
                leg_contact_steps += 1
    return {"max_up": max_up, "first": first, "n_in": n_in, "leg_contact": leg_contact_steps,
            "steps": len(actions)}


def held_uniform(rng, steps, hold):
    a = rng.uniform(-1.0, 1.0, (steps // hold + 1, 8))
    return np.repeat(a, hold, axis=0)[:steps]


def _random_job(args):
    variant, hold, seeds, steps = args
    m, q, nf, hz = build(variant)
    return [rollout(m, q, nf, hz, held_uniform(np.random.default_rng(s), steps, hold))
            for s in seeds]


def random_protocol(variant, holds, episodes, workers, steps=CONTROL_STEPS, seed0=0):
    """{hold: list of episode stats} for uniform random actions held `hold` control steps."""
    jobs = []
    for h in holds:
        seeds = [seed0 + 100_000 * h + i for i in range(episodes)]
        for c in np.array_split(seeds, max(1, workers * 2)):
            if len(c):
                jobs.append((variant, h, [int(s) for s in c], steps))
    if workers > 1:
        with ProcessPoolExecutor(workers) as ex:
            results = list(ex.map(_random_job, jobs))
    else:
        results = [_random_job(j) for j in jobs]
    out = {h: [] for h in holds}
    for (v, h, s, _), r in zip(jobs, results):
        out[h].extend(r)
    return out


def _summ(rows):
    mu = np.array([r["max_up"] for r in rows])
    ret = np.array([r["first"] >= 0 for r in rows])
    firsts = [r["first"] for r in rows if r["first"] >= 0]
    leg = np.array([r["leg_contact"] / r["steps"] for r in rows])
    n = len(rows)
    # 95% upper bound on the rate when no episode returned (rule of three)
    rate = f"{ret.sum()}/{n} = {ret.mean():.3f}" + (f" (<{3 / n:.3f} at 95%)" if ret.sum() == 0 else "")
    q = np.percentile(mu, [50, 90, 99])
    return (f"{rate} | {q[0]:+.3f} | {q[1]:+.3f} | {q[2]:+.3f} | {mu.max():+.3f} | "
            f"{(mu > -0.5).mean():.3f} | {leg.mean():.3f} | "
            f"{(int(np.median(firsts)) if firsts else '-')} | "
            f"{np.mean([0 <= r['first'] <= 64 for r in rows]):.3f} | "
            f"{np.mean([0 <= r['first'] <= 300 for r in rows]):.3f}")


HEADER = ("| model | hold k | returned (ever in-dist) | max up-z p50 | p90 | p99 | max | "
          "frac eps up-z > -0.5 | frac steps lower-leg on floor | median first-return step | "
          "returned by step 64 | by step 300 |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|---|")


# ---------------------------------------------------------------------------------------------
# Section 2: cross-entropy search over open-loop programs.


def sinusoid_actions(x, steps, dt):
    """x: (32,) = per actuator (offset, amplitude, frequency Hz, phase)."""
    p = x.reshape(8, 4)
    off, amp = np.clip(p[:, 0], -1, 1), np.clip(p[:, 1], 0, 1.5)
    freq, ph = np.clip(p[:, 2], 0.05, 5.0), p[:, 3]
    t = np.arange(steps)[:, None] * dt
    return np.clip(off + amp * np.sin(2 * np.pi * freq * t + ph), -1, 1)


def piecewise_actions(x, steps, seg):
    return np.clip(np.repeat(x.reshape(-1, 8), seg, axis=0)[:steps], -1, 1)


def _score(r):
    return r["max_up"] + r["n_in"] / r["steps"]


def _cem_eval(args):
    variant, kind, xs, steps, seg = args
    m, q, nf, hz = build(variant)
    dt = m.opt.timestep * nf
    out = []
    for x in xs:
        a = sinusoid_actions(x, steps, dt) if kind == "sinusoid" else piecewise_actions(x, steps, seg)
        out.append(rollout(m, q, nf, hz, a))
    return out


def cem(variant, kind, iters, pop, workers, seed, steps=CEM_STEPS, seg=10, elite_frac=0.125):
    rng = np.random.default_rng(seed)
    if kind == "sinusoid":
        mean = np.tile([0.0, 0.75, 1.5, np.pi], 8).astype(float)
        std = np.tile([0.6, 0.5, 1.2, 2.0], 8).astype(float)
    else:
        dim = int(np.ceil(steps / seg)) * 8
        mean, std = np.zeros(dim), np.ones(dim)
    n_elite = max(2, int(pop * elite_frac))
    best, best_x, history = None, None, []
    ex = ProcessPoolExecutor(workers) if workers > 1 else None
    try:
        for it in range(iters):
            xs = mean + std * rng.standard_normal((pop, mean.size))
            chunks = np.array_split(xs, max(1, workers))
            jobs = [(variant, kind, c, steps, seg) for c in chunks if len(c)]
            res = [r for rs in (ex.map(_cem_eval, jobs) if ex else map(_cem_eval, jobs))
                   for r in rs]
            scores = np.array([_score(r) for r in res])
            order = np.argsort(-scores)
            if best is None or scores[order[0]] > _score(best):
                best, best_x = res[order[0]], xs[order[0]]
            el = xs[order[:n_elite]]
            mean = 0.7 * el.mean(0) + 0.3 * mean
            std = 0.7 * el.std(0) + 0.3 * std + 0.02
            history.append(max(r["max_up"] for r in res))
    finally:
        if ex:
            ex.shutdown()
    return best, best_x, history


# ---------------------------------------------------------------------------------------------
# Section 3: geometry.


def rest_contacts(m, q, nf, steps=200, ctrl=None):
    d = mujoco.MjData(m)
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    names0 = sorted({m.geom(g).name for c in d.contact[:d.ncon] for g in (c.geom1, c.geom2)} - {"floor"})
    for _ in range(steps):
        d.ctrl[:] = 0 if ctrl is None else ctrl
        mujoco.mj_step(m, d, nstep=nf)
    names = sorted({m.geom(g).name for g in list(d.contact.geom1[:d.ncon]) +
                    list(d.contact.geom2[:d.ncon])} - {"floor"})
    return names0, names, up_z(d.qpos[3:7]), d.xpos[1, 2]


def _rot(axis, ang):
    q = np.zeros(4)
    mujoco.mju_axisAngle2Quat(q, np.asarray(axis, float), ang)
    return q


def _geom_low(m, d, g):
    """Lowest point of a sphere/capsule geom."""
    r = m.geom_size[g, 0]
    half = m.geom_size[g, 1] if m.geom_type[g] == int(mujoco.mjtGeom.mjGEOM_CAPSULE) else 0.0
    return d.geom_xpos[g, 2] - abs(d.geom_xmat[g, 8]) * half - r


def tilt_to_reach(m, q_spawn, n_grid=13):
    """For tilts (degrees away from upside-down) about horizontal axes at yaw psi, the
    smallest tilt at which some leg's lower segment (ankle capsule / foot) can be as low as
    the lowest point of the rest of the body (torso, hip capsules, thighs, other legs), over a
    grid of that leg's hip and ankle angles, the other legs' joints at the spawn pose. Below that
    tilt the Ant touches the floor only with its torso and thighs, which it cannot push with
    except by swinging the thighs (hips) in the torso's plane."""
    d = mujoco.MjData(m)
    legs = []  # (hip qpos adr, ankle qpos adr, hip range, ankle range, lower geoms, upper geoms)
    for i in range(1, 5):
        jh, ja = m.joint(f"hip_{i}").id, m.joint(f"ankle_{i}").id
        body_a = m.jnt_bodyid[ja]
        body_h = m.jnt_bodyid[jh]
        lower = [g for g in range(m.ngeom) if m.geom_bodyid[g] == body_a]
        upper = [g for g in range(m.ngeom) if m.geom_bodyid[g] == body_h]
        legs.append((m.jnt_qposadr[jh], m.jnt_qposadr[ja], m.jnt_range[jh], m.jnt_range[ja],
                     lower, upper))
    flipped = q_spawn[3:7].copy()
    rows = []
    for psi in np.deg2rad([0, 15, 30, 45]):
        axis = [np.cos(psi), np.sin(psi), 0.0]
        reach_tilt = None
        for tilt in np.arange(0, 181, 2.5):
            qt = np.zeros(4)
            mujoco.mju_mulQuat(qt, _rot(axis, np.deg2rad(tilt)), flipped)
            best_margin = np.inf
            for hadr, aadr, hr, ar, lower, upper in legs:
                for h in np.linspace(hr[0], hr[1], n_grid):
                    for a in np.linspace(ar[0], ar[1], n_grid):
                        d.qpos[:] = q_spawn
                        d.qpos[3:7] = qt
                        d.qpos[hadr], d.qpos[aadr] = h, a
                        mujoco.mj_kinematics(m, d)
                        low_lower = min(_geom_low(m, d, g) for g in lower)
                        low_rest = min(_geom_low(m, d, g) for g in range(1, m.ngeom)
                                       if g not in lower)
                        best_margin = min(best_margin, low_lower - low_rest)
            if best_margin <= 1e-6:
                reach_tilt = tilt
                break
        rows.append((np.rad2deg(psi), reach_tilt))
    return rows


def rim_tilt(m, q_spawn):
    """Tilt (from upside-down, about the x axis and about the diagonal) at which the rigid
    rim (hip capsules, thighs at hip 0) first touches the floor while the torso sphere does."""
    d = mujoco.MjData(m)
    out = []
    rim = [g for g in range(m.ngeom) if m.geom(g).name.startswith("aux") or
           m.geom(g).name.endswith("leg_geom")]
    for psi in (0.0, 45.0):
        axis = [np.cos(np.deg2rad(psi)), np.sin(np.deg2rad(psi)), 0.0]
        for tilt in np.arange(0, 90, 0.5):
            qt = np.zeros(4)
            mujoco.mju_mulQuat(qt, _rot(axis, np.deg2rad(tilt)), q_spawn[3:7])
            d.qpos[:] = q_spawn
            d.qpos[3:7] = qt
            mujoco.mj_kinematics(m, d)
            if min(_geom_low(m, d, g) for g in rim) <= _geom_low(m, d, 1):
                out.append((psi, tilt, up_z(qt)))
                break
    return out


# ---------------------------------------------------------------------------------------------
# Section "mjx": the same random protocol through the env itself (MJX, float32, JAX's device).


def mjx_random(holds, n_envs, steps=CONTROL_STEPS, seed=0):
    """{hold: (returned, max up-z, first-return step) arrays over n_envs} from
    jax.vmap(env.reset / env.step) of envs.make("ant", "recover"), judged by the env's own
    info["returned"] / metrics["ood"]. The env does not reset itself, so an env that has
    returned and fallen again (terminated) keeps stepping; "returned" stays set."""
    import jax
    import jax.numpy as jnp
    env = _env()

    @jax.jit
    def run(key, actions):
        state = jax.vmap(env.reset)(jax.random.split(key, n_envs))

        def body(carry, a):
            s, max_up, first, t = carry
            s = jax.vmap(env.step)(s, a)
            qt = s.pipeline_state.q[:, 3:7]
            u = (qt[:, 0]**2 - qt[:, 1]**2 - qt[:, 2]**2 + qt[:, 3]**2) / jnp.sum(qt**2, -1)
            ind = s.metrics["ood"] == 0
            first = jnp.where((first < 0) & ind, t + 1, first)
            return (s, jnp.maximum(max_up, jnp.nan_to_num(u, nan=-2.0)), first, t + 1), None

        init = (state, jnp.full(n_envs, -2.0), jnp.full(n_envs, -1, jnp.int32), jnp.int32(0))
        (s, max_up, first, _), _ = jax.lax.scan(body, init, actions)
        return s.info["returned"], max_up, first

    out = {}
    for h in holds:
        k0, k1 = jax.random.split(jax.random.PRNGKey(seed + h))
        a = jax.random.uniform(k1, (steps // h + 1, n_envs, 8), minval=-1.0, maxval=1.0)
        a = jnp.repeat(a, h, axis=0)[:steps]
        t0 = time.time()
        ret, mu, first = jax.device_get(run(k0, a))
        out[h] = (np.asarray(ret) > 0, np.asarray(mu), np.asarray(first), time.time() - t0)
    return out


# ---------------------------------------------------------------------------------------------
# Section "pi_pre": the shipped training-phase policy from the same spawn, native physics.


def pi_pre_protocol(episodes, deterministic, steps=CONTROL_STEPS, seed=0):
    """Episodes of the shipped Ant pi_pre (sampled, or its mean action), `episodes` native
    MuJoCo envs in lockstep, obs = concat(qpos[2:], qvel) as Ant.observe."""
    import jax

    from srlar_jax import checkpoint
    from srlar_jax import sac as sac_lib
    env = _env()
    cfg = sac_lib.SACConfig()
    nets, _ = checkpoint.load_pretrained("ant", env.observation_size, env.action_size, cfg, model="brax")
    sac = sac_lib.make_sac(env.observation_size, env.action_size, cfg)
    act = jax.jit(lambda o, k: sac.policy(nets["policy_params"], nets["normalizer"], o, k,
                                          deterministic=deterministic))
    m, q0, nf, hz = build("env")
    ds = [mujoco.MjData(m) for _ in range(episodes)]
    for d in ds:
        d.qpos[:] = q0
        mujoco.mj_forward(m, d)
    max_up = np.full(episodes, -2.0)
    first = np.full(episodes, -1)
    sat = []
    key = jax.random.PRNGKey(seed)
    for t in range(steps):
        key, k = jax.random.split(key)
        obs = np.stack([np.concatenate([d.qpos[2:], d.qvel]) for d in ds]).astype(np.float32)
        a = np.asarray(act(obs, k), np.float64)
        sat.append(np.mean(np.abs(a) > 0.99))
        for i, d in enumerate(ds):
            d.ctrl[:] = a[i]
            mujoco.mj_step(m, d, nstep=nf)
            u = up_z(d.qpos[3:7])
            max_up[i] = max(max_up[i], u if np.isfinite(u) else -2.0)
            if first[i] < 0 and in_distribution(d, hz):
                first[i] = t + 1
    return first >= 0, max_up, first, float(np.mean(sat))


# ---------------------------------------------------------------------------------------------


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=200, help="random episodes per hold k")
    p.add_argument("--holds", type=int, nargs="+", default=[1, 5, 20])
    p.add_argument("--variant-episodes", type=int, default=200)
    p.add_argument("--variant-holds", type=int, nargs="+", default=[5])
    p.add_argument("--variants", nargs="+", default=[v for v in VARIANTS if v != "env"])
    p.add_argument("--cem-iters", type=int, default=25)
    p.add_argument("--cem-pop", type=int, default=64)
    p.add_argument("--cem-variants", nargs="+", default=["env"])
    p.add_argument("--sections", nargs="+",
                   default=["geometry", "random", "cem", "pi_pre", "variants"],
                   help="also: mjx (the random protocol through the env's MJX step; use a GPU)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--pi-episodes", type=int, default=100, help="episodes of pi_pre (pi_pre)")
    p.add_argument("--mjx-envs", type=int, default=256, help="parallel envs per hold (mjx)")
    a = p.parse_args()

    m, q, nf, hz = build("env")
    print(f"# Ant flip probe: timestep {m.opt.timestep}, n_frames {nf}, solver {m.opt.solver}, "
          f"iterations {m.opt.iterations}, ls_iterations {m.opt.ls_iterations}, "
          f"disableflags {m.opt.disableflags}, integrator {m.opt.integrator}; gear "
          f"{m.actuator_gear[0, 0]:g}, ctrlrange {m.actuator_ctrlrange[0]}; spawn z {q[2]:.3f}, "
          f"quat {q[3:7]}, joints {np.round(q[7:], 3)}; healthy z {hz}; total mass "
          f"{m.body_mass.sum():.3f} (torso {m.body_mass[1]:.3f})\n")

    if "geometry" in a.sections:
        t0 = time.time()
        print("## Geometry\n")
        b, r, u, z = rest_contacts(m, q, nf)
        print(f"- at spawn, touching the floor: {b}")
        print(f"- after 200 control steps of zero action: {r}; up-z {u:+.3f}, torso z {z:.3f}")
        for name, c in (("all +1", np.ones(8)), ("all -1", -np.ones(8))):
            b, r, u, z = rest_contacts(m, q, nf, ctrl=c)
            print(f"- after 200 steps of constant action {name}: {r}; up-z {u:+.3f}, z {z:.3f}")
        for psi, tilt, u in rim_tilt(m, q):
            print(f"- tilting about an axis at yaw {psi:.0f} deg, the thigh/hip rim touches the "
                  f"floor at {tilt:.1f} deg tilt (up-z {u:+.3f})")
        for psi, tilt in tilt_to_reach(m, q):
            print(f"- axis at yaw {psi:.0f} deg: a lower leg can first reach the floor at tilt "
                  f"{tilt} deg from upside-down" + (f" (up-z {-np.cos(np.deg2rad(tilt)):+.3f})"
                                                    if tilt is not None else ""))
        print(f"\n({time.time() - t0:.0f} s)\n")

    if "random" in a.sections:
        t0 = time.time()
        print("## Random actions (env model)\n")
        print(HEADER)
        res = random_protocol("env", a.holds, a.episodes, a.workers)
        for h in a.holds:
            print(f"| env | {h} | {_summ(res[h])} |")
        print(f"\n({time.time() - t0:.0f} s)\n")

    if "cem" in a.sections:
        print(f"## CEM over open-loop programs ({CEM_STEPS} control steps, pop {a.cem_pop}, "
              f"{a.cem_iters} iterations, score = max up-z + fraction of steps in-dist)\n")
        print("| model | program | best max up-z | returned | first return step | steps in-dist "
              "| best max up-z per iteration (every 5th) | seconds |\n|---|---|---|---|---|---|---|---|")
        for v in a.cem_variants:
            for kind in ("sinusoid", "piecewise"):
                t0 = time.time()
                best, x, hist = cem(v, kind, a.cem_iters, a.cem_pop, a.workers, seed=1)
                print(f"| {v} | {kind} | {best['max_up']:+.3f} | {best['first'] >= 0} | "
                      f"{best['first']} | {best['n_in']} | "
                      f"{' '.join(f'{h:+.2f}' for h in hist[::5])} | {time.time() - t0:.0f} |",
                      flush=True)
                if kind == "sinusoid":
                    print(f"<!-- best sinusoid, raw parameters (offset, amp, Hz, phase) per actuator, "
                          f"clipped by sinusoid_actions: "
                          f"{x.reshape(8, 4).tolist()} -->")
        print()

    if "mjx" in a.sections:
        import jax
        print(f"## Random actions through the env itself (MJX on {jax.devices()[0]}, "
              f"{a.mjx_envs} envs per hold, {CONTROL_STEPS} steps)\n")
        print("| hold k | returned (env's info) | max up-z p50 | p90 | p99 | max | "
              "frac eps up-z > -0.5 | median first-return step | seconds (incl. compile) |\n"
              "|---|---|---|---|---|---|---|---|---|")
        for h, (ret, mu, first, sec) in mjx_random(a.holds, a.mjx_envs).items():
            qq = np.percentile(mu, [50, 90, 99])
            f = first[first >= 0]
            print(f"| {h} | {ret.sum()}/{ret.size} = {ret.mean():.3f} | {qq[0]:+.3f} | "
                  f"{qq[1]:+.3f} | {qq[2]:+.3f} | {mu.max():+.3f} | {(mu > -0.5).mean():.3f} | "
                  f"{int(np.median(f)) if f.size else '-'} | {sec:.0f} |", flush=True)
        print()

    if "pi_pre" in a.sections:
        print(f"## The shipped pi_pre from the flipped spawn (native, {a.pi_episodes} episodes "
              f"of {CONTROL_STEPS} steps)\n")
        print("| policy | returned | max up-z p50 | p90 | max | frac eps up-z > -0.5 | "
              "frac of action entries with abs > 0.99 | seconds |\n|---|---|---|---|---|---|---|---|")
        for det in (False, True):
            t0 = time.time()
            ret, mu, first, sat = pi_pre_protocol(a.pi_episodes, det)
            qq = np.percentile(mu, [50, 90])
            print(f"| pi_pre {'mean' if det else 'sampled'} | {ret.sum()}/{ret.size} = "
                  f"{ret.mean():.3f} | {qq[0]:+.3f} | {qq[1]:+.3f} | {mu.max():+.3f} | "
                  f"{(mu > -0.5).mean():.3f} | {sat:.3f} | {time.time() - t0:.0f} |", flush=True)
        print()

    if "variants" in a.sections:
        t0 = time.time()
        print("## Model variants, random actions\n")
        print(HEADER)
        for v in a.variants:
            res = random_protocol(v, a.variant_holds, a.variant_episodes, a.workers)
            for h in a.variant_holds:
                print(f"| {v} | {h} | {_summ(res[h])} |", flush=True)
        print(f"\n({time.time() - t0:.0f} s)\n")


if __name__ == "__main__":
    main()
