"""How long each program of a run takes to compile: where the time to the first training step goes.

    python3 experiments/benchmarks/bench_compile.py --out $OUT/compile.json            # one GPU, Ant, full
    python experiments/benchmarks/bench_compile.py --env hopper --size demo --variants train_sac \
        --out /tmp/compile.json                                             # CPU smoke test

The CLI compiles init (`Trainer.start`: networks, the anchor set, an empty buffer; no
physics) and, in a thread beside it, the chunk. The chunk program's first call is the
random-action prefill (its `prefill` argument True), so the first training step comes after
the longer of init's compile and run and the chunk's compile, then the prefill. (Before
experiments/results/2026-12-20-cpu-prefill-in-chunk init held the prefill, a second compile of
the physics step beside the chunk's.) By default (since
experiments/results/2026-12-20-cpu-split-evaluation) the chunk is two programs
(`train.compiled_chunk_parts`: the iterations, then the evaluation), compiled one after the
other in that thread: the first step waits only on the training part's compile, and the
evaluation's need only end before the first chunk does. With `--no-split-evaluation` the chunk is one program (`train.compiled_seed_functions`:
`Trainer.run_chunk`, the chunk's iterations and its evaluation). This script lowers and
compiles, one after another in one process, for each variant (the training phase's plain
SAC; retraining with srlar, from the shipped pi_pre as the CLI loads it), with the seeds axis
vmapped as the CLI does:

- init: `vmap(trainer.start)`;
- chunk: `vmap(trainer.run_chunk)` with its prefill flag, its state donated: the one-program
  chunk (`--no-split-evaluation`);
- train_chunk: `vmap(trainer.train_chunk)` with its flag, its state donated: the split's
  training part (the default);
- evaluate: `vmap(trainer.evaluate_chunk)`: the split's evaluation part;
- init_prefill (only when named in --programs): `vmap(trainer.init)`, init with the prefill
  in its own program, as the CLI compiled it before the prefill moved into the chunk.

Each figure is the median of --repeats fresh compiles (`jax.clear_caches()` between them; no
persistent compilation cache), in seconds, written to --out with the device kind.
"chunk_minus_evaluate_s" (chunk - evaluate) is an older estimate of a chunk without the
evaluation; "train_chunk_s" measures that program.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import time

import jax

from _args import json_object
from _variants import VARIANTS, variant_config, variant_trainer
from srlar_jax import train
from srlar_jax.config import SIZES


PROGRAMS = ("init", "chunk", "train_chunk", "evaluate", "init_prefill")


def compile_order(repeats: int, n: int) -> list[list[int]]:
    """The order each round compiles the n option sets in: round r starts at set r mod n, so
    with repeats >= n each set is compiled first in one round."""
    return [[(r + i) % n for i in range(n)] for r in range(repeats)]


def _compile_seconds(fn, args, options: dict) -> float:
    jax.clear_caches()
    t0 = time.perf_counter()
    fn.lower(*args).compile(options or None)
    return time.perf_counter() - t0


def bench_variant(name: str, args, option_sets: list[dict]) -> list[dict]:
    """One row per XLA option set: each program's median compile over --repeats rounds. Round r
    compiles the option sets in an order rotated by r, so that with repeats >= the number of
    sets each set comes first once (a process's first compiles may be slower)."""
    phase, method = VARIANTS[name]
    cfg = variant_config(name, args.env, args.size, num_seeds=args.seeds)
    trainer = variant_trainer(cfg)
    keys = jax.random.split(jax.random.PRNGKey(0), cfg.num_seeds)
    start, chunk = train.compiled_seed_functions(trainer)
    rs, flag = jax.eval_shape(start, keys), train.abstract_flag()
    train_chunk, evaluate = train.compiled_chunk_parts(trainer)
    programs = {
        "init_s": (start, (keys,)),
        "chunk_s": (chunk, (rs, flag)),
        "train_chunk_s": (train_chunk, (rs, flag)),
        "evaluate_s": (evaluate, (rs.sac, keys)),
        "init_prefill_s": (jax.jit(jax.vmap(trainer.init)), (keys,)),
    }
    programs = {k: v for k, v in programs.items() if k[:-2] in args.programs}
    times = [{k: [] for k in programs} for _ in option_sets]
    for order in compile_order(args.repeats, len(option_sets)):
        for j in order:
            for k, (fn, fargs) in programs.items():
                times[j][k].append(_compile_seconds(fn, fargs, option_sets[j]))
    rows = []
    for opts, t in zip(option_sets, times):
        out = {"variant": name, "phase": phase, "method": method, "xla_options": opts,
               "num_envs": cfg.num_envs, "num_seeds": cfg.num_seeds,
               "iterations_per_chunk": cfg.iterations_per_chunk,
               "grad_updates_per_iteration": cfg.grad_updates_per_iteration,
               "times_s": t}
        out.update({k: statistics.median(v) for k, v in t.items()})
        if "chunk_s" in out and "evaluate_s" in out:
            out["chunk_minus_evaluate_s"] = out["chunk_s"] - out["evaluate_s"]
        print(f"{name:10s} {json.dumps(opts):40s} " + " | ".join(
            f"{k[:-2]} {out[k]:6.1f}s" for k in programs), flush=True)
        rows.append(out)
    base = rows[0]
    for out in rows[1:]:
        out["ratio_to_first"] = {k: out[k] / base[k] for k in programs}
    return rows


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="ant")
    p.add_argument("--size", default="full", choices=SIZES)
    p.add_argument("--variants", nargs="+", default=["train_sac", "srlar"], choices=VARIANTS)
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--programs", nargs="+", choices=PROGRAMS, default=list(PROGRAMS[:4]),
                   help="which programs to compile (default all but init_prefill)")
    p.add_argument("--xla-options", nargs="+", type=json_object, default=[{}], metavar="JSON",
                   help="XLA option sets, each a JSON object given to every program's compile "
                        "(Lowered.compile's compiler_options; also exec_time_optimization_effort "
                        "or optimization_level): a row per set and ratios to the first, e.g. "
                        "'{}' '{\"xla_gpu_autotune_level\": 0}'")
    p.add_argument("--out", default=None)
    a = p.parse_args()
    # Fresh compiles only: a persistent cache named by $JAX_COMPILATION_CACHE_DIR (the test
    # suite sets one) would turn them into cache loads.
    jax.config.update("jax_enable_compilation_cache", False)
    dev = jax.devices()[0]
    print(f"compile times on {dev.device_kind} ({dev.platform}), {a.env} {a.size}", flush=True)
    rows = [row for v in a.variants for row in bench_variant(v, a, a.xla_options)]
    result = {"device_kind": dev.device_kind, "platform": dev.platform, "env": a.env,
              "size": a.size, "repeats": a.repeats, "rows": rows}
    if a.out:
        pathlib.Path(a.out).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
