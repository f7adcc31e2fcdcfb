"""Does SRL-AR's aux reward grade the states on the way to a return? (CPU, about 10 minutes.)

Eq. 2 is meant as a dense guide out of distribution: r_aux = alpha dis(phi, B-) / dis(phi, B+)
should be larger for flipped states that are closer, in the encoder's abstraction, to the
high-return (B+) pairs, so that the agent is paid for moving towards a return before it gets
there. In GPU runs 7-11 the logged mean r_aux was 0.002-0.025 a step and no method with it
recovered. This probe asks whether the reward, as the trainer computes it, rises as a return
comes near.

1. Builds the trainer of `--env ant --phase recover --size full` (pi_pre and its anchor set
   shipped) at the given envs, prefill size and batch size, and runs its `init`: the
   random-action prefill with its return labels, as in a run.
2. Trains with the trainer's own retraining step (`Trainer.stages.update`: SAC, the KL, the
   encoder on Eq. 1) on batches of that buffer, and after each of `--updates` updates
3. scores, with `Retrainer.aux_rewards` (the step's own anchor sampling and Eq. 2, anchors drawn
   for a replay batch), the states of a separate rollout: recovery Ants under uniform random
   actions held `--hold` steps (the prefill's exploration), grouped by how many steps before
   their first return each state was (0: the first upright state; then the states after it,
   upright or fallen again, still under random actions), against the flipped states of the
   envs that never returned and against pi_pre's anchor-set pairs (upright, B+).

r_aux is paid only where the next state is OOD; the pair one step before the return leads to
an in-distribution state and is paid the task reward instead, but it is scored here too.

    python experiments/archive/probe_aux_shaping.py --out aux-shaping.json
    python experiments/archive/probe_aux_shaping.py --retrain lambda2=0 --out aux-shaping-no-push.json
    python experiments/archive/probe_aux_shaping.py --table aux-shaping.json aux-shaping-no-push.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from _rollouts import held_random_start
from srlar_jax import abstraction, checkpoint, config as config_lib, pretrained, train

# Steps before the first return, grouped: [lo, hi] inclusive.
GROUPS = ((1, 1), (2, 5), (6, 20), (21, 50), (51, 100), (101, 10**9))


def rollout(env, num_envs: int, num_steps: int, hold: int, key):
    """Recovery-env states under held uniform random actions: obs (T, E, O), actions (T, E, A),
    and each env's first step in distribution (T where it never returned)."""
    state, actions = held_random_start(env, key, num_envs, num_steps, hold)

    def step(state, t):
        a = actions[t // hold]
        return jax.vmap(env.step)(state, a), (state.obs, a, state.metrics["ood"])

    _, (obs, act, ood) = jax.lax.scan(step, state, jnp.arange(num_steps))
    upright = ood < 0.5
    first = jnp.where(jnp.any(upright, 0), jnp.argmax(upright, 0), num_steps)
    return obs, act, first


TABLE_GROUPS = ("1-1", "2-5", "6-20", "51-100", "never returned", "0 (the first upright state)",
                "anchor set (pi_pre upright)", "anchor states, random actions")


def table(paths) -> str:
    """The median r_aux of each group, as Markdown, from the probe's JSON files."""
    lines = ["| file | retrain changes | updates | encoder steps | " + " | ".join(TABLE_GROUPS)
             + " | Spearman (r_aux, nearness) |",
             "|---|---|---:|---:|" + "---:|" * len(TABLE_GROUPS) + "---:|"]
    for path in paths:
        with open(path) as f:
            d = json.load(f)
        for row in d["scores"]:
            cells = [f"{row['groups'][g]['median']:.3f}" if g in row["groups"] else "-"
                     for g in TABLE_GROUPS]
            changes = d.get("retrain_changes", []) + (
                [f"unroll_length={d['unroll_length']}"] if d.get("unroll_length", 1) != 1 else []) + (
                ["as iterations"] if d.get("as_iterations") else [])
            every = d["retrain"].get("encoder_update_every", 1) if d.get("as_iterations") else 1
            lines.append(f"| {os.path.basename(path)} | {' '.join(changes) or '-'} "
                         f"| {row['updates']} | {row['updates'] // every} | " + " | ".join(cells)
                         + f" | {row['spearman_r_aux_vs_nearness']:.3f} |")
    return "\n".join(lines)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--table", nargs="+", default=None, metavar="JSON",
                   help="print the Markdown table of these result files and exit")
    p.add_argument("--env", default="ant")
    p.add_argument("--num-envs", type=int, default=256, help="envs of the trainer's prefill")
    p.add_argument("--min-replay-size", type=int, default=65536)
    p.add_argument("--batch-size", type=int, default=1024)
    p.add_argument("--updates", type=int, nargs="+", default=[0, 500, 2000],
                   help="score after this many retraining updates (increasing)")
    p.add_argument("--probe-envs", type=int, default=256)
    p.add_argument("--probe-steps", type=int, default=500)
    p.add_argument("--hold", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--unroll-length", type=int, default=None,
                   help="env steps per collection chunk, so per return label (the preset's: 1); "
                        "longer chunks give multi-step labels")
    p.add_argument("--retrain", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="retrain config fields to change, e.g. lambda2=0 distance=cosine")
    p.add_argument("--as-iterations", action="store_true",
                   help="run the updates as the trainer's iterations (`Trainer.stages.updates`: "
                        "grad_updates_per_iteration updates each, the encoder stepping on the "
                        "first of every retrain.encoder_update_every) instead of one "
                        "`stages.update` at a time; needed for encoder_update_every > 1")
    p.add_argument("--out", default=None, help="write the figures as JSON here")
    args = p.parse_args()
    if args.table:
        print(table(args.table))
        return
    if sorted(args.updates) != args.updates or args.updates[0] < 0:
        p.error("--updates must be non-negative and increasing")

    base = config_lib.preset(args.env, "full", "recover", protocol="fast")
    changes = {}
    for item in args.retrain:
        name, _, value = item.partition("=")
        if not hasattr(base.retrain, name) or not value:
            p.error(f"--retrain {item!r}: expected FIELD=VALUE with a field of RetrainConfig")
        current = getattr(base.retrain, name)
        changes[name] = (value.lower() in ("1", "true") if isinstance(current, bool)
                         else type(current)(value))
    base = dataclasses.replace(base, retrain=dataclasses.replace(base.retrain, **changes))
    unroll = args.unroll_length or base.unroll_length
    cfg = dataclasses.replace(
        base, num_seeds=1, num_envs=args.num_envs, min_replay_size=args.min_replay_size,
        batch_size=args.batch_size, unroll_length=unroll,
        total_env_steps=args.min_replay_size + 4 * args.num_envs * unroll)
    config_lib.validate(cfg)
    g = cfg.grad_updates_per_iteration
    if cfg.retrain.encoder_update_every > 1 and not args.as_iterations:
        p.error("retrain.encoder_update_every > 1 acts only in the trainer's iterations: "
                "add --as-iterations")
    if args.as_iterations and any(n % g for n in args.updates):
        p.error(f"--as-iterations: every --updates value must be a multiple of "
                f"grad_updates_per_iteration ({g})")
    nets, _ = pretrained.load("shipped", cfg)  # pi_pre and its anchor set
    trainer = train.make_trainer(cfg, nets)
    env_probe = trainer.env  # the recovery env
    retrainer = trainer.retrainer
    t0 = time.time()
    key = jax.random.PRNGKey(args.seed)
    k_init, k_roll, k_train, k_score = jax.random.split(key, 4)
    rs = jax.jit(trainer.init)(k_init)
    obs, act, first = jax.device_get(jax.jit(
        lambda k: rollout(env_probe, args.probe_envs, args.probe_steps, args.hold, k))(k_roll))
    print(f"init + prefill and the probe rollout: {time.time() - t0:.0f}s; "
          f"{int((first < args.probe_steps).sum())} of {args.probe_envs} probe envs returned "
          f"within {args.probe_steps} steps", flush=True)

    # The probe's pairs, by steps before the first return (0: never returned, flipped).
    t_idx = np.arange(args.probe_steps)[:, None]
    returned = first[None, :] < args.probe_steps
    before = np.where(returned, first[None, :] - t_idx, 0)
    groups = {f"{lo}-{hi}" if hi < 10**9 else f">{lo - 1}": returned & (before >= lo) & (before <= hi)
              for lo, hi in GROUPS}
    groups["0 (the first upright state)"] = returned & (before == 0)
    groups["after the return"] = returned & (before < 0)
    groups["never returned"] = ~returned & (t_idx >= 0)
    rng = np.random.default_rng(args.seed)
    picks = {}
    for name, mask in groups.items():  # at most 4096 pairs a group
        t, e = np.nonzero(mask)
        sel = rng.permutation(t.size)[:4096]
        picks[name] = (t[sel], e[sel])
    aset = rs.retrain.anchor_set
    a_rows = rng.permutation(aset.obs.shape[0])[:4096]

    @partial(jax.jit, static_argnums=2)
    def train_steps(rs, key, n):
        def one(rs, k):
            k_s, k_u = jax.random.split(k)
            batch = jax.tree.map(lambda x: x[0], trainer.stages.sample(rs.buffer, k_s))
            sac_state, rstate, m = trainer.stages.update(rs.sac, rs.retrain, batch, k_u)
            return rs.replace(sac=sac_state, retrain=rstate), m

        def iteration(rs, k):  # g updates on g batches, as in a run's iteration
            k_s, k_u = jax.random.split(k)
            batches = trainer.stages.sample(rs.buffer, k_s)
            (sac_state, rstate), m = trainer.stages.updates(rs.sac, rs.retrain, batches, k_u)
            return rs.replace(sac=sac_state, retrain=rstate), m

        if args.as_iterations:
            return jax.lax.scan(iteration, rs, jax.random.split(key, n // g))
        return jax.lax.scan(one, rs, jax.random.split(key, n))

    @jax.jit
    def score(rs, o, a, key):
        k_s, k_a = jax.random.split(key)
        batch = jax.tree.map(lambda x: x[0], trainer.stages.sample(rs.buffer, k_s))
        return retrainer.aux_rewards(rs.sac, rs.retrain, batch, o, a, k_a)

    @jax.jit
    def pi_pre_action(sac_state, o, key):
        return trainer.sac.policy(sac_state.reference_policy_params,
                                  sac_state.reference_normalizer, o, key)

    def spearman(x, y):
        rx, ry = np.argsort(np.argsort(x)), np.argsort(np.argsort(y))
        return float(np.corrcoef(rx, ry)[0, 1])

    def stats(r):
        r = np.asarray(r)
        return {"n": int(r.size), "mean": float(r.mean()), "median": float(np.median(r)),
                "p90": float(np.percentile(r, 90)), "max": float(r.max())}

    out = {"env": cfg.env, "num_envs": cfg.num_envs, "prefill_rows": int(rs.buffer.size),
           "batch_size": cfg.batch_size, "probe_envs": args.probe_envs,
           "probe_steps": args.probe_steps, "hold": args.hold, "unroll_length": cfg.unroll_length,
           "probe_returned": int((first < args.probe_steps).sum()),
           "device": str(jax.devices()[0].device_kind), "retrain_changes": args.retrain,
           "as_iterations": args.as_iterations, "grad_updates_per_iteration": g,
           "retrain": dataclasses.asdict(cfg.retrain),
           "scores": []}
    # The prefill's return labels (Z of Eq. 1's bins): their spread, and the share at or above
    # B+'s lower edge, for the rows whose next state is flipped and those back upright.
    size = int(rs.buffer.size)
    data = jax.device_get(jax.tree.map(lambda x: x[:size], rs.buffer.data))
    rng_ = jax.device_get(rs.retrain.return_range)
    edge = float(abstraction.positive_edge(rng_.r_min, rng_.r_max, cfg.retrain.num_bins,
                                           cfg.retrain.num_positive_bins))
    z = np.asarray(data.return_to_go)
    flipped = np.asarray(data.ood) > 0.5
    out["prefill_labels"] = {
        "r_min": float(rng_.r_min), "r_max": float(rng_.r_max), "positive_edge": edge,
        **{name: {"n": int(m.sum()), "quantiles_5_50_95": np.percentile(z[m], [5, 50, 95]).tolist()
                  if m.any() else None, "at_or_above_edge": float((z[m] >= edge).mean()) if m.any() else None}
           for name, m in (("next state flipped", flipped), ("next state upright", ~flipped))}}
    print(f"prefill labels over [{float(rng_.r_min):.1f}, {float(rng_.r_max):.1f}], B+ from {edge:.1f}: "
          + "; ".join(f"{k}: n {v['n']}, 5/50/95% {v['quantiles_5_50_95']}, in B+ {v['at_or_above_edge']}"
                      for k, v in out["prefill_labels"].items() if isinstance(v, dict)), flush=True)
    done = 0
    for n in args.updates:
        steps = n - done
        m = {}
        if steps:
            # A fixed scan length per call would recompile per distinct n; these are few.
            rs, m = train_steps(rs, jax.random.fold_in(k_train, n), steps)
            m = {k: float(np.asarray(v)[-1]) for k, v in jax.device_get(m).items()
                 if k.startswith(("encoder/", "retrain/"))}
        done = n
        row = {"updates": n, "last_update_metrics": m, "groups": {}}
        k = jax.random.fold_in(k_score, n)
        for name, (t, e) in picks.items():
            if t.size:
                row["groups"][name] = stats(score(rs, obs[t, e], act[t, e], k))
        row["groups"]["anchor set (pi_pre upright)"] = stats(
            score(rs, aset.obs[a_rows], aset.action[a_rows], k))
        # Which half of (s, a) the encoder tells apart: the anchor states with uniform random
        # actions, and the probe's first upright states with pi_pre's (sampled) action.
        random_a = jax.random.uniform(jax.random.fold_in(k, 1), aset.action[a_rows].shape,
                                      minval=-1.0, maxval=1.0)
        row["groups"]["anchor states, random actions"] = stats(
            score(rs, aset.obs[a_rows], random_a, k))
        t0_, e0_ = picks["0 (the first upright state)"]
        if t0_.size:
            o0 = obs[t0_, e0_]
            a_pre = pi_pre_action(rs.sac, o0, jax.random.fold_in(k, 2))
            row["groups"]["first upright state, pi_pre's action"] = stats(score(rs, o0, a_pre, k))
        # Whether r_aux grows as the return nears, over the flipped states 1-100 steps before
        # it: Spearman's rank correlation of r_aux with -(steps before the return).
        t_n, e_n = np.nonzero(returned & (before >= 1) & (before <= 100))
        r_n = np.asarray(score(rs, obs[t_n, e_n], act[t_n, e_n], k))
        row["spearman_r_aux_vs_nearness"] = spearman(r_n, -before[t_n, e_n])
        out["scores"].append(row)
        print(f"after {n} updates ({time.time() - t0:.0f}s)"
              + (f": encoder push {m['encoder/push']:.2f}, pull {m['encoder/pull']:.3f}, "
                 f"w accuracy {m['encoder/w_accuracy']:.3f}, batch r_aux {m['retrain/aux_reward']:.4f}"
                 if m else ""), flush=True)
        print("  steps before return                    n    r_aux mean   median      p90      max")
        for name, s in row["groups"].items():
            print(f"  {name:38s} {s['n']:5d} {s['mean']:10.4f} {s['median']:8.4f} "
                  f"{s['p90']:8.4f} {s['max']:8.4f}")
        print(f"  Spearman rank correlation of r_aux with nearness to the return (1-100 steps "
              f"before it): {row['spearman_r_aux_vs_nearness']:.3f}")
    if args.out:
        checkpoint.write_json(args.out, out)


if __name__ == "__main__":
    main()
