"""What the sharded code path costs: the same run with and without a device mesh, one process.

    python3 experiments/benchmarks/bench_sharding.py --out $OUT/sharding.json            # one GPU
    python3 experiments/benchmarks/bench_sharding.py --devices 2 --out $OUT/sharding.json  # 2 GPUs
    XLA_FLAGS=--xla_force_host_platform_device_count=2 python experiments/benchmarks/bench_sharding.py \
        --size demo --devices 2 --chunks 3 --out /tmp/sharding.json           # CPU smoke test

For the preset config of --env / --phase / --size, it builds the trainer twice: the plain path
(`make_trainer(config)`, one device, no mesh) and the sharded path (`make_trainer(config,
mesh=parallel.make_mesh(config))` over --devices devices; with --devices 1 the mesh has one
device and measures only the overhead of the sharded program). Each path compiles, runs one
warm-up chunk, then the two paths alternate chunk by chunk (A B A B ...) for --chunks timed
chunks each, so that clock drift affects both alike. It reports the median chunk time, env
steps/s and the ratio sharded / plain, with the device kind, and writes them to --out.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import time

import jax
import numpy as np

from srlar_jax import config as config_lib, envs, parallel, pretrained, train


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="ant")
    p.add_argument("--phase", default="train", choices=envs.PHASES)
    p.add_argument("--size", default="full", choices=config_lib.SIZES)
    p.add_argument("--devices", type=int, default=1)
    p.add_argument("--num-seeds", type=int, default=1)
    p.add_argument("--chunks", type=int, default=6, help="timed chunks per path")
    p.add_argument("--iterations-per-chunk", type=int, default=200)
    p.add_argument("--out", type=pathlib.Path, required=True)
    a = p.parse_args()

    base = config_lib.preset(a.env, a.size, a.phase, num_seeds=a.num_seeds, protocol="fast")
    # Enough iterations for (1 warm-up + chunks) chunks of the requested length.
    total = base.min_replay_size + (a.chunks + 1) * a.iterations_per_chunk * base.steps_per_iteration
    cfg = dataclasses.replace(base, total_env_steps=total, num_evals=a.chunks + 1)
    sharded_cfg = dataclasses.replace(cfg, devices=a.devices)
    initial = None
    if a.phase == "recover":  # the shipped pi_pre (and its anchor set), as the CLI loads it
        initial, _ = pretrained.load(cfg.retrain.pretrained, cfg)
    keys = train.seed_keys(cfg)

    paths = {}
    for name, c, mesh in (("plain", cfg, None),
                          ("sharded", sharded_cfg, parallel.make_mesh(sharded_cfg))):
        trainer = train.make_trainer(c, initial, mesh)
        start, chunk = train.compiled_seed_functions(trainer)
        t0 = time.time()
        rs = jax.block_until_ready(start(keys))
        t_init = time.time() - t0
        t0 = time.time()
        chunk = chunk.lower(rs, train.abstract_flag()).compile()
        t_compile = time.time() - t0
        rs, _ = chunk(rs, train.prefill_flag(trainer, True))  # the prefill
        flag = train.prefill_flag(trainer, False)
        rs, m = chunk(rs, flag)
        jax.block_until_ready(m)
        paths[name] = dict(chunk=chunk, rs=rs, times=[], init_s=t_init, compile_s=t_compile,
                           flag=flag)
        print(f"{name}: init {t_init:.1f}s, compile {t_compile:.1f}s", flush=True)

    for i in range(a.chunks):
        for name, st in paths.items():
            t0 = time.time()
            st["rs"], m = st["chunk"](st["rs"], st["flag"])
            jax.block_until_ready(m)
            st["times"].append(time.time() - t0)
        print(f"chunk {i + 1}: " + ", ".join(f"{n} {s['times'][-1]:.3f}s" for n, s in paths.items()),
              flush=True)

    steps = cfg.env_steps_per_chunk * cfg.num_seeds
    result = {
        "device_kind": jax.devices()[0].device_kind, "jax": jax.__version__,
        "env": a.env, "phase": a.phase, "size": a.size, "devices": a.devices,
        "num_seeds": a.num_seeds, "num_envs": cfg.num_envs, "batch_size": cfg.batch_size,
        "grad_updates_per_iteration": cfg.grad_updates_per_iteration,
        "env_steps_per_chunk": steps,
        "paths": {n: {"chunk_seconds": s["times"], "median_chunk_seconds": float(np.median(s["times"])),
                      "env_steps_per_second": steps / float(np.median(s["times"])),
                      "init_seconds": s["init_s"], "compile_seconds": s["compile_s"]}
                  for n, s in paths.items()},
    }
    result["sharded_over_plain_time"] = (result["paths"]["sharded"]["median_chunk_seconds"]
                                         / result["paths"]["plain"]["median_chunk_seconds"])
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(result, indent=2))
    print(f"sharded / plain chunk time: {result['sharded_over_plain_time']:.3f} "
          f"({result['device_kind']}); wrote {a.out}")


if __name__ == "__main__":
    main()
