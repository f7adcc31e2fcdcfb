"""How hard the KL of Eq. 3 pulls against SAC's own actor objective, on retraining data (CPU, minutes).

Run 6 (experiments/results/2026-12-13-retrain/) found that adding the KL to pi_pre over the
in-distribution states of the batch (kl_only, and srlar at beta 0.1 or 0.01) stops the Ant from
learning to turn over, while plain SAC and aux_only turn it over in more than half of their
training episodes at the same settings. This probe measures, for the final SAC state of a
retraining run (RUN_DIR/policy: its actor, critic and temperature), on states like those of the
retraining buffer:

- the KL(pi || pi_pre) over the in-distribution states (with the trainer's log-std floor),
  split into its variance part (0.5 (s^2/s_pre^2 - 1) - log(s/s_pre)) and its mean part
  (0.5 (mu - mu_pre)^2 / s_pre^2), and the log-stds of pi and pi_pre there;
- the norm of the actor-loss gradient (over the policy parameters) of SAC's own term
  E[alpha log pi - min Q] (the run's critic and alpha) and of the KL term, and their ratio
  beta |grad KL| / |grad SAC| for the betas given. Adam normalises the sum of the two per
  parameter, so where beta |grad KL| is much larger than |grad SAC| the SAC term's share of
  each step is small.

- on the OOD half of the batch, where the KL does not act: the same mean action difference
  and both log-stds (does the KL, through the shared network, hold pi near pi_pre there too?);

- SAC's entropy cost: log pi(a|s) of one sampled action per state on both halves, and
  alpha (log pi on the KL's states - log pi on the OOD ones), the reward a step by which the
  soft value favours the OOD states (the KL holds pi as narrow as pi_pre in distribution);

- the part of the mean term from dimensions where both mean actions sit at the same end of
  tanh's range (|tanh(mu)| > 0.95 for both, same sign), and the mean |tanh(mu) - tanh(mu_pre)|:
  how much of the KL is pre-tanh distance that changes the actions little.

Each measurement uses a batch of half in-distribution states (the KL's states) and half OOD
states. The OOD states, and the first kind of in-distribution states ("after_a_return"), come
from recovery Ants under uniform random actions held `--hold` steps (the retraining prefill's
exploration) for `--steps` steps: the in-distribution ones are those the Ant reached after
turning over. The second kind ("normal_env") are the shipped anchor set's states: pi_pre's own
rollouts in the normal env, the task the KL is there to keep. The third ("turn_over_step") are
OOD states whose next state is back in distribution: the last step of a turn-over. The
trainer's KL counted these until session 6, because it weighted states by the buffer's `ood`
flag, which is the next state's; it now uses `Transition.obs_ood`.

    python experiments/archive/probe_kl_balance.py RUN_DIR [RUN_DIR ...] [--envs 128] [--out F.json]
    python experiments/archive/probe_kl_balance.py RUN_DIR/policies/chunk_00001 ...   # a snapshot
                                                            # of a run with --policy-every
"""

import argparse
import dataclasses
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from _rollouts import held_random_start
from srlar_jax import checkpoint, envs, evaluate, networks, sac as sac_lib

SATURATED = 0.95  # |tanh(mean)| above this: the mean action is at the end of its range


def collect_states(env, num_envs: int, num_steps: int, hold: int, key):
    """(obs, ood of obs, ood of the next state) of every step of `num_envs` recovery episodes
    under held random actions."""
    @jax.jit
    def run():
        state, actions = held_random_start(env, key, num_envs, num_steps, hold)

        def step(state, t):
            nxt = jax.vmap(env.step)(state, actions[t // hold])
            return nxt, (state.obs, state.metrics["ood"], nxt.metrics["ood"])

        _, (obs, ood, next_ood) = jax.lax.scan(step, state, jnp.arange(num_steps))
        return obs.reshape(-1, obs.shape[-1]), ood.reshape(-1), next_ood.reshape(-1)

    return jax.device_get(run())


def policy_dirs(path: pathlib.Path) -> tuple[pathlib.Path, pathlib.Path]:
    """(run directory, SAC-state directory) for a run directory (its final RUN_DIR/policy) or
    for one of its snapshots, RUN_DIR/policies/chunk_NNNNN (`--policy-every`)."""
    if path.parent.name == "policies":
        return path.parent.parent, path
    return path, path / "policy"


def load_run_state(path: pathlib.Path, seed: int = 0):
    """The SAC and seed `seed`'s whole SACState of a run's final checkpoint (RUN_DIR/policy) or
    of a snapshot (RUN_DIR/policies/chunk_NNNNN)."""
    run_dir, policy_dir = policy_dirs(path)
    cfg = json.loads((run_dir / "config.json").read_text())["config"]
    sac_config = evaluate.sac_config_from_dict(cfg.get("sac"))
    env = envs.make(cfg["env"], "train", model="brax")
    sac = sac_lib.make_sac(env.observation_size, env.action_size, sac_config)
    n = checkpoint.saved_shapes(policy_dir)["num_updates"][0]
    one = jax.eval_shape(sac.init, jax.random.PRNGKey(0))
    target = jax.tree.map(lambda x: jax.ShapeDtypeStruct((n,) + x.shape, x.dtype), one)
    state = checkpoint.restore_pytree(policy_dir, target)
    return cfg, sac, jax.tree.map(lambda x: jnp.asarray(x[seed]), state)


def balance(sac, state, pre, obs, ood, key):
    """KL parts, log-stds and gradient norms for one run's state on a batch (obs, ood)."""
    # The same losses with kl_beta = 1: the KL term's gradient is the difference of the two.
    losses = sac_lib.make_losses(sac.actor, sac.critic,
                                 dataclasses.replace(sac.config, kl_beta=1.0),
                                 -sac.config.target_entropy_scale * sac.actor.action_size)
    x = sac.normalize(state.normalizer, obs)
    ref_mean, ref_log_std = sac.actor.apply(pre["policy_params"],
                                            sac.normalize(pre["normalizer"], obs))
    weight = 1.0 - ood
    alpha = jnp.exp(state.log_alpha)

    def sac_term(p):
        return losses.actor(p, state.q_params, alpha, x, key)[0]

    def kl_term(p):
        with_kl = losses.actor(p, state.q_params, alpha, x, key,
                               (ref_mean, ref_log_std, weight))[0]
        return with_kl - sac_term(p)

    g_sac = jax.grad(sac_term)(state.policy_params)
    g_kl = jax.grad(kl_term)(state.policy_params)
    norm = lambda g: jnp.sqrt(sum(jnp.sum(v**2) for v in jax.tree.leaves(g)))  # noqa: E731
    mean, log_std = sac.actor.apply(state.policy_params, x)
    floor = lambda ls: jnp.maximum(ls, sac.config.kl_log_std_floor)  # noqa: E731
    ls_p, ls_q = floor(log_std), floor(ref_log_std)
    var_part = jnp.sum(0.5 * (jnp.exp(2 * (ls_p - ls_q)) - 1) - (ls_p - ls_q), -1)
    mean_part = jnp.sum(0.5 * ((mean - ref_mean) * jnp.exp(-ls_q)) ** 2, -1)
    total = networks.gaussian_kl(mean, ls_p, ref_mean, ls_q)
    # Dimensions where both policies' mean actions sit at the same end of tanh's range: their
    # pre-tanh means may differ by a lot while the actions they give hardly differ.
    a, a_pre = jnp.tanh(mean), jnp.tanh(ref_mean)
    saturated = (jnp.abs(a) > SATURATED) & (jnp.abs(a_pre) > SATURATED) & (a * a_pre > 0)
    mean_part_saturated = jnp.sum(
        jnp.where(saturated, 0.5 * ((mean - ref_mean) * jnp.exp(-ls_q)) ** 2, 0.0), -1)
    # SAC's soft value pays -alpha log pi(a|s) a step: where pi is narrow (log pi high) a state
    # is worth less. One sampled action per state.
    _, logp = networks.sample_tanh_gaussian(jax.random.fold_in(key, 1), mean, log_std)
    w = weight / jnp.maximum(weight.sum(), 1.0)
    in_mean = lambda v: jnp.sum(w * v)  # noqa: E731
    # The OOD half of the batch, where the KL does not act: does pi stay near pi_pre there too?
    w_ood = (1.0 - weight) / jnp.maximum((1.0 - weight).sum(), 1.0)
    ood_mean = lambda v: jnp.sum(w_ood * v)  # noqa: E731
    return dict(
        kl=in_mean(total), kl_variance_part=in_mean(var_part), kl_mean_part=in_mean(mean_part),
        kl_mean_part_saturated_dims=in_mean(mean_part_saturated),
        saturated_dims_share=in_mean(jnp.mean(saturated, -1)),
        mean_action_difference=in_mean(jnp.mean(jnp.abs(a - a_pre), -1)),
        abs_pre_tanh_mean_pi_pre=in_mean(jnp.mean(jnp.abs(ref_mean), -1)),
        log_std_pi=in_mean(log_std.mean(-1)), log_std_pi_pre=in_mean(ref_log_std.mean(-1)),
        pi_pre_share_below_floor=in_mean(jnp.mean(ref_log_std < sac.config.kl_log_std_floor, -1)),
        ood_mean_action_difference=ood_mean(jnp.mean(jnp.abs(a - a_pre), -1)),
        ood_log_std_pi=ood_mean(log_std.mean(-1)), ood_log_std_pi_pre=ood_mean(ref_log_std.mean(-1)),
        log_prob_pi=in_mean(logp), ood_log_prob_pi=ood_mean(logp),
        entropy_cost_gap=alpha * (in_mean(logp) - ood_mean(logp)),
        grad_norm_sac=norm(g_sac), grad_norm_kl=norm(g_kl),
        alpha=alpha, kl_value_check=kl_term(state.policy_params))


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=pathlib.Path,
                   help="retraining run directories (their final policy) or snapshots of one, "
                        "RUN_DIR/policies/chunk_NNNNN")
    p.add_argument("--envs", type=int, default=128)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--hold", type=int, default=5)
    p.add_argument("--batch", type=int, default=4096,
                   help="states per measurement, drawn half in distribution, half OOD")
    p.add_argument("--betas", type=float, nargs="+", default=[0.1, 0.01])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    a = p.parse_args()

    env = envs.make("ant", "recover", model="brax")
    obs, ood, next_ood = collect_states(env, a.envs, a.steps, a.hold, jax.random.PRNGKey(a.seed))
    rng = np.random.default_rng(a.seed)
    idx_in, idx_ood = np.flatnonzero(ood < 0.5), np.flatnonzero(ood > 0.5)
    idx_turn = np.flatnonzero((ood > 0.5) & (next_ood < 0.5))
    print(f"ant recover, {a.envs} envs x {a.steps} steps of random actions held {a.hold} "
          f"steps: {len(idx_in)} in-distribution states, {len(idx_ood)} OOD, of which "
          f"{len(idx_turn)} are the last step of a turn-over (the next state is back)")
    if len(idx_in) == 0:
        raise SystemExit("no in-distribution state was reached: raise --envs or --steps")
    anchors = checkpoint.load_anchor_set(checkpoint.shipped_dir("ant", model="brax"), env.observation_size,
                                         env.action_size)
    if anchors is None:
        raise SystemExit(f"no anchor set in {checkpoint.shipped_dir('ant', model='brax')}")
    half = a.batch // 2
    ood_half = obs[rng.choice(idx_ood, a.batch - half)]
    # Each batch: half in-distribution states of one kind (the KL's states), half OOD.
    groups = {
        "after_a_return": obs[rng.choice(idx_in, half)],
        "normal_env": np.asarray(anchors.obs)[rng.choice(len(anchors.obs), half)],
    }
    if len(idx_turn):
        # OOD states whose next state is in distribution: the buffer's `ood` flag is the next
        # state's, so the trainer's KL weight (1 - ood) counts these too.
        groups["turn_over_step"] = obs[rng.choice(idx_turn, half)]
    batch_ood = jnp.concatenate([jnp.zeros(half), jnp.ones(a.batch - half)])

    pre = None
    rows = []
    for run in a.runs:
        cfg, sac, state = load_run_state(run)
        if pre is None:
            pre, _ = checkpoint.load_pretrained(cfg["env"], env.observation_size,
                                                env.action_size, sac.config, model="brax")
        measure = jax.jit(lambda s, o, d, k: balance(sac, s, pre, o, d, k))
        for group, in_obs in groups.items():
            batch_obs = jnp.asarray(np.concatenate([in_obs, ood_half]))
            r = {k: float(v) for k, v in jax.device_get(
                measure(state, batch_obs, batch_ood, jax.random.PRNGKey(a.seed + 1))).items()}
            if abs(r["kl"] - r["kl_value_check"]) > 1e-3 * max(1.0, r["kl"]):
                raise SystemExit(f"the KL parts ({r['kl']}) disagree with the trainer's loss "
                                 f"({r['kl_value_check']})")
            r.update(run=str(run), method=cfg["retrain"]["method"], states=group)
            for beta in a.betas:
                r[f"beta_{beta:g}_kl_grad_over_sac_grad"] = (
                    beta * r["grad_norm_kl"] / r["grad_norm_sac"])
            rows.append(r)
    keys = ["kl", "kl_mean_part", "kl_mean_part_saturated_dims", "kl_variance_part",
            "mean_action_difference", "log_std_pi", "log_std_pi_pre",
            "ood_mean_action_difference", "ood_log_std_pi", "log_prob_pi", "ood_log_prob_pi",
            "alpha", "entropy_cost_gap", "grad_norm_sac",
            "grad_norm_kl"] + [f"beta_{b:g}_kl_grad_over_sac_grad" for b in a.betas]
    print("| run | in-distribution states | " + " | ".join(keys) + " |")
    print("|---|---|" + "---|" * len(keys))
    for r in rows:
        run_dir, policy_dir = policy_dirs(pathlib.Path(r["run"]))
        name = run_dir.name + ("" if policy_dir.name == "policy" else f" @ {policy_dir.name}")
        print(f"| {name} | {r['states']} | "
              + " | ".join(f"{r[k]:.3g}" for k in keys) + " |")
    if a.out:
        checkpoint.write_json(a.out, dict(args={k: str(v) for k, v in vars(a).items()},
                                          in_distribution_states=int(len(idx_in)),
                                          ood_states=int(len(idx_ood)),
                                          turn_over_steps=int(len(idx_turn)), rows=rows))


if __name__ == "__main__":
    main()
