"""Soft actor-critic as pure functions.

Twin critics with target networks, a tanh-Gaussian actor, automatic temperature and running
observation normalisation (Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and
Applications"). Everything a step needs is in one `SACState`; the step is

    state, metrics = update(state, batch, key)

and is usable from any JAX code: build it with `make_sac(obs_size, action_size, config)`.
`batch` is a `replay.Transition` with a leading batch axis. The one hook is `actor_term`: an
extra term of the actor loss (Eq. 3's KL in `retrain.kl_term`, SeRO's consolidation in
`sero.consolidation_term`).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, NamedTuple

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
    # The frozen pretrained policy (pi_pre of Eq. 3, SeRO's pi_orig) and the normaliser it was
    # trained with, for an actor term. At init they are copies of the fresh policy; retraining
    # sets them.
    reference_policy_params: dict
    reference_normalizer: networks.RunningStats


class SAC(NamedTuple):
    """The pure functions of SAC for one (obs_size, action_size, config, actor_dropout)."""

    init: Callable[[jax.Array], SACState]
    update: Callable[[SACState, Transition, jax.Array], tuple[SACState, dict]]
    policy: Callable  # (policy_params, normalizer, obs, key, deterministic) -> action
    normalize: Callable  # (normalizer, obs) -> what the networks see
    losses: "Losses"
    actor: networks.Actor
    critic: networks.TwinCritic
    config: SACConfig
    actor_dropout: float = 0.0


# An extra term of the actor loss, SAC's one hook: `actor_term(state, batch, key)` runs after the
# critic's step, outside the gradient, and returns (key, term), having drawn what it needs from
# the actor's `key`; `term(policy_params, mean, log_std) -> (loss, metrics)` is added to the
# actor loss, (mean, log_std) being pi's at the batch's states.
ActorTerm = Callable[["SACState", Transition, jax.Array], tuple[jax.Array, Callable]]


class Losses(NamedTuple):
    critic: Callable
    actor: Callable
    alpha: Callable
    dist: Callable  # (policy_params, obs, dropout_key=None) -> (mean, log_std)


def _dropout_split(actor_dropout: float, key):
    """(sampling key, dropout key): the second is None without actor dropout, so plain SAC's
    random streams do not depend on the dropout option."""
    return tuple(jax.random.split(key)) if actor_dropout > 0 else (key, None)


def make_losses(actor: networks.Actor, critic: networks.TwinCritic, config: SACConfig,
                target_entropy: float, actor_dropout: float = 0.0) -> Losses:
    """The three SAC losses as pure functions of (params, ..., batch, key)."""

    def dist(policy_params, obs, key=None):
        """(mean, log_std) of pi(.|obs); a dropout actor draws its masks from `key`."""
        if actor_dropout > 0 and key is not None:
            return actor.apply(policy_params, obs, deterministic=False, rngs={"dropout": key})
        return actor.apply(policy_params, obs)

    split = functools.partial(_dropout_split, actor_dropout)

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

    def actor_loss(policy_params, q_params, alpha, obs, key, term=None):
        """E[alpha log pi(a|s) - min Q(s, a)], a ~ pi(.|s) reparameterised, plus the loss of
        `term(policy_params, mean, log_std)` where given (an `ActorTerm`'s)."""
        key, k_drop = split(key)
        mean, log_std = dist(policy_params, obs, k_drop)
        action, logp = networks.sample_tanh_gaussian(key, mean, log_std)
        q = jnp.min(critic.apply(q_params, obs, action), axis=-1)
        loss, aux = jnp.mean(alpha * logp - q), {"entropy": -jnp.mean(logp)}
        if term is not None:
            extra, extra_aux = term(policy_params, mean, log_std)
            loss, aux = loss + extra, {**aux, **extra_aux}
        return loss, aux

    def alpha_loss(log_alpha, policy_params, obs, key):
        """E[-alpha (log pi(a|s) + target entropy)]: alpha rises while entropy is too low."""
        key, k_drop = split(key)
        mean, log_std = dist(policy_params, obs, k_drop)
        _, logp = networks.sample_tanh_gaussian(key, mean, log_std)
        logp = jax.lax.stop_gradient(logp)
        return -jnp.mean(jnp.exp(log_alpha) * (logp + target_entropy)), {}

    return Losses(critic_loss, actor_loss, alpha_loss, dist)


def make_sac(obs_size: int, action_size: int, config: SACConfig = SACConfig(),
             actor_dropout: float = 0.0) -> SAC:
    """SAC's pure functions; `actor_dropout` puts dropout after each hidden layer of the actor,
    on when acting and updating (SeRO's actor)."""
    actor = networks.Actor(action_size, tuple(config.policy_hidden), config.log_std_min,
                           config.log_std_max, actor_dropout)
    critic = networks.TwinCritic(tuple(config.critic_hidden))
    target_entropy = -config.target_entropy_scale * action_size
    losses = make_losses(actor, critic, config, target_entropy, actor_dropout)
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

    def update(state: SACState, batch: Transition, key, actor_term: ActorTerm | None = None
               ) -> tuple[SACState, dict]:
        """One gradient step of critic, actor (plus `actor_term`'s loss, if given) and
        temperature, then the target update."""
        k_q, k_pi, k_alpha = jax.random.split(key, 3)
        obs = normalize(state.normalizer, batch.obs)
        next_obs = normalize(state.normalizer, batch.next_obs)
        alpha = jnp.exp(state.log_alpha)

        (q_loss, q_aux), q_grads = jax.value_and_grad(losses.critic, has_aux=True)(
            state.q_params, state.target_q_params, state.policy_params, alpha, batch, obs,
            next_obs, k_q)
        q_updates, q_opt_state = q_opt.update(q_grads, state.q_opt_state)
        q_params = optax.apply_updates(state.q_params, q_updates)

        term = None
        if actor_term is not None:
            k_pi, term = actor_term(state, batch, k_pi)
        (pi_loss, pi_aux), pi_grads = jax.value_and_grad(losses.actor, has_aux=True)(
            state.policy_params, q_params, alpha, obs, k_pi, term)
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
            key, k_drop = _dropout_split(actor_dropout, key)
        mean, log_std = losses.dist(policy_params, normalize(normalizer, obs), k_drop)
        if deterministic:
            return jnp.tanh(mean)
        return networks.sample_tanh_gaussian(key, mean, log_std)[0]

    return SAC(init, update, policy, normalize, losses, actor, critic, config, actor_dropout)
