"""A SeRO pi_pre's episodes from the normal reset and from the recovery spawn, its dropout on
(as SeRO acts and evaluates) and off (as it stands in for SAC's pi_pre in the other methods).

    python experiments/archive/probe_pi_pre_spawn.py --pretrained DIR --episodes 16 [--out F.json]
"""

import argparse

import jax

from srlar_jax import checkpoint, evaluate
from srlar_jax.sac import make_sac


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pretrained", required=True, help="a pretrained/ directory of SeRO's actor")
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--out", help="write the figures to this JSON file")
    a = p.parse_args()
    pol = evaluate.load_pretrained_policy(a.pretrained)
    rows = []
    for phase in ("train", "recover"):
        env = evaluate.make_env(pol, phase)
        for dropout in (pol.sac.actor_dropout, 0.0):
            sac = make_sac(env.observation_size, env.action_size, pol.sac.config, dropout)
            stats = evaluate.summarize(evaluate.rollout(
                env, sac, pol.policy_params, pol.normalizer, jax.random.PRNGKey(0),
                num_steps=pol.episode_length, num_episodes=a.episodes))
            row = {"phase": phase, "dropout": dropout, **evaluate.mean_over_episodes(stats),
                   "full_length": sum(s["length"] == pol.episode_length for s in stats),
                   "episodes": len(stats)}
            rows.append(row)
            print(f"{phase:7s} dropout {dropout:.2f}: return {row['return']:.1f} +- "
                  f"{row['return_std']:.1f}, returned {row['num_returned']}/{len(stats)}, steps "
                  f"to return {row['steps_to_return']}, full-length episodes "
                  f"{row['full_length']}", flush=True)
    if a.out:
        checkpoint.write_json(a.out, {"pretrained": a.pretrained, "rows": rows})


if __name__ == "__main__":
    main()
