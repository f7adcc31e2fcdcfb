"""Time of one env step (all envs of a batch, jitted) of a task's model under MJX solver
settings and XLA option sets, in one process: `python experiments/benchmarks/bench_physics.py --env ant
--model sero --solver 100,50 8,8 --num-envs 16 256 --xla-options '{}'
'{"xla_gpu_enable_command_buffer": "FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"}'`.
Prints a row per setting; --out writes JSON."""

import argparse
import json
import time

import jax
import jax.numpy as jnp

from _args import json_object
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
    p.add_argument("--xla-options", nargs="+", type=json_object, default=[{}], metavar="JSON",
                   help="XLA option sets, each a JSON object; every setting is compiled with each")
    p.add_argument("--out")
    a = p.parse_args(argv)
    rows = []
    for setting in a.solver:
        it, ls = (int(x) for x in setting.split(","))
        env = envs.make(a.env, a.phase, model=a.model)
        env.sys = env.sys.tree_replace({"opt.iterations": it, "opt.ls_iterations": ls})
        env.__dict__.pop("_physics_jits", None)
        for n in a.num_envs:
            def roll(key):
                s = jax.vmap(env.reset)(jax.random.split(key, n))
                acts = jax.random.uniform(key, (a.steps, n, env.action_size), minval=-1, maxval=1)
                return jax.lax.scan(lambda s, u: (jax.vmap(env.step)(s, u), None), s, acts)[0].obs
            for opts in a.xla_options:
                t = time.time()
                compiled = jax.jit(roll).lower(jax.random.PRNGKey(0)).compile(opts or None)
                jax.block_until_ready(compiled(jax.random.PRNGKey(0)))
                compile_s = time.time() - t
                t = time.time()
                jax.block_until_ready(compiled(jax.random.PRNGKey(1)))
                ms = (time.time() - t) / a.steps * 1e3
                row = dict(env=a.env, model=a.model, iterations=it, ls_iterations=ls,
                           num_envs=n, xla_options=opts, ms_per_env_step=ms,
                           compile_seconds=compile_s, device=jax.devices()[0].device_kind)
                rows.append(row)
                print(f"{a.env}/{a.model} solver {it},{ls} envs {n} xla {opts or 'defaults'}: "
                      f"{ms:.2f} ms per step (compile {compile_s:.0f}s) on {row['device']}",
                      flush=True)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
