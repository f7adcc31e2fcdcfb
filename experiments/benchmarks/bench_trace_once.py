"""What tracing the physics once per env (`envs.RecoveryEnv._physics`) does to a program's
start: trace + lower and compile seconds of a whole retraining program (`train.make_train`),
with the per-env jit on and off, each in a fresh process without a compilation cache, the
variants alternated; and whether the two programs compute the same (bitwise).

    python experiments/benchmarks/bench_trace_once.py --out experiments/results/<date>-trace-once/cpu.json
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys

CHILD = r"""
import functools, hashlib, json, sys, time
import jax, numpy as np
from srlar_jax import checkpoint, config as config_lib, envs, train
from srlar_jax.sac import make_sac
from brax.envs.base import PipelineEnv

env_name, variant = sys.argv[1], sys.argv[2]
if variant == "off":  # Brax's physics called directly: traced anew at every call site
    envs.RecoveryEnv._physics = lambda self, name: functools.partial(getattr(PipelineEnv, name), self)
cfg = config_lib.preset(env_name, "demo", "recover", num_envs=8, total_env_steps=600,
                        num_evals=2, episode_length=30, protocol="fast")
env = envs.make(cfg.env, "train", cfg.episode_length, model="brax")
state = make_sac(env.observation_size, env.action_size, cfg.sac).init(jax.random.PRNGKey(42))
pi_pre = checkpoint.pretrained_networks(state)
t0 = time.perf_counter()
lowered = jax.jit(train.make_train(cfg, pi_pre)).lower(jax.random.PRNGKey(0))
t1 = time.perf_counter()
compiled = lowered.compile()
t2 = time.perf_counter()
out = jax.block_until_ready(compiled(jax.random.PRNGKey(0)))
t3 = time.perf_counter()
digest = hashlib.sha256(b"".join(np.asarray(x).tobytes() for x in jax.tree.leaves(out))).hexdigest()
print("RESULT", json.dumps({"trace_lower_s": t1 - t0, "compile_s": t2 - t1, "run_s": t3 - t2,
                            "digest": digest}))
"""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="hopper")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--out", type=pathlib.Path, required=True)
    a = p.parse_args(argv)
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    rows = []
    for r in range(a.repeats):
        for variant in (("off", "on") if r % 2 == 0 else ("on", "off")):
            proc = subprocess.run([sys.executable, "-c", CHILD, a.env, variant], env=env,
                                  capture_output=True, text=True)
            if proc.returncode != 0:
                print(proc.stderr[-3000:], file=sys.stderr)
                return 1
            row = {"variant": variant, "repeat": r,
                   **json.loads(proc.stdout.split("RESULT", 1)[1])}
            rows.append(row)
            print(f"{variant:3s} trace+lower {row['trace_lower_s']:6.1f}s  compile "
                  f"{row['compile_s']:6.1f}s  run {row['run_s']:5.1f}s  {row['digest'][:12]}",
                  flush=True)
    mean = lambda v, k: sum(x[k] for x in rows if x["variant"] == v) / a.repeats  # noqa: E731
    summary = {v: {k: mean(v, k) for k in ("trace_lower_s", "compile_s", "run_s")}
               for v in ("off", "on")}
    start = {v: summary[v]["trace_lower_s"] + summary[v]["compile_s"] for v in summary}
    res = {"command": " ".join(["python", *sys.argv]), "env": a.env, "rows": rows,
           "mean": summary, "start_ratio_on_to_off": start["on"] / start["off"],
           "trace_ratio_on_to_off": summary["on"]["trace_lower_s"] / summary["off"]["trace_lower_s"],
           "same_results": len({x["digest"] for x in rows}) == 1}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(res, indent=2))
    print(json.dumps({k: res[k] for k in ("start_ratio_on_to_off", "trace_ratio_on_to_off",
                                          "same_results")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
