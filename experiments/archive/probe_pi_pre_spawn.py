"""A SeRO pi_pre's episodes from the normal reset and from the recovery spawn, its dropout on
(as SeRO acts and evaluates) and off (as it stands in for SAC's pi_pre in the other methods).

    python experiments/archive/probe_pi_pre_spawn.py --pretrained DIR --episodes 16 [--out F.json]
"""

import argparse
import json

import jax
import numpy as np

from srlar_jax import checkpoint, envs, evaluate, sac as sac_lib
from srlar_jax.config import SeroConfig


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pretrained", required=True, help="a pretrained/ directory of SeRO's actor")
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--out", help="write the figures to this JSON file")
    a = p.parse_args()
    meta = json.loads(open(f"{a.pretrained}/pretrained.json").read())
    cfg = evaluate.sac_config_from_dict(meta.get("sac"))
    rows = []
    for phase in ("train", "recover"):
        env = envs.make(meta["env"], phase, model=checkpoint.pretrained_model(meta))
        nets, _ = checkpoint.load_pretrained_dir(a.pretrained, meta["env"], env.observation_size,
                                                 env.action_size, cfg)
        for dropout in (SeroConfig().dropout, 0.0):
            sac = sac_lib.make_sac(env.observation_size, env.action_size, cfg, dropout)
            stats = evaluate.summarize(evaluate.rollout(
                env, sac, nets["policy_params"], nets["normalizer"], jax.random.PRNGKey(0),
                num_steps=1000, num_episodes=a.episodes))
            ret = np.array([s["return"] for s in stats])
            back = [s["steps_to_return"] for s in stats if s["returned"]]
            row = {"phase": phase, "dropout": dropout, "return_mean": float(ret.mean()),
                   "return_std": float(ret.std()), "returned": len(back),
                   "steps_to_return_mean": float(np.mean(back)) if back else None,
                   "full_length": sum(s["length"] == 1000 for s in stats),
                   "episodes": len(stats)}
            rows.append(row)
            print(f"{phase:7s} dropout {dropout:.2f}: return {row['return_mean']:.1f} +- "
                  f"{row['return_std']:.1f}, returned {len(back)}/{len(stats)}, steps to return "
                  f"{row['steps_to_return_mean']}, 1000-step episodes {row['full_length']}",
                  flush=True)
    if a.out:
        checkpoint.write_json(a.out, {"pretrained": a.pretrained, "rows": rows})


if __name__ == "__main__":
    main()
