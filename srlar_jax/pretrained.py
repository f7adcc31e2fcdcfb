"""pi_pre on disk: find, load and export a pretrained policy and its anchor set.

A pretrained directory holds `params/` (one seed's networks and normaliser, no optimiser
state), `pretrained.json` (env, model, method, returns, the command that made it) and, beside a
SAC pi_pre, the anchor set of its normal-env rollout. `srlar_jax/assets/pretrained/` ships one
per task and model; a run writes its best seed's to `run_dir/pretrained`.
"""

from __future__ import annotations

import pathlib
from typing import NamedTuple

import jax

from srlar_jax import checkpoint, methods
from srlar_jax.config import Config


class Pretrained(NamedTuple):
    """What `load` returns: the networks tree that `train.make_trainer` takes as
    `initial_networks`, and the directory's pretrained.json."""

    networks: dict
    meta: dict


def check(source: str, cfg: Config) -> None:
    """Refuses a pi_pre or warm-start directory that is not there, before anything is loaded."""
    resolve(source, cfg)


def resolve(source: str, cfg: Config, announce: bool = False) -> pathlib.Path:
    """The pretrained directory `source` names ("shipped": the one shipped for the run's env,
    model and method); raises a one-line error where there is none. Until SAC's pi_pre is
    shipped for a model, SeRO's dropout actor (dropout off) stands in for it (`announce`
    says so)."""
    flag = "--retrain.pretrained" if cfg.phase == "recover" else "--init-from"
    if source != "shipped":
        path = pathlib.Path(source)
        if not path.is_dir():
            raise checkpoint.CheckpointError(f"{flag} {source}: no such directory; pass a run's "
                                             "pretrained/ directory or 'shipped'")
        if not (path / "pretrained.json").exists():
            raise checkpoint.CheckpointError(f"{flag} {source}: not a pretrained directory (no "
                                             "pretrained.json); pass a run's pretrained/ "
                                             "directory or 'shipped'")
        return path
    sero = methods.is_sero(cfg.retrain.method)
    path = checkpoint.shipped_dir(cfg.env, cfg.retrain.method, cfg.model)
    dropout_actor = checkpoint.shipped_dir(cfg.env, "sero", cfg.model)
    if not path.exists() and not sero and dropout_actor.exists():
        if announce:
            print(f"  no SAC pi_pre shipped for {cfg.env} on model {cfg.model} yet: using SeRO's "
                  f"dropout actor {dropout_actor}, dropout off", flush=True)
        return dropout_actor
    if not path.exists():
        actor = "SeRO's dropout actor" if sero else "SAC's actor"
        raise checkpoint.CheckpointError(
            f"no pretrained policy ({actor}) is shipped for {cfg.env!r} on model {cfg.model!r} "
            f"yet (expected {path}); shipped: {', '.join(checkpoint.shipped())}. Train one "
            f"with `python -m srlar_jax.train --env {cfg.env} --phase train --model {cfg.model}"
            + (" --retrain.method sero" if sero else "") + "` and pass its run_dir/pretrained "
            "as --retrain.pretrained, or choose another --model or --retrain.method")
    return path


def export(path: pathlib.Path, sac_state, seed_index: int, meta: dict) -> None:
    """Writes one seed's networks and normaliser (no optimiser state) as a small checkpoint,
    with `meta` (env, returns, the command that made it) in pretrained.json beside it."""
    one = jax.tree.map(lambda x: x[seed_index], checkpoint.pretrained_networks(sac_state))
    path.mkdir(parents=True, exist_ok=True)
    checkpoint.save_pytree(path / "params", one)
    checkpoint.write_json(path / "pretrained.json", meta)


def write_anchor_set(path: pathlib.Path, cfg: Config, networks: dict, key) -> int:
    """Rolls pi_pre (`networks`: one seed's pretrained tree) out in the normal env and saves its
    anchor set (retrain.anchor_envs x retrain.anchor_steps pairs with returns) into the
    pretrained directory `path`; returns the number of pairs."""
    from srlar_jax import retrain, sac as sac_lib  # here: the CLI's --help stays fast

    env = cfg.make_env("train")
    sac = sac_lib.make_sac(env.observation_size, env.action_size, cfg.sac)
    state = sac.init(jax.random.PRNGKey(0)).replace(**networks)
    anchors = jax.jit(retrain.make_anchor_collector(cfg, env, sac))(state, key)
    checkpoint.save_anchor_set(path, anchors)
    return int(anchors.obs.shape[0])


def load(source: str, cfg: Config) -> Pretrained:
    """pi_pre (or a warm start) for a run of `cfg` from `source` (`resolve`), with SeRO's
    variance map for method sero and, in retraining with the auxiliary reward, the anchor set
    saved beside it; says on stdout what it loaded."""
    path = resolve(source, cfg, announce=True)
    env = cfg.make_env()
    obs_size = env.observation_size
    sero = methods.is_sero(cfg.retrain.method)
    tree, meta = checkpoint.load_pretrained_dir(path, cfg.env, obs_size, env.action_size, cfg.sac)
    trained_on = checkpoint.pretrained_model(meta)
    if trained_on != cfg.model:
        raise checkpoint.CheckpointError(
            f"{path} holds a policy trained on model {trained_on!r}, this run is on model "
            f"{cfg.model!r}: pass --model {trained_on} or a policy trained on {cfg.model!r}")
    if sero:
        tree["sero_variance_max"] = checkpoint.sero_variance_max(meta, path, cfg.sac)
    if cfg.phase == "recover" and cfg.retrain.uses_aux_reward:
        anchors = checkpoint.load_anchor_set(path, obs_size, env.action_size)
        if anchors is None:
            print(f"  no anchor set saved beside pi_pre in {path}: rolling one out at init "
                  f"({cfg.retrain.anchor_envs} envs x {cfg.retrain.anchor_steps} steps)", flush=True)
        else:
            tree["anchor_set"] = anchors
            print(f"  anchor set: {anchors.obs.shape[0]} pairs, loaded from beside pi_pre", flush=True)
    what = "pi_pre" if cfg.phase == "recover" else "warm start"
    print(f"  {what} from {path} (normal-env eval return {meta.get('eval/return', float('nan')):.1f} "
          f"after {meta.get('env_steps', 0)} env steps)", flush=True)
    return Pretrained(tree, meta)
