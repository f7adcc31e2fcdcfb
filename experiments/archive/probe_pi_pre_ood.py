"""How a pi_pre acts in and out of its training distribution (CPU, about 2 min a policy).

Rolls each policy for 50 steps from 16 normal-env resets and from 16 recovery-env (flipped)
resets, and prints the mean |pre-tanh mean| and mean log-std of its Gaussian, at the reset and
over all steps. Out of distribution the brax-model Ant's means saturate tanh and its stds
shrink: what made the KL of Eq. 3 over every state pin the retrained policy
(experiments/results/2026-12-13-retrain/). `--pretrained DIR ...` compares other policies (a
run's pretrained/ directory, or "shipped") on `--model`.

    python experiments/archive/probe_pi_pre_ood.py [--env ant] [--model brax]
    python experiments/archive/probe_pi_pre_ood.py --model sero --pretrained shipped DIR
"""

import argparse

import jax
import numpy as np

from srlar_jax import checkpoint, envs, sac as sac_lib


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="ant", choices=envs.TASKS)
    p.add_argument("--model", default="brax", choices=("brax", "sero"))
    p.add_argument("--pretrained", nargs="+", default=["shipped"],
                   help="pretrained/ directories, or 'shipped' (the env's shipped pi_pre; on "
                        "model sero without a SAC one, SeRO's dropout actor, dropout off)")
    p.add_argument("--steps", type=int, default=50)
    a = p.parse_args()
    cfg = sac_lib.SACConfig()
    normal = envs.make(a.env, "train", model=a.model)
    flipped = envs.make(a.env, "recover", model=a.model)
    sac = sac_lib.make_sac(normal.observation_size, normal.action_size, cfg)
    for source in a.pretrained:
        if source == "shipped":
            try:
                nets, _ = checkpoint.load_pretrained(a.env, normal.observation_size,
                                                     normal.action_size, cfg, model=a.model)
            except checkpoint.CheckpointError:
                nets, _ = checkpoint.load_pretrained(a.env, normal.observation_size,
                                                     normal.action_size, cfg, model=a.model,
                                                     method="sero")
                source = "shipped (SeRO's dropout actor)"
        else:
            nets, _ = checkpoint.load_pretrained_dir(source, a.env, normal.observation_size,
                                                     normal.action_size, cfg)
        for name, env in (("normal", normal), ("flipped", flipped)):
            step = jax.jit(jax.vmap(env.step))
            state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 16))
            key, rows = jax.random.PRNGKey(1), []
            for _ in range(a.steps):
                key, k = jax.random.split(key)
                mean, log_std = sac.actor.apply(nets["policy_params"],
                                                sac.normalize(nets["normalizer"], state.obs))
                rows.append((float(np.abs(mean).mean()), float(np.mean(log_std))))
                state = step(state, sac.policy(nets["policy_params"], nets["normalizer"],
                                               state.obs, k))
            over = np.mean(rows, axis=0)
            print(f"{source} | {a.env} {name:8s} | |pre-tanh mean| {rows[0][0]:.2f} at reset, "
                  f"{over[0]:.2f} over {a.steps} steps | log-std {rows[0][1]:.2f} / {over[1]:.2f}",
                  flush=True)


if __name__ == "__main__":
    main()
