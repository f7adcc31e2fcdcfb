"""Where the return bins put the rows of a retraining run's prefill (CPU, a few minutes).

Builds the trainer of `--env ant --phase recover --size full` at the given envs and prefill
size, runs its `init` (pi_pre loaded, the anchor set, the random-action prefill with its
return labels bootstrapped as `--retrain.label-critic` says), and reports, from the real
buffer and return range:

- the return labels of the anchor set and of the prefill rows, split by the state's own OOD
  flag (flipped rows, and rows in distribution: the Ant has turned over);
- the running range [R_min, R_max], B+'s lower edge and the share of each kind of row in B+;
- the same shares for lower values of R_min (one more extreme label is enough to lower it,
  and it never rises again), which is how the B+ share of flipped rows can grow in a run.

`--return-range anchor_set` bins over the anchor set's label range instead (fixed).
`--label-ood-value critic` bootstraps the labels with the critic's value at OOD next states too
(what the trainer did before session 8; the default is 0 there, `retrain.label_ood_value`).

    python experiments/archive/probe_return_bins.py --out return-bins.json
    python experiments/archive/probe_return_bins.py --return-range anchor_set --out return-bins-anchor.json
    python experiments/archive/probe_return_bins.py --label-ood-value critic --out return-bins-critic.json
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import numpy as np

from srlar_jax import abstraction, checkpoint, config as config_lib, pretrained, train


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="ant")
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--min-replay-size", type=int, default=262144)
    p.add_argument("--label-critic", default="pretrained", choices=("pretrained", "current"))
    p.add_argument("--return-range", default="running", choices=("running", "anchor_set"))
    p.add_argument("--label-ood-value", default=config_lib.RetrainConfig.label_ood_value,
                   choices=("zero", "critic"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--r-min", type=float, nargs="*", default=[-2000.0, -2500.0, -3000.0],
                   help="lower values of R_min to report the B+ shares for")
    p.add_argument("--out", default=None, help="write the figures as JSON here")
    args = p.parse_args()

    base = config_lib.preset(args.env, "full", "recover", protocol="fast")
    cfg = dataclasses.replace(
        base, num_seeds=1, num_envs=args.num_envs, min_replay_size=args.min_replay_size,
        total_env_steps=args.min_replay_size + 4 * args.num_envs * base.unroll_length,
        retrain=dataclasses.replace(base.retrain, label_critic=args.label_critic,
                                    return_range=args.return_range,
                                    label_ood_value=args.label_ood_value))
    nets, _ = pretrained.load("shipped", cfg)  # pi_pre and its anchor set
    trainer = train.make_trainer(cfg, nets)
    rs = jax.device_get(jax.jit(trainer.init)(jax.random.PRNGKey(args.seed)))

    n = int(rs.buffer.size)
    data = rs.buffer.data
    z = np.asarray(data.return_to_go[:n])
    flipped = np.asarray(data.obs_ood[:n]) > 0
    za = np.asarray(rs.retrain.anchor_set.return_to_go)
    rng = rs.retrain.return_range
    K, P = cfg.retrain.num_bins, cfg.retrain.num_positive_bins

    def quantiles(x):
        return {"n": int(x.size), **({} if not x.size else {
            "min": float(x.min()), "p1": float(np.percentile(x, 1)),
            "median": float(np.median(x)), "p99": float(np.percentile(x, 99)),
            "max": float(x.max())})}

    def shares(r_min, r_max):
        pos = np.asarray(abstraction.is_positive(abstraction.bin_index(z, r_min, r_max, K), K, P))
        pos_a = np.asarray(abstraction.is_positive(abstraction.bin_index(za, r_min, r_max, K), K, P))
        return {"r_min": float(r_min), "r_max": float(r_max),
                "positive_edge": float(abstraction.positive_edge(r_min, r_max, K, P)),
                "flipped_rows_in_b_plus": float(pos[flipped].mean()),
                "upright_rows_in_b_plus": float(pos[~flipped].mean()) if (~flipped).any() else None,
                "anchor_rows_in_b_plus": float(pos_a.mean())}

    out = {"env": cfg.env, "num_envs": cfg.num_envs, "prefill_rows": n,
           "label_critic": cfg.retrain.label_critic,
           "label_ood_value": cfg.retrain.label_ood_value,
           "return_range": cfg.retrain.return_range, "num_bins": K, "num_positive_bins": P,
           "device": str(jax.devices()[0].device_kind),
           "anchor_labels": quantiles(za), "flipped_labels": quantiles(z[flipped]),
           "upright_labels": quantiles(z[~flipped]),
           "range_after_prefill": shares(float(rng.r_min), float(rng.r_max)),
           "lower_r_min": [shares(r, float(rng.r_max)) for r in args.r_min
                           if r < float(rng.r_min) and cfg.retrain.return_range == "running"]}
    print(f"{cfg.env}: {n} prefill rows ({(~flipped).mean():.2%} upright), labels by "
          f"{cfg.retrain.label_critic} critic (V at OOD next states: "
          f"{cfg.retrain.label_ood_value}); {K} bins over the {cfg.retrain.return_range} "
          f"range, top {P} are B+")
    for name in ("anchor_labels", "flipped_labels", "upright_labels"):
        q = out[name]
        print(f"  {name:15s} n {q['n']:7d}" + ("" if not q["n"] else
              "  min {min:8.1f}  p1 {p1:8.1f}  median {median:8.1f}  p99 {p99:8.1f}  max {max:8.1f}"
              .format(**q)))
    print("  R_min      R_max   B+ edge  flipped in B+  upright in B+  anchors in B+")
    for s in [out["range_after_prefill"], *out["lower_r_min"]]:
        up = "-" if s["upright_rows_in_b_plus"] is None else f"{s['upright_rows_in_b_plus']:.3f}"
        print(f"  {s['r_min']:8.1f} {s['r_max']:8.1f} {s['positive_edge']:8.1f}  "
              f"{s['flipped_rows_in_b_plus']:13.3f}  {up:>13s}  {s['anchor_rows_in_b_plus']:13.3f}")
    if args.out:
        checkpoint.write_json(args.out, out)


if __name__ == "__main__":
    main()
