"""What stepping a chunk's evaluation beside its training envs saves: a chunk with its evaluation
as a program of its own (the CLI's) against the same chunk evaluating in its own physics calls.

    python3 experiments/benchmarks/bench_riding_evaluation.py --out $OUT/riding.json \
        --train-args '--env ant --retrain.methods srlar sac --num-seeds 10 --num-envs 64 --grad-updates-per-iteration 64'
    python experiments/benchmarks/bench_riding_evaluation.py --out /tmp/riding.json \
        --train-args '--env probe --size demo' --chunks 2            # CPU smoke test

For the config that `python -m srlar_jax.train TRAIN_ARGS` would run (its chunk size, one
chunk of the run's `iterations_per_chunk` iterations), both paths start from the same run
state after the prefill: A is `train_chunk` then `evaluate_chunk` (the policy at the chunk's
end), B is `train_chunk_riding` (the policy at the chunk's start, evaluated in the same physics
calls as the training envs, finished alone where the chunk is shorter than an episode). After
one warm-up chunk each, A and B alternate for --chunks timed chunks each. It reports the median
seconds of each, the ratio B / A, and the largest difference between the two evaluations of
the same policy with the same key (B's evaluation against `evaluate_chunk` of its incoming
policy), with the device kind; --out gets them as JSON.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shlex
import time

import jax
import numpy as np

from srlar_jax import cli, pretrained, train


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--train-args", required=True, metavar="ARGS",
                   help="the arguments of a `python -m srlar_jax.train` command (its config)")
    p.add_argument("--chunks", type=int, default=3, help="timed chunks per path")
    p.add_argument("--out", type=pathlib.Path, required=True)
    a = p.parse_args()
    if a.chunks < 1:
        p.error(f"--chunks must be >= 1, got {a.chunks}")

    cfg = cli.parse(shlex.split(a.train_args))[0].config
    initial = pretrained.load(cfg.retrain.pretrained, cfg)[0] if cfg.phase == "recover" else None
    trainer = train.make_trainer(cfg, initial)
    layout = train.seed_layout(trainer)
    start, _ = train.compiled_seed_functions(trainer, layout)
    train_chunk, evaluate = train.compiled_chunk_parts(trainer, layout)
    riding, key_of = train.compiled_chunk_riding(trainer, layout)
    keys = train.seed_keys(cfg)
    prefill, no = train.prefill_flag(trainer, True), train.prefill_flag(trainer, False)
    t0 = time.time()
    rs = jax.block_until_ready(train_chunk(start(keys), prefill)[0])
    print(f"start and prefill (with compiles) {time.time() - t0:.1f}s", flush=True)
    # Each path runs on its own copy of the state (the chunks donate theirs).
    copy = lambda tree: jax.tree.map(lambda x: x.copy(), tree)  # noqa: E731
    state = {"A": copy(rs), "B": copy(rs)}

    def run_a(s):
        s, m, k = train_chunk(s, no)
        m.update(evaluate(s.sac, k))
        return jax.block_until_ready((s, m))

    def run_b(s):
        return jax.block_until_ready(riding(s, no)[0]), None

    times = {"A": [], "B": []}
    for i in range(a.chunks + 1):
        for name, fn in (("A", run_a), ("B", run_b)):
            t = time.time()
            state[name] = fn(state[name])[0]
            dt = time.time() - t
            if i:
                times[name].append(dt)
            print(f"{'warm-up' if not i else f'chunk {i}'} {name}: {dt:.2f}s", flush=True)
    # The two evaluations of one policy with one key.
    s = copy(state["B"])
    alone = jax.device_get(evaluate(s.sac, key_of(s)))
    _, _, ridden = riding(copy(s), no)
    ridden = jax.device_get(ridden)
    diff = {k: float(np.max(np.abs(np.asarray(ridden[k]) - np.asarray(alone[k])))) for k in alone}
    med = {k: float(np.median(v)) for k, v in times.items()}
    out = {
        "train_args": a.train_args, "device": jax.devices()[0].device_kind,
        "num_seeds": cfg.num_seeds, "num_envs": cfg.num_envs, "num_eval_envs": cfg.num_eval_envs,
        "iterations_per_chunk": cfg.iterations_per_chunk, "unroll_length": cfg.unroll_length,
        "episode_length": cfg.episode_length, "seconds": times, "median_seconds": med,
        "ratio_riding_to_separate": med["B"] / med["A"],
        "max_abs_difference_of_the_evaluations": diff,
    }
    a.out.write_text(json.dumps(out, indent=1))
    print(f"separate {med['A']:.2f}s, riding {med['B']:.2f}s a chunk: ratio "
          f"{out['ratio_riding_to_separate']:.3f} ({out['device']}); evaluations differ by at "
          f"most {max(diff.values()):.3g}", flush=True)


if __name__ == "__main__":
    main()
