"""How a dropout-trained pi_pre (SeRO's training phase) walks with its dropout on and off.

    python experiments/archive/probe_dropout_pi_pre.py srlar_jax/assets/pretrained/ant-sero --out sero-pi-pre.json

SeRO acts with its actor's dropout on, and its training run's evaluation does too. The other
methods load a pi_pre with the dropout off (`sac.actor_dropout` = 0): the same weights as a
plain actor. This rolls out both in the normal env (phase "train": an episode ends when the
agent leaves the training distribution), deterministic actions, `--episodes` episodes of 1000
steps each from the same resets, and reports each one's mean return, its spread, the mean
episode length and the share of episodes that last the full 1000 steps.

It also reports SeRO's uncertainty u(s) (`srlar_jax.sero`, with the m_j saved in
pretrained.json) on two kinds of states: the normal-env states of the dropout-off rollout,
and recovery-env states (spawned flipped) under uniform random actions, `--episodes` envs
for `--u-steps` steps each. SeRO's aux reward is -u(s') out of distribution, and its
consolidation weight is 1 - u, so u should be high where the agent is OOD. And, per hidden
unit, the largest variance over each kind of state divided by m_j (1: such a state set m_j).
CPU, ~4 min for 16 episodes. Prints the figures; `--out` writes them as JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from srlar_jax import envs, evaluate as ev, sero as sero_lib
from srlar_jax.config import SeroConfig
from srlar_jax.sac import make_sac


def _stats(x) -> dict:
    x = np.asarray(x).ravel()
    return {"mean": float(x.mean()), "median": float(np.median(x)),
            "p90": float(np.quantile(x, 0.9)), "max": float(x.max()), "n": int(x.size)}


def uncertainty_by_state_kind(pol, variance_max, episodes: int, u_steps: int, seed: int) -> dict:
    """u(s) on pi_pre's normal-env states (dropout off, deterministic) and on flipped states
    under uniform random actions."""
    vm = jnp.asarray(variance_max, jnp.float32)
    normal, flipped = envs.make(pol.env_name, "train", model="brax"), envs.make(pol.env_name, "recover", model="brax")
    plain = make_sac(normal.observation_size, normal.action_size,
                     dataclasses.replace(pol.sac.config, actor_dropout=0.0))

    @jax.jit
    def states(key):
        k1, k2, k3 = jax.random.split(key, 3)

        def walk(s, _):
            a = plain.policy(pol.policy_params, pol.normalizer, s.obs, None, deterministic=True)
            return jax.vmap(normal.step)(s, a), (s.obs, s.metrics["ood"])

        def tumble(s, k):
            a = jax.random.uniform(k, (episodes, flipped.action_size), minval=-1.0, maxval=1.0)
            return jax.vmap(flipped.step)(s, a), (s.obs, s.metrics["ood"])

        _, (obs_n, ood_n) = jax.lax.scan(walk, jax.vmap(normal.reset)(
            jax.random.split(k1, episodes)), None, length=u_steps)
        _, (obs_f, ood_f) = jax.lax.scan(tumble, jax.vmap(flipped.reset)(
            jax.random.split(k2, episodes)), jax.random.split(k3, u_steps))

        def var_u(o, k):  # what sero.uncertainty computes, with the variances kept
            o = pol.sac.normalize(pol.normalizer, o.reshape(-1, o.shape[-1]))
            var = sero_lib.feature_variance(pol.sac.actor, pol.policy_params, o, k,
                                            SeroConfig().num_passes)
            return var, sero_lib.uncertainty(var, vm)

        kn, kf = jax.random.split(jax.random.fold_in(key, 1))
        return var_u(obs_n, kn), ood_n.ravel(), var_u(obs_f, kf), ood_f.ravel()

    (var_n, u_n), ood_n, (var_f, u_f), ood_f = jax.device_get(states(jax.random.PRNGKey(seed)))
    # Each unit's largest variance over these states, over its m_j: 1 where a state here set
    # m_j, far below 1 where m_j came from states (and parameters) of earlier training.
    peak = lambda var: _stats(var.max(axis=0) / np.asarray(vm))
    return {"normal_env_in_distribution": _stats(u_n[ood_n == 0]),
            "recovery_env_random_actions_ood": _stats(u_f[ood_f > 0]),
            "recovery_env_random_actions_in_distribution":
                _stats(u_f[ood_f == 0]) if (ood_f == 0).any() else None,
            "per_unit_peak_variance_over_m_j": {"normal_env": peak(var_n[ood_n == 0]),
                                                "recovery_env_ood": peak(var_f[ood_f > 0])}}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("pretrained", help="a pretrained directory (params/ + pretrained.json)")
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--seed", type=int, default=1, help="PRNG seed of the resets and masks")
    p.add_argument("--u-steps", type=int, default=200,
                   help="steps per env of the u(s) rollouts")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    pol = ev.load_pretrained_policy(a.pretrained)
    env = ev.make_env(pol, "train", num_steps=envs.EPISODE_LENGTH)
    out = {"pretrained": a.pretrained, "episodes": a.episodes, "seed": a.seed,
           "device": jax.devices()[0].device_kind}
    for name, rate in (("dropout_on", pol.sac.config.actor_dropout), ("dropout_off", 0.0)):
        sac = make_sac(env.observation_size, env.action_size,
                       dataclasses.replace(pol.sac.config, actor_dropout=rate))
        traj = ev.rollout(env, sac, pol.policy_params, pol.normalizer, jax.random.PRNGKey(a.seed),
                          num_steps=envs.EPISODE_LENGTH, num_episodes=a.episodes)
        eps = ev.summarize(traj)
        ret = np.array([e["return"] for e in eps])
        length = np.array([e["length"] for e in eps])
        out[name] = {"dropout": rate, "return_mean": float(ret.mean()),
                     "return_std": float(ret.std()), "length_mean": float(length.mean()),
                     "full_length_share": float((length == envs.EPISODE_LENGTH).mean())}
        print(name, out[name], flush=True)
    meta = json.loads((pathlib.Path(a.pretrained) / "pretrained.json").read_text())
    if meta.get("sero_variance_max") is not None:
        out["uncertainty"] = uncertainty_by_state_kind(
            pol, meta["sero_variance_max"], a.episodes, a.u_steps, a.seed)
        print("u(s)", json.dumps(out["uncertainty"], indent=1), flush=True)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
