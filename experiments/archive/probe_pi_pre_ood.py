"""How the shipped pi_pre acts in and out of its training distribution (CPU, about 2 min).

Rolls the shipped policy for 50 steps from 16 normal-env resets and from 16 recovery-env
(flipped) resets, and prints the mean |pre-tanh mean| and mean log-std of its Gaussian. Out of
distribution the shipped Ant's means saturate tanh and its stds shrink: what made the KL of
Eq. 3 over every state pin the retrained policy (experiments/results/2026-12-13-retrain/).

    python experiments/archive/probe_pi_pre_ood.py [--env ant]
"""

import argparse

import jax
import numpy as np

from srlar_jax import checkpoint, envs, sac as sac_lib


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="ant", choices=envs.TASKS)
    p.add_argument("--steps", type=int, default=50)
    a = p.parse_args()
    cfg = sac_lib.SACConfig()
    normal, flipped = envs.make(a.env, "train", model="brax"), envs.make(a.env, "recover", model="brax")
    nets, _ = checkpoint.load_pretrained(a.env, normal.observation_size, normal.action_size, cfg, model="brax")
    sac = sac_lib.make_sac(normal.observation_size, normal.action_size, cfg)
    for name, env in (("normal", normal), ("flipped", flipped)):
        step = jax.jit(jax.vmap(env.step))
        state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 16))
        key, rows = jax.random.PRNGKey(1), []
        for _ in range(a.steps):
            key, k = jax.random.split(key)
            mean, log_std = sac.actor.apply(nets["policy_params"],
                                            sac.normalize(nets["normalizer"], state.obs))
            rows.append((float(np.abs(mean).mean()), float(np.mean(log_std))))
            state = step(state, sac.policy(nets["policy_params"], nets["normalizer"], state.obs, k))
        print(f"{a.env} {name:8s}: |pre-tanh mean| {rows[0][0]:.2f} at reset, {rows[-1][0]:.2f} "
              f"after {a.steps} steps; log-std {rows[0][1]:.2f} / {rows[-1][1]:.2f}")


if __name__ == "__main__":
    main()
