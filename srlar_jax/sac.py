"""Soft actor-critic as pure functions.

Twin critics with target networks, a tanh-Gaussian actor, automatic temperature and running
observation normalisation (Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and
Applications"). Everything a step needs is in one `SACState`; the step is

    state, metrics = update(state, batch, key)

and is usable from any JAX code: build it with `make_sac(obs_size, action_size, config)`.
`batch` is a `replay.Transition` with a leading batch axis.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, Literal, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from srlar_jax import networks
from srlar_jax.replay import Transition


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Hyperparameters of SAC (one place for each)."""

    learning_rate: float = 3e-4
    """Adam learning rate of the actor and the critic."""
    alpha_learning_rate: float = 3e-4
    """Adam learning rate of log(alpha), the entropy temperature."""
    discount: float = 0.99
    """gamma of the TD target."""
    tau: float = 0.005
    """Polyak step of the target critic per update."""
    reward_scaling: float = 1.0
    """Rewards are multiplied by this in the TD target."""
    init_alpha: float = 1.0
    """Initial entropy temperature."""
    autotune_alpha: bool = True
    """Learn alpha towards the target entropy; if False, alpha stays at init_alpha."""
    target_entropy_scale: float = 1.0
    """Target entropy = -target_entropy_scale * action_size."""
    policy_hidden: tuple[int, ...] = (256, 256)
    """Hidden layer widths of the actor MLP."""
    critic_hidden: tuple[int, ...] = (256, 256)
    """Hidden layer widths of each critic MLP."""
    log_std_min: float = -20.0
    """Lower clip of the actor's log standard deviation."""
    log_std_max: float = 2.0
    """Upper clip of the actor's log standard deviation."""
    normalize_observations: bool = True
    """Normalise observations by running mean / std before every network."""
    kl_beta: float = 0.0
    """beta of SRL-AR's Eq. 3: weight of KL(pi(.|s) || pi_pre(.|s)) in the actor loss, pi_pre
    being the frozen reference policy in the state; 0 switches the term off."""
    kl_where: Literal["in_distribution", "everywhere", "anchor_set"] = "in_distribution"
    """Which states the KL term averages over: the batch's with `obs_ood == 0` (the state the
    policy acts in is in distribution), all of the batch's, or "anchor_set": the states passed
    to `update` as `kl_states` (the trainer passes pi_pre's own normal-env states, a fresh draw
    from its anchor set each update), none of the batch's."""
    kl_start_update: int = 0
    """The KL term enters the actor loss from this gradient update on (`num_updates >=
    kl_start_update`); before, its weight is 0 (the KL is still computed and logged). 0: from
    the first update. Set by the trainer from retrain.kl_start_update."""
    actor_dropout: float = 0.0
    """Dropout after each hidden layer of the actor, active when acting and updating (SeRO's
    actor; the trainer sets it from retrain.sero for method sero, 0 otherwise)."""
    consolidation_coef: float = 0.0
    """c_consol of SeRO's uncertainty-aware policy consolidation, (1 - u(s)) * (-c_consol *
    log pi(a_orig | s)) in the actor loss, a_orig ~ the frozen reference policy; 0 switches it
    off (set by the trainer for method sero)."""
    kl_log_std_floor: float = -5.0
    """The KL of Eq. 3 is computed with both log-stds floored here. Out of distribution a
    pretrained policy can be near-deterministic (measured on the shipped Ant, flipped:
    log-std ~ -19 per dimension, KL ~ 1e12 unfloored), which would swamp the actor loss."""


@struct.dataclass
class SACState:
    policy_params: dict
    q_params: dict
    target_q_params: dict
    log_alpha: jax.Array
    policy_opt_state: optax.OptState
    q_opt_state: optax.OptState
    alpha_opt_state: optax.OptState
    normalizer: networks.RunningStats
    num_updates: jax.Array
    # The frozen pretrained policy pi_pre of Eq. 3 and the normaliser it was trained with. At
    # init they are copies of the fresh policy (the KL term is then 0); retraining sets them.
    reference_policy_params: dict
    reference_normalizer: networks.RunningStats


class SAC(NamedTuple):
    """The pure functions of SAC for one (obs_size, action_size, config)."""

    init: Callable[[jax.Array], SACState]
    update: Callable[[SACState, Transition, jax.Array], tuple[SACState, dict]]
    policy: Callable  # (policy_params, normalizer, obs, key, deterministic) -> action
    normalize: Callable  # (normalizer, obs) -> what the networks see
    losses: "Losses"
    actor: networks.Actor
    critic: networks.TwinCritic
    config: SACConfig


class Losses(NamedTuple):
    critic: Callable
    actor: Callable
    alpha: Callable
    dist: Callable  # (policy_params, obs, dropout_key=None) -> (mean, log_std)


def _dropout_split(config: SACConfig, key):
    """(sampling key, dropout key): the second is None without actor dropout, so plain SAC's
    random streams do not depend on the dropout option."""
    return tuple(jax.random.split(key)) if config.actor_dropout > 0 else (key, None)


def make_losses(actor: networks.Actor, critic: networks.TwinCritic, config: SACConfig,
                target_entropy: float) -> Losses:
    """The three SAC losses as pure functions of (params, ..., batch, key)."""

    def dist(policy_params, obs, key=None):
        """(mean, log_std) of pi(.|obs); a dropout actor draws its masks from `key`."""
        if config.actor_dropout > 0 and key is not None:
            return actor.apply(policy_params, obs, deterministic=False, rngs={"dropout": key})
        return actor.apply(policy_params, obs)

    split = functools.partial(_dropout_split, config)

    def critic_loss(q_params, target_q_params, policy_params, alpha, batch: Transition,
                    obs, next_obs, key):
        """Soft TD error: Q(s,a) vs r*c + gamma (1 - term) (min Q'(s',a') - alpha log pi(a'|s'))."""
        key, k_drop = split(key)
        mean, log_std = dist(policy_params, next_obs, k_drop)
        next_action, next_logp = networks.sample_tanh_gaussian(key, mean, log_std)
        next_q = jnp.min(critic.apply(target_q_params, next_obs, next_action), axis=-1)
        next_v = next_q - alpha * next_logp
        target = batch.reward * config.reward_scaling + (
            config.discount * (1.0 - batch.termination) * next_v)
        target = jax.lax.stop_gradient(target)
        q = critic.apply(q_params, obs, batch.action)
        err = q - target[..., None]
        return 0.5 * jnp.mean(jnp.sum(err**2, axis=-1)), {"q_mean": jnp.mean(q)}

    def actor_loss(policy_params, q_params, alpha, obs, key, reference=None,
                   consolidation=None, kl_scale=1.0):
        """E[alpha log pi(a|s) - min Q(s, a)], a ~ pi(.|s) reparameterised, plus
        kl_scale * beta * KL(pi(.|s) || pi_pre(.|s)) (Eq. 3) when `reference` = (mean, log_std,
        weight[, kl_obs]): pi_pre's distribution per state and the state's weight in the KL's
        mean, over `obs` or, given, over the (normalised) states `kl_obs` (`kl_scale` switches
        the term off by update count; the KL is logged either way); plus SeRO's
        E[(1 - u(s)) * -c_consol * log pi(a_orig|s)] when `consolidation` = (pre-tanh a_orig,
        1 - u(s))."""
        key, k_drop = split(key)
        mean, log_std = dist(policy_params, obs, k_drop)
        action, logp = networks.sample_tanh_gaussian(key, mean, log_std)
        q = jnp.min(critic.apply(q_params, obs, action), axis=-1)
        loss, aux = jnp.mean(alpha * logp - q), {"entropy": -jnp.mean(logp)}
        if reference is not None:
            floor = lambda ls: jnp.maximum(ls, config.kl_log_std_floor)
            ref_mean, ref_log_std, weight = reference[:3]
            pi_mean, pi_log_std = mean, log_std
            if len(reference) == 4:  # the KL's own states (kl_where="anchor_set")
                pi_mean, pi_log_std = dist(policy_params, reference[3], None)
            kl_s = networks.gaussian_kl(pi_mean, floor(pi_log_std), ref_mean, floor(ref_log_std))
            kl = jnp.sum(weight * kl_s) / jnp.maximum(jnp.sum(weight), 1.0)
            loss, aux = loss + kl_scale * config.kl_beta * kl, {**aux, "kl_to_pretrained": kl}
        if consolidation is not None:
            u_orig, certainty = consolidation
            nll = -networks.tanh_gaussian_log_prob(u_orig, mean, log_std)
            upc = jnp.mean(certainty * config.consolidation_coef * nll)
            loss, aux = loss + upc, {**aux, "consolidation": upc}
        return loss, aux

    def alpha_loss(log_alpha, policy_params, obs, key):
        """E[-alpha (log pi(a|s) + target entropy)]: alpha rises while entropy is too low."""
        key, k_drop = split(key)
        mean, log_std = dist(policy_params, obs, k_drop)
        _, logp = networks.sample_tanh_gaussian(key, mean, log_std)
        logp = jax.lax.stop_gradient(logp)
        return -jnp.mean(jnp.exp(log_alpha) * (logp + target_entropy)), {}

    return Losses(critic_loss, actor_loss, alpha_loss, dist)


def make_sac(obs_size: int, action_size: int, config: SACConfig = SACConfig()) -> SAC:
    actor = networks.Actor(action_size, tuple(config.policy_hidden), config.log_std_min,
                           config.log_std_max, config.actor_dropout)
    critic = networks.TwinCritic(tuple(config.critic_hidden))
    target_entropy = -config.target_entropy_scale * action_size
    losses = make_losses(actor, critic, config, target_entropy)
    policy_opt = optax.adam(config.learning_rate)
    q_opt = optax.adam(config.learning_rate)
    alpha_opt = optax.adam(config.alpha_learning_rate)

    def init(key) -> SACState:
        k_pi, k_q = jax.random.split(key)
        obs = jnp.zeros((1, obs_size))
        policy_params = actor.init(k_pi, obs)
        q_params = critic.init(k_q, obs, jnp.zeros((1, action_size)))
        log_alpha = jnp.asarray(jnp.log(config.init_alpha), jnp.float32)
        normalizer = networks.RunningStats.init(obs_size)
        return SACState(policy_params, q_params, q_params, log_alpha,
                        policy_opt.init(policy_params), q_opt.init(q_params),
                        alpha_opt.init(log_alpha), normalizer, jnp.zeros((), jnp.int32),
                        policy_params, normalizer)

    def normalize(normalizer, obs):
        """The networks' input: obs normalised by `normalizer`, if the config says so."""
        return normalizer.normalize(obs) if config.normalize_observations else obs

    def update(state: SACState, batch: Transition, key, kl_states=None, kl_weight=None
               ) -> tuple[SACState, dict]:
        """One gradient step of critic, actor and temperature, then the target update.
        `kl_states` (raw observations, (M, obs_size)): the states of the KL term when
        `kl_where="anchor_set"`, required then and refused otherwise. `kl_weight` (a traced
        0 or 1, e.g. per seed): multiplies the KL term; None leaves it as the config says."""
        if config.kl_beta > 0 and (config.kl_where == "anchor_set") != (kl_states is not None):
            raise ValueError(
                "kl_where='anchor_set' takes the KL's states from update(..., kl_states=...); "
                + ("pass them" if kl_states is None else
                   f"kl_where={config.kl_where!r} uses the batch's states: pass none"))
        k_q, k_pi, k_alpha = jax.random.split(key, 3)
        obs = normalize(state.normalizer, batch.obs)
        next_obs = normalize(state.normalizer, batch.next_obs)
        alpha = jnp.exp(state.log_alpha)

        (q_loss, q_aux), q_grads = jax.value_and_grad(losses.critic, has_aux=True)(
            state.q_params, state.target_q_params, state.policy_params, alpha, batch, obs,
            next_obs, k_q)
        q_updates, q_opt_state = q_opt.update(q_grads, state.q_opt_state)
        q_params = optax.apply_updates(state.q_params, q_updates)

        # What the frozen reference policy (pi_pre, SeRO's pi_orig) sees, if a term needs it.
        if config.kl_beta > 0 or config.consolidation_coef > 0:
            ref_obs = normalize(state.reference_normalizer, batch.obs)
        reference = None
        if config.kl_beta > 0:
            # The states the policy acts in: obs_ood (batch.ood is the next state's, which
            # would count the last OOD step of every turn-over and leave out every fall).
            if config.kl_where == "anchor_set":
                kl_obs = normalize(state.normalizer, kl_states)
                reference = (*jax.lax.stop_gradient(actor.apply(
                    state.reference_policy_params,
                    normalize(state.reference_normalizer, kl_states))),
                    jnp.ones(kl_states.shape[0]), kl_obs)
            else:
                weight = (1.0 - batch.obs_ood if config.kl_where == "in_distribution"
                          else jnp.ones_like(batch.obs_ood))
                reference = jax.lax.stop_gradient(
                    (*actor.apply(state.reference_policy_params, ref_obs), weight))
        consolidation = None
        if config.consolidation_coef > 0:
            # a_orig ~ the frozen original policy at s, its dropout active (as SeRO acts).
            k_pi, k_orig, k_orig_drop = jax.random.split(k_pi, 3)
            o_mean, o_log_std = losses.dist(state.reference_policy_params, ref_obs, k_orig_drop)
            u_orig = o_mean + jnp.exp(o_log_std) * jax.random.normal(k_orig, o_mean.shape)
            consolidation = jax.lax.stop_gradient((u_orig, 1.0 - batch.uncertainty))
        kl_scale = (state.num_updates >= config.kl_start_update).astype(jnp.float32)
        if kl_weight is not None:
            kl_scale = kl_scale * kl_weight
        (pi_loss, pi_aux), pi_grads = jax.value_and_grad(losses.actor, has_aux=True)(
            state.policy_params, q_params, alpha, obs, k_pi, reference, consolidation, kl_scale)
        pi_updates, policy_opt_state = policy_opt.update(pi_grads, state.policy_opt_state)
        policy_params = optax.apply_updates(state.policy_params, pi_updates)

        if config.autotune_alpha:
            a_loss, a_grad = jax.value_and_grad(lambda la: losses.alpha(
                la, policy_params, obs, k_alpha)[0])(state.log_alpha)
            a_updates, alpha_opt_state = alpha_opt.update(a_grad, state.alpha_opt_state)
            log_alpha = optax.apply_updates(state.log_alpha, a_updates)
        else:
            a_loss, alpha_opt_state, log_alpha = jnp.zeros(()), state.alpha_opt_state, state.log_alpha

        target_q_params = optax.incremental_update(q_params, state.target_q_params, config.tau)
        new_state = state.replace(
            policy_params=policy_params, q_params=q_params, target_q_params=target_q_params,
            log_alpha=log_alpha, policy_opt_state=policy_opt_state, q_opt_state=q_opt_state,
            alpha_opt_state=alpha_opt_state, num_updates=state.num_updates + 1)
        metrics = {"critic_loss": q_loss, "actor_loss": pi_loss, "alpha_loss": a_loss,
                   "alpha": alpha, **q_aux, **pi_aux}
        return new_state, metrics

    def policy(policy_params, normalizer, obs, key=None, deterministic=False):
        """Action for `obs`: tanh(mean) if deterministic, else a tanh-Gaussian sample. A dropout
        actor draws its masks from `key` (given a key, also when deterministic: SeRO acts and
        evaluates with dropout on)."""
        k_drop = None
        if key is not None:
            key, k_drop = _dropout_split(config, key)
        mean, log_std = losses.dist(policy_params, normalize(normalizer, obs), k_drop)
        if deterministic:
            return jnp.tanh(mean)
        return networks.sample_tanh_gaussian(key, mean, log_std)[0]

    return SAC(init, update, policy, normalize, losses, actor, critic, config)
