"""How SeRO's variance map m_j grows over a small Ant training phase (CPU, ~3 min).

    python experiments/archive/probe_sero_variance_map.py [--envs 16] [--steps 24000] [--chunks 6]

A SeRO training phase (`--phase train --retrain.method sero`: dropout actor, 256-unit
hidden layers as in the full preset, a small critic) of `--steps` env steps in `--envs` envs,
one seed. Prints m_j (median and max over the 256 units) after the prefill and after each
chunk, with the share of units whose m_j has not changed since the prefill, and writes
nothing. Up to session 10 m_j was recorded in the prefill too. With that rule, on this
probe's defaults, every unit's m_j was set there and never raised in 6 chunks (median 151,
max 2.8e3). m_j now starts at the first training iteration (`train.make_trainer`, `store`):
median 0.47 after chunk 1, 0.54 after chunk 5, max 4.3, same eval returns (CPU, session 10).
"""

import argparse

import jax
import numpy as np

from srlar_jax import config as config_lib, train
from srlar_jax.config import RetrainConfig
from srlar_jax.sac import SACConfig


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", type=int, default=16)
    p.add_argument("--steps", type=int, default=24_000)
    p.add_argument("--chunks", type=int, default=6)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    cfg = config_lib.preset("ant", "demo", phase="train", retrain=RetrainConfig(method="sero"),
                            num_envs=a.envs, total_env_steps=a.steps, min_replay_size=1024,
                            num_evals=a.chunks,
                            sac=SACConfig(policy_hidden=(256, 256), critic_hidden=(64, 64)), protocol="fast")
    trainer = train.make_trainer(cfg)
    init, chunk = jax.jit(trainer.init), jax.jit(trainer.run_chunk)
    rs = init(jax.random.PRNGKey(a.seed))
    vm0 = np.asarray(rs.sero.variance_max)
    print(f"after the prefill ({cfg.min_replay_size} random-action steps): m_j median "
          f"{np.median(vm0):.3g}, max {vm0.max():.3g}", flush=True)
    for c in range(cfg.num_chunks):
        rs, m = chunk(rs)
        vm = np.asarray(rs.sero.variance_max)
        print(f"chunk {c + 1}: env steps {int(rs.env_steps)}, m_j median {np.median(vm):.3g}, "
              f"max {vm.max():.3g}; units unchanged since the prefill {np.mean(vm == vm0):.2f}; "
              f"eval return {float(m['eval/return']):.0f}", flush=True)


if __name__ == "__main__":
    main()
