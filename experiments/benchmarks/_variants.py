"""The benchmark variants of bench_compile.py and profile_step.py: a name for each
(phase, retraining method) pair, and the trainer a run of it would build.

A "recover" variant starts from the pi_pre that `retrain.pretrained` names (the shipped one
for the task by default) and its anchor set, loaded as the CLI loads them.
"""

from __future__ import annotations

import dataclasses

from srlar_jax import config as config_lib, pretrained, train

VARIANTS = {"train_sac": ("train", "sac"), "sac": ("recover", "sac"),
            "kl_only": ("recover", "kl_only"), "srlar": ("recover", "srlar"),
            "aux_only": ("recover", "aux_only"), "sero": ("recover", "sero"),
            "srlar_enc_once": ("recover", "srlar"), "srlar_shuffle": ("recover", "srlar")}
# Retraining fields a variant changes beyond its method, from its config: srlar_enc_once steps
# the encoder once an iteration (retrain.encoder_update_every = grad_updates_per_iteration);
# srlar_shuffle pairs Eq. 1's rows by a shuffle (retrain.pairs), as srlar did before rotation pairs.
RETRAIN_CHANGES = {"srlar_enc_once": lambda c: {"encoder_update_every": c.grad_updates_per_iteration},
                   "srlar_shuffle": lambda c: {"pairs": "shuffle"}}


def variant_config(name: str, env: str, size: str, **changes) -> config_lib.Config:
    """The preset of `env` at `size` for variant `name`'s phase, with its retraining method
    and the top-level config fields in `changes`."""
    phase, method = VARIANTS[name]
    base = config_lib.preset(env, size, phase, protocol="fast")
    cfg = dataclasses.replace(base, retrain=dataclasses.replace(base.retrain, method=method),
                              **changes)
    if name in RETRAIN_CHANGES:
        cfg = dataclasses.replace(cfg, retrain=dataclasses.replace(
            cfg.retrain, **RETRAIN_CHANGES[name](cfg)))
    return cfg


def variant_trainer(cfg: config_lib.Config) -> train.Trainer:
    """The trainer of `cfg`, with pi_pre and its anchor set loaded for the "recover" phase."""
    initial = (pretrained.load(cfg.retrain.pretrained, cfg)[0]
               if cfg.phase == "recover" else None)
    return train.make_trainer(cfg, initial)
