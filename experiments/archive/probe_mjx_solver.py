"""How closely a task's MJX step follows native MuJoCo at the model file's own solver settings,
per MJX solver setting: `python experiments/archive/probe_mjx_solver.py --env hopper --model sero
--solver 100,50 4,4 8,8 --out solver.json`. From the recovery spawn and from a normal reset,
under one fixed uniform random action sequence, it prints the max |qpos| error at a few env
steps (CPU, 3 to 8 minutes a task for 5 settings; --x64 runs MJX in float64)."""

import argparse
import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from srlar_jax import envs


def native_rollout(model, q0, qd0, actions, n_frames):
    """qpos after each env step of `mujoco.mj_step` (n_frames substeps, ctrl = action)."""
    d = mujoco.MjData(model)
    d.qpos[:], d.qvel[:] = q0, qd0
    out = []
    for a in actions:
        d.ctrl[:] = a
        for _ in range(n_frames):
            mujoco.mj_step(model, d)
        out.append(d.qpos.copy())
    return np.array(out)


def mjx_rollout(env):
    """A jitted (q0, qd0, actions) -> qpos after each env step of the env's MJX physics (its
    `sys` as it is now), one compile for every start."""
    @jax.jit
    def roll(q0, qd0, actions):
        ps = env.pipeline_init(q0, qd0)
        return jax.lax.scan(lambda ps, a: (lambda p: (p, p.q))(env.pipeline_step(ps, a)),
                            ps, actions)[1]
    cast = lambda x: jnp.asarray(x, jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    return lambda q0, qd0, actions: np.asarray(roll(cast(q0), cast(qd0), cast(actions)),
                                               np.float64)


def starts(env, seed):
    """{"spawn": (q, qd), "normal": (q, qd)}: the env's own recovery and normal resets."""
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    return {k: tuple(np.asarray(x, np.float64) for x in f(key)) for k, f, key in
            (("spawn", env.recovery_reset, k1), ("normal", env.normal_reset, k2))}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="hopper")
    p.add_argument("--model", default="sero")
    p.add_argument("--solver", nargs="+", default=["100,50", "4,4", "8,8"],
                   help="ITERATIONS,LS_ITERATIONS pairs")
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--report", type=int, nargs="+", default=[10, 20, 30],
                   help="env steps at which the error is reported")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--x64", action="store_true",
                   help="MJX in float64, which tells float32 rounding from other differences")
    p.add_argument("--out")
    a = p.parse_args(argv)
    jax.config.update("jax_enable_x64", a.x64)
    env = envs.make(a.env, "recover", model=a.model)
    m = env.mj_model
    actions = np.random.default_rng(a.seed).uniform(-1, 1, (a.steps, env.action_size))
    s = starts(env, a.seed)
    ref = {k: native_rollout(m, q, qd, actions, env._n_frames) for k, (q, qd) in s.items()}
    rows = []
    print(f"{a.env}/{a.model}: native MuJoCo {mujoco.__version__} at the file's settings "
          f"(iterations {m.opt.iterations}, ls_iterations {m.opt.ls_iterations}, integrator "
          f"{mujoco.mjtIntegrator(m.opt.integrator).name}) vs MJX on {jax.devices()[0].platform}")
    for setting in a.solver:
        it, ls = (int(x) for x in setting.split(","))
        env.sys = env.sys.tree_replace({"opt.iterations": it, "opt.ls_iterations": ls})
        env.__dict__.pop("_physics_jits", None)  # the physics jit read the old sys
        row = dict(env=a.env, model=a.model, iterations=it, ls_iterations=ls)
        roll = mjx_rollout(env)
        for k, (q, qd) in s.items():
            err = np.abs(roll(q, qd, actions) - ref[k]).max(axis=1)
            row[k] = {str(t): float(err[t - 1]) for t in a.report}
        rows.append(row)
        print(f"iterations {it:3d} ls {ls:2d} | " + " | ".join(
            f"{k}: " + " ".join(f"step{t} {row[k][str(t)]:.1e}" for t in a.report)
            for k in s), flush=True)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(dict(mujoco=mujoco.__version__, device=jax.devices()[0].device_kind,
                           x64=a.x64, steps=a.steps, seed=a.seed, rows=rows), f, indent=1)


if __name__ == "__main__":
    main()
