"""Where one training iteration's time goes: each stage timed on its own, and whole chunks.

    python3 experiments/benchmarks/profile_step.py --out $OUT/profile.json                  # one GPU, Ant
    python experiments/benchmarks/profile_step.py --env hopper --size demo --iterations 4 \
        --repeats 2 --out /tmp/profile.json                                       # CPU smoke test

For each variant (--variants; default: the training phase's plain SAC, and retraining with
kl_only and srlar, all from the preset of --env / --size, one seed), it builds the trainer
(`train.make_trainer`, with the shipped pi_pre and anchor set for retraining, as the CLI loads
them) and times, after one warm-up call each, the median of --repeats calls, each running
--loop repetitions of the stage in one device-side `lax.scan` (so that the host's dispatch of
a call, slow for the large pytree of MJX states, is not counted), per repetition, of:

- collect: `Trainer.stages.collect`, unroll_length steps of every env by the policy;
- store: `stages.store`, return labels (srlar), normaliser update and the buffer insert
  (the buffer donated, as in the loop);
- sample: `stages.sample`, the iteration's grad_updates_per_iteration batches;
- update: `stages.updates`, the iteration's grad_updates_per_iteration steps on those batches
  (SAC; with kl_only its KL term; with srlar also the anchor sampling, aux reward and the
  encoder step, every `retrain.encoder_update_every`-th step);
- iteration: a whole `run_chunk` of --iterations iterations minus one `evaluate` (timed apart),
  divided by --iterations: what the loop really spends, the stages fused. The difference is
  only meaningful when the chunk's iterations outweigh the evaluation (on one H100 an Ant
  evaluation, 128 envs x 1000 steps, takes about as long as 300 iterations); at the CPU
  smoke test's sizes it can come out negative.

The stage functions are the ones `run_chunk` calls (train.Stages), jitted one by one, so
their sum can differ from the fused iteration. The encoder and aux reward's cost is the srlar
update minus the kl_only update on the same batches (their only difference), and whole
iterations give the same figure a second way (srlar iteration minus kl_only iteration).
Results (ms per iteration, each stage's share, env steps/s) go to --out with the device kind.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import statistics
import time

import jax
import jax.numpy as jnp

from _variants import VARIANTS, variant_config, variant_trainer
from srlar_jax.config import SIZES

STAGES = ("collect", "store", "sample", "update")


def _median_seconds(step, state, repeats: int):
    """Median wall time of `repeats` calls of state = step(state, i), after one warm-up."""
    state = jax.block_until_ready(step(state, -1))
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        state = jax.block_until_ready(step(state, i))
        times.append(time.perf_counter() - t0)
    return statistics.median(times), state


def profile_variant(name: str, args) -> dict:
    phase, method = VARIANTS[name]
    cfg = variant_config(name, args.env, args.size, num_seeds=1, num_evals=1)
    cfg = dataclasses.replace(cfg, min_replay_size=min(cfg.min_replay_size, args.min_replay_size))
    # One chunk of exactly --iterations iterations after the prefill.
    cfg = dataclasses.replace(cfg, total_env_steps=cfg.prefill_iterations * cfg.steps_per_iteration
                              + args.iterations * cfg.steps_per_iteration)
    assert cfg.iterations_per_chunk == args.iterations, cfg.iterations_per_chunk
    trainer = variant_trainer(cfg)
    st, g = trainer.stages, cfg.grad_updates_per_iteration
    key = jax.random.PRNGKey(args.seed)
    keys = lambda i: jax.random.fold_in(key, i + 1)  # noqa: E731

    t0 = time.perf_counter()
    rs = jax.block_until_ready(jax.jit(trainer.init)(key))
    init_s = time.perf_counter() - t0
    start = jax.tree.map(jnp.copy, rs.env_state)  # finished envs restart here (not donated)
    out = {"variant": name, "phase": phase, "method": method, "init_seconds": init_s,
           "num_envs": cfg.num_envs, "unroll_length": cfg.unroll_length,
           "batch_size": cfg.batch_size, "grad_updates_per_iteration": g,
           "steps_per_iteration": cfg.steps_per_iteration, "iterations": args.iterations}
    ms = {}

    reps = args.loop

    def per_rep(body, carry, *consts):
        """Seconds per repetition of carry = body(carry, *consts, key), run `reps` times in one
        device-side scan (no host dispatch between repetitions), median of the timed calls."""
        loop = jax.jit(lambda carry, consts, key: jax.lax.scan(
            lambda c, k: (body(c, *consts, k), None), carry, jax.random.split(key, reps))[0],
            donate_argnums=0)
        t, carry = _median_seconds(lambda c, i: loop(c, consts, keys(i)), carry, args.repeats)
        return t / reps, carry

    t, (env_state, episodes) = per_rep(
        lambda c, sac_state, start, k: st.collect(sac_state, *c, start, k)[:2],
        (rs.env_state, rs.episodes), rs.sac, start)
    ms["collect"] = 1e3 * t
    rs = rs.replace(env_state=env_state, episodes=episodes)  # the originals were donated
    trs = jax.jit(st.collect)(rs.sac, rs.env_state, rs.episodes, start, keys(10_000))[2]

    t, (sac_state, rstate, sstate, buf) = per_rep(
        lambda c, trs, k: st.store(*c, trs, k), (rs.sac, rs.retrain, rs.sero, rs.buffer), trs)
    ms["store"] = 1e3 * t
    rs = rs.replace(sac=sac_state, retrain=rstate, sero=sstate, buffer=buf)

    t, (buf, _) = per_rep(lambda c, k: (c[0], c[1] + jnp.sum(st.sample(c[0], k).reward)),
                          (rs.buffer, jnp.zeros(())))
    ms["sample"] = 1e3 * t
    rs = rs.replace(buffer=buf)
    batches = jax.jit(st.sample)(rs.buffer, keys(10_001))

    def sgd(c, batches, key):
        return st.updates(*c, batches, key)[0]

    t, (sac_state, rstate) = per_rep(sgd, (rs.sac, rs.retrain), batches)
    ms["update"] = 1e3 * t
    rs = rs.replace(sac=sac_state, retrain=rstate)
    del buf, batches

    evaluate = jax.jit(trainer.evaluate)
    t_eval, _ = _median_seconds(lambda c, i: evaluate(rs.sac, keys(i)), None, args.repeats)
    chunk = jax.jit(trainer.run_chunk, donate_argnums=0)
    t0 = time.perf_counter()
    chunk = chunk.lower(rs).compile()
    out["chunk_compile_seconds"] = time.perf_counter() - t0
    t_chunk, _ = _median_seconds(lambda c, i: chunk(c)[0], rs, args.repeats)
    ms["iteration"] = 1e3 * (t_chunk - t_eval) / args.iterations
    out.update(ms={k: round(v, 3) for k, v in ms.items()}, eval_ms=round(1e3 * t_eval, 3),
               chunk_ms=round(1e3 * t_chunk, 3))
    total = sum(ms[s] for s in STAGES)
    out["stage_sum_ms"] = round(total, 3)
    out["share_of_stage_sum"] = {s: round(ms[s] / total, 4) for s in STAGES}
    out["env_steps_per_second"] = cfg.steps_per_iteration / (ms["iteration"] / 1e3)
    print(f"{name}: " + ", ".join(f"{k} {v:.2f} ms" for k, v in ms.items())
          + f"; {out['env_steps_per_second']:,.0f} env steps/s", flush=True)
    return out


def table(results: dict) -> str:
    lines = ["| variant | " + " | ".join(f"{s} ms" for s in STAGES)
             + " | stage sum ms | iteration ms | env steps/s |",
             "|---|" + "---:|" * (len(STAGES) + 3)]
    for name, r in results.items():
        lines.append(f"| {name} | " + " | ".join(f"{r['ms'][s]:.2f}" for s in STAGES)
                     + f" | {r['stage_sum_ms']:.2f} | {r['ms']['iteration']:.2f} | "
                     f"{r['env_steps_per_second']:,.0f} |")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="ant")
    p.add_argument("--size", default="full", choices=SIZES)
    p.add_argument("--variants", nargs="+", default=["train_sac", "kl_only", "srlar"],
                   choices=tuple(VARIANTS))
    p.add_argument("--iterations", type=int, default=400, help="iterations of the timed chunk")
    p.add_argument("--repeats", type=int, default=3, help="timed calls per measurement")
    p.add_argument("--loop", type=int, default=50,
                   help="repetitions of a stage inside one timed call (a device-side scan)")
    p.add_argument("--min-replay-size", type=int, default=65_536,
                   help="cap on the prefill (only fills the buffer to sample from)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=pathlib.Path, required=True)
    a = p.parse_args(argv)

    result = {"device_kind": jax.devices()[0].device_kind, "jax": jax.__version__,
              "command": "python3 experiments/benchmarks/profile_step.py " + " ".join(argv or __import__("sys").argv[1:]),
              "variants": {}}
    for name in a.variants:
        result["variants"][name] = profile_variant(name, a)
        a.out.write_text(json.dumps(result, indent=2))  # after each, so a cut run keeps its part
    v = result["variants"]
    # The encoder and aux reward's cost in srlar (and in srlar_enc_once, its encoder stepping
    # once an iteration): the variant minus kl_only, their only difference.
    for name, field in (("srlar", "encoder_and_aux"), ("srlar_enc_once", "encoder_and_aux_srlar_enc_once")):
        if name in v and "kl_only" in v:
            enc_upd = v[name]["ms"]["update"] - v["kl_only"]["ms"]["update"]
            enc_iter = v[name]["ms"]["iteration"] - v["kl_only"]["ms"]["iteration"]
            it = v[name]["ms"]["iteration"]
            result[field] = {
                "update_ms": round(enc_upd, 3), "iteration_ms": round(enc_iter, 3),
                "share_of_srlar_iteration_from_stages": round(enc_upd / it, 4),
                "share_of_srlar_iteration_from_iterations": round(enc_iter / it, 4)}
    result["table"] = table(v)
    a.out.write_text(json.dumps(result, indent=2))
    print(result["table"])
    for field in ("encoder_and_aux", "encoder_and_aux_srlar_enc_once"):
        if field in result:
            print(f"{field}:", result[field])


if __name__ == "__main__":
    main()
