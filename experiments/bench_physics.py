"""Time of one env step (all envs of a batch, jitted) of a task's model under MJX solver
settings, in one process: `python experiments/bench_physics.py --env ant --model sero
--solver 100,50 8,8 --num-envs 16 256`. Prints a row per setting; --out writes JSON."""

import argparse
import json
import time

import jax
import jax.numpy as jnp

from srlar_jax import envs


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="ant")
    p.add_argument("--model", default="sero")
    p.add_argument("--phase", default="recover")
    p.add_argument("--solver", nargs="+", default=["100,50", "8,8"],
                   help="ITERATIONS,LS_ITERATIONS pairs")
    p.add_argument("--num-envs", type=int, nargs="+", default=[16])
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--out")
    a = p.parse_args(argv)
    rows = []
    for setting in a.solver:
        it, ls = (int(x) for x in setting.split(","))
        env = envs.make(a.env, a.phase, model=a.model)
        env.sys = env.sys.tree_replace({"opt.iterations": it, "opt.ls_iterations": ls})
        env.__dict__.pop("_physics_jits", None)
        for n in a.num_envs:
            @jax.jit
            def roll(key):
                s = jax.vmap(env.reset)(jax.random.split(key, n))
                acts = jax.random.uniform(key, (a.steps, n, env.action_size), minval=-1, maxval=1)
                return jax.lax.scan(lambda s, u: (jax.vmap(env.step)(s, u), None), s, acts)[0].obs
            t = time.time()
            jax.block_until_ready(roll(jax.random.PRNGKey(0)))
            compile_s = time.time() - t
            t = time.time()
            jax.block_until_ready(roll(jax.random.PRNGKey(1)))
            ms = (time.time() - t) / a.steps * 1e3
            row = dict(env=a.env, model=a.model, iterations=it, ls_iterations=ls, num_envs=n,
                       ms_per_env_step=ms, compile_seconds=compile_s,
                       device=jax.devices()[0].device_kind)
            rows.append(row)
            print(f"{a.env}/{a.model} solver {it},{ls} envs {n}: {ms:.2f} ms per step "
                  f"(compile {compile_s:.0f}s) on {row['device']}", flush=True)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
