"""Where Eq. 3's KL to pi_pre sits in a retraining run's replay buffer (CPU, ~1-2 min a run).

Restores a run's last checkpoint (`RUN_DIR/checkpoints`, the whole run state), takes the
buffer's in-distribution states (obs_ood == 0, the states Eq. 3 is taken on by default) and
splits KL(pi || pi_pre) there, both log-stds floored as the trainer floors them, into its mean
part (sum of (mu - mu_pre)^2 / 2 sigma_pre^2) and the rest, its share from action dimensions
where pi's or pi_pre's pre-tanh mean is saturated (|mu| > 2), and how it spreads over states
(median, 90th percentile, share of the top 10% of states) and over the torso's height (Ant:
observation 0). Per seed of the run.

    python experiments/archive/probe_kl_states.py RUN_DIR [RUN_DIR ...]
"""

import argparse
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from srlar_jax import checkpoint, cli, pretrained as pretrained_lib, rundir, train


def _kl_parts(mean, log_std, ref_mean, ref_log_std):
    """Per state and action dimension: (mean part, the rest) of KL(N || N_ref)."""
    mean_part = 0.5 * ((mean - ref_mean) * jnp.exp(-ref_log_std)) ** 2
    rest = 0.5 * (jnp.exp(2.0 * (log_std - ref_log_std)) - 1.0) - (log_std - ref_log_std)
    return mean_part, rest


def probe(run_dir: pathlib.Path) -> list[dict]:
    # The run's own command, less the options of one call (rundir.resumed_argv).
    cfg = cli.parse(rundir.resumed_argv(["--resume", str(run_dir)])[:-2])[0].config
    initial, _ = pretrained_lib.load(cfg.retrain.pretrained, cfg)
    trainer = train.make_trainer(cfg, initial)
    start, _ = train.compiled_seed_functions(trainer)
    abstract = jax.eval_shape(start, train.seed_keys(cfg))
    done = rundir.committed_checkpoints(run_dir / "checkpoints")
    rs = checkpoint.restore_pytree(done[-1], abstract)
    floor = cfg.retrain.kl_log_std_floor
    sac = trainer.sac
    labels = cfg.retrain.seed_labels(cfg.num_seeds)
    out = []
    for s in range(cfg.num_seeds):
        buf = jax.tree.map(lambda x: x[s], rs.buffer)
        st = jax.tree.map(lambda x: x[s], rs.sac)
        n = int(buf.size)
        obs, obs_ood = np.asarray(buf.data.obs)[:n], np.asarray(buf.data.obs_ood)[:n]
        obs = obs[obs_ood == 0]
        mean, log_std = sac.actor.apply(st.policy_params, sac.normalize(st.normalizer, obs))
        ref_mean, ref_log_std = sac.actor.apply(st.reference_policy_params,
                                                sac.normalize(st.reference_normalizer, obs))
        mean_part, rest = _kl_parts(mean, jnp.maximum(log_std, floor), ref_mean,
                                    jnp.maximum(ref_log_std, floor))
        kl_dim = np.asarray(mean_part + rest)
        kl = kl_dim.sum(-1)
        sat = (np.abs(np.asarray(mean)) > 2) | (np.abs(np.asarray(ref_mean)) > 2)
        order = np.sort(kl)[::-1]
        z = obs[:, 0]
        bins = np.quantile(z, [0, 0.25, 0.5, 0.75, 1.0])
        by_height = [float(kl[(z >= lo) & (z <= hi)].mean()) for lo, hi in zip(bins[:-1], bins[1:])]
        out.append({
            "run": str(run_dir), "seed": s, "method": labels[s],
            "env_steps": int(np.asarray(rs.env_steps)[s]),
            "in_distribution_rows": int(len(obs)), "buffer_rows": n,
            "kl_mean": float(kl.mean()), "kl_median": float(np.median(kl)),
            "kl_p90": float(np.quantile(kl, 0.9)),
            "top10pct_share": float(order[: max(1, len(order) // 10)].sum() / order.sum()),
            "mean_part_share": float(np.asarray(mean_part).sum() / kl_dim.sum()),
            "saturated_dims_share": float(kl_dim[sat].sum() / kl_dim.sum()),
            "saturated_dims_fraction": float(sat.mean()),
            "policy_abs_mean": float(np.abs(np.asarray(mean)).mean()),
            "pi_pre_abs_mean": float(np.abs(np.asarray(ref_mean)).mean()),
            "policy_log_std": float(np.asarray(log_std).mean()),
            "pi_pre_log_std": float(np.asarray(ref_log_std).mean()),
            "height_quartiles": [round(float(b), 3) for b in bins],
            "kl_by_height_quartile": by_height,
        })
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=pathlib.Path)
    p.add_argument("--out", type=pathlib.Path, help="write the rows as JSON")
    a = p.parse_args()
    rows = [row for run in a.runs for row in probe(run)]
    print("| run | seed | method | in-dist rows | KL mean | median | p90 | top 10% share | mean part | "
          "saturated dims (share of KL / of dims) | \\|mu\\| pi / pi_pre | log-std pi / pi_pre | "
          "KL by height quartile |")
    print("|---" * 13 + "|")
    for r in rows:
        print(f"| {pathlib.Path(r['run']).name} | {r['seed']} | {r['method']} | "
              f"{r['in_distribution_rows']} | {r['kl_mean']:.0f} | {r['kl_median']:.0f} | "
              f"{r['kl_p90']:.0f} | {r['top10pct_share']:.2f} | {r['mean_part_share']:.2f} | "
              f"{r['saturated_dims_share']:.2f} / {r['saturated_dims_fraction']:.2f} | "
              f"{r['policy_abs_mean']:.2f} / {r['pi_pre_abs_mean']:.2f} | "
              f"{r['policy_log_std']:.2f} / {r['pi_pre_log_std']:.2f} | "
              + ", ".join(f"{x:.0f}" for x in r["kl_by_height_quartile"]) + " |")
    if a.out:
        checkpoint.write_json(a.out, rows)


if __name__ == "__main__":
    main()
