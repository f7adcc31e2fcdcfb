"""Writes the anchor set beside each shipped pretrained policy (srlar_jax/assets/pretrained/<env>/
anchors): pi_pre rolled out in the normal env with the full preset's retrain.anchor_envs x
retrain.anchor_steps, returns bootstrapped with its own target critic. New training-phase runs
write theirs themselves; this is for the policies shipped before they did.

    python experiments/write_shipped_anchor_sets.py [--envs ant hopper ...] [--overwrite]
    python experiments/write_shipped_anchor_sets.py --envs ant --sero   # beside <env>-sero

`--sero` writes it beside SeRO's shipped dropout actor (`<env>-sero`), rolled out with the
dropout off, as the methods that use an anchor set (srlar, aux_only) load that policy with
`--retrain.pretrained srlar_jax/assets/pretrained/<env>-sero`. SeRO itself uses none.
"""

import argparse
import shutil

import jax

from srlar_jax import checkpoint, config as config_lib, envs, pretrained


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=list(envs.TASKS))
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--sero", action="store_true", help="beside <env>-sero, SeRO's dropout actor")
    a = p.parse_args()
    for name in a.envs:
        cfg = config_lib.preset(name, "full", phase="recover", protocol="fast")
        env = envs.make(name, "train", cfg.episode_length, model="brax")
        path = checkpoint.shipped_dir(name, "sero" if a.sero else "srlar", model="brax")
        target = path / checkpoint.ANCHORS
        if target.exists():
            if not a.overwrite:
                print(f"{name}: {target} exists; --overwrite replaces it")
                continue
            shutil.rmtree(target)
        nets, _ = checkpoint.load_pretrained_dir(path, name, env.observation_size,
                                                 env.action_size, cfg.sac)
        n = pretrained.write_anchor_set(path, cfg, nets, jax.random.PRNGKey(0))
        rtg = checkpoint.load_anchor_set(path, env.observation_size, env.action_size).return_to_go
        print(f"{name}: {n} pairs, return-to-go in [{float(rtg.min()):.1f}, {float(rtg.max()):.1f}]"
              f", mean {float(rtg.mean()):.1f}; wrote {target}")


if __name__ == "__main__":
    main()
