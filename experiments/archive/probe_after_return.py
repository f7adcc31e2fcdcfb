"""What a return is worth in the recovery Ant: the reward after the first return (CPU, minutes).

The score of retraining (and the env reward it learns from) is 0 in OOD states. Once the agent
is back in distribution it is paid the task reward, v + 1 - 0.5 |a|^2 for Ant, and the episode
ends if it leaves the distribution again. So a return is worth something only if what the
agent does afterwards earns more than 0 in total; staying flipped for 1000 steps scores exactly
0. This probe measures that value for three behaviours after a return.

Every env starts flipped (the recovery spawn) and acts with uniform random actions held for
`--hold` control steps (the retraining prefill's exploration) until its first return. From
then on it acts with one of
- `random`: the same random actions continue (what the prefill records),
- `zero`: zero actions (no control cost; the Ant lies still on whatever it landed on),
- `pi_pre`: the shipped pretrained policy, deterministic (its mean action).
The pre-return actions are the same for the three (same key, same MJX steps), so the three
differ only after the return. For each, over the envs that returned: the OOD-zeroed reward
summed from the return to the end of the episode (re-flip or 1000 steps), the steps spent in
distribution, and the fraction that left the distribution again (a termination; the rest ran
to the time limit).

With `--before RUN_DIR` the actions before the first return come from that retraining run's
final policy instead (sampled, as it acted in training), and `random` after the return becomes
`same`: that policy carries on. `pi_pre` after it is then the combination a KL to pi_pre in
distribution aims at: the retrained policy's turn-over, then pi_pre's walk.

`--pi-pre DIR` takes pi_pre from a pretrained directory (params/ + pretrained.json) instead of
the shipped Ant, loaded as every non-SeRO method loads it (a dropout actor with its dropout
off), e.g. `srlar_jax/assets/pretrained/ant-sero`. The pre-return actions depend only on
`--seed`, so runs that differ only in `--pi-pre` follow the same returns. `--behaviours`
runs a subset.

    python experiments/archive/probe_after_return.py [--envs 64] [--steps 1000] [--hold 5] [--before RUN_DIR] [--pi-pre DIR] [--behaviours pi_pre] [--out F.json]
"""

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from _rollouts import held_random_start
from srlar_jax import checkpoint, envs, evaluate, sac as sac_lib

BEHAVIOURS = ("random", "zero", "pi_pre")


def make_probe(env, sac, nets, num_envs: int, num_steps: int, hold: int, before=None):
    """One jitted probe per behaviour. `before`: an `evaluate.LoadedPolicy` acting (sampled)
    until the first return instead of the held random actions; "random" after the return is
    then that policy carrying on."""
    def run(key, behaviour: str):
        state, random_actions = held_random_start(env, key, num_envs, num_steps, hold)
        k_act = jax.random.split(key)[1]  # the actions' key; `before` samples with it

        def step(carry, t):
            state, alive, terminated = carry
            a_random = random_actions[t // hold]
            if before is not None:
                a_random = before.sac.policy(before.policy_params, before.normalizer, state.obs,
                                             jax.random.fold_in(k_act, t))
            if behaviour == "random":
                a_post = a_random
            elif behaviour == "zero":
                a_post = jnp.zeros_like(a_random)
            else:
                a_post = sac.policy(nets["policy_params"], nets["normalizer"], state.obs,
                                    deterministic=True)
            returned = state.info["returned"] > 0
            action = jnp.where(returned[:, None], a_post, a_random)
            nxt = jax.vmap(env.step)(state, action)
            counted = alive & returned  # steps after the first return, until the episode ends
            out = dict(reward=jnp.where(counted, nxt.reward, 0.0),
                       in_dist=jnp.where(counted, 1.0 - nxt.metrics["ood"], 0.0),
                       ctrl=jnp.where(counted & (nxt.metrics["ood"] < 0.5),
                                      env.ctrl_cost * jnp.sum(action**2, -1), 0.0))
            terminated = terminated | (alive & (nxt.info["termination"] > 0.5))
            alive = alive & (nxt.done < 0.5)
            return (nxt, alive, terminated), out

        init = (state, jnp.ones(num_envs, bool), jnp.zeros(num_envs, bool))
        (last, alive, terminated), outs = jax.lax.scan(step, init, jnp.arange(num_steps))
        returned = last.info["returned"] > 0
        return dict(returned=returned, terminated=terminated,
                    reward=outs["reward"].sum(0), in_dist_steps=outs["in_dist"].sum(0),
                    ctrl_cost=outs["ctrl"].sum(0))

    return {b: jax.jit(lambda key, b=b: run(key, b)) for b in BEHAVIOURS}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", type=int, default=64)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--hold", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--before", default=None, metavar="RUN_DIR",
                   help="act with this retraining run's final policy until the first return")
    p.add_argument("--pi-pre", default="shipped", metavar="DIR",
                   help="pi_pre: 'shipped' (the shipped Ant) or a pretrained directory")
    p.add_argument("--behaviours", nargs="+", choices=BEHAVIOURS, default=list(BEHAVIOURS))
    p.add_argument("--out", default=None, help="write the table as JSON here")
    a = p.parse_args()
    before = evaluate.load_run_policy(a.before) if a.before else None
    cfg = sac_lib.SACConfig()
    env = envs.make("ant", "recover", model="brax")
    pi_pre = checkpoint.shipped_dir("ant", model="brax") if a.pi_pre == "shipped" else a.pi_pre
    nets, _ = checkpoint.load_pretrained_dir(pi_pre, "ant", env.observation_size,
                                             env.action_size, cfg)
    sac = sac_lib.make_sac(env.observation_size, env.action_size, cfg)
    probes = make_probe(env, sac, nets, a.envs, a.steps, a.hold, before)
    key = jax.random.PRNGKey(a.seed)
    rows = []
    how = (f"{before.source}, sampled," if before else f"random actions held {a.hold} steps")
    print(f"ant recover, {a.envs} envs x {a.steps} steps, {how} until the first return; then "
          f"(pi_pre: {a.pi_pre}):")
    print("| after the return | returned | OOD-zeroed return after it: mean | median | min | max "
          "| share > 0 | in-distribution steps (mean) | left the distribution again | control cost (mean) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for b, probe in ((b, probes[b]) for b in a.behaviours):
        r = jax.device_get(probe(key))
        m = r["returned"]
        n = int(m.sum())
        b = "same" if (before and b == "random") else b
        row = dict(behaviour=b, envs=a.envs, returned=n)
        if n:
            ret = r["reward"][m]
            row.update(return_mean=float(ret.mean()), return_median=float(np.median(ret)),
                       return_min=float(ret.min()), return_max=float(ret.max()),
                       share_positive=float((ret > 0).mean()),
                       in_dist_steps=float(r["in_dist_steps"][m].mean()),
                       left_again=float(r["terminated"][m].mean()),
                       ctrl_cost=float(r["ctrl_cost"][m].mean()))
            print(f"| {b} | {n}/{a.envs} | {row['return_mean']:.1f} | {row['return_median']:.1f} | "
                  f"{row['return_min']:.1f} | {row['return_max']:.1f} | {row['share_positive']:.2f} | "
                  f"{row['in_dist_steps']:.0f} | {row['left_again']:.2f} | {row['ctrl_cost']:.1f} |")
        else:
            print(f"| {b} | 0/{a.envs} | - | - | - | - | - | - | - | - |")
        rows.append(row)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(dict(args=vars(a), rows=rows), f, indent=1)


if __name__ == "__main__":
    main()
