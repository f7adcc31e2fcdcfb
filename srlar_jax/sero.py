"""SeRO (Kim et al., IJCAI 2023), the paper's main baseline, on the trainer's code path.

Built from papers/sero-baseline-facts.md:

- The actor has dropout after each hidden layer, on when acting and updating
  (`make_sac(..., actor_dropout=...)`, set by the trainer for method "sero"); `make_plugin`
  is the rest of SeRO as the trainer calls it.
- u(s), MC dropout: `num_passes` stochastic passes of the actor trunk; var_j, the sample
  variance of hidden unit j of the last hidden layer; v_j = var_j / (m_j + 1e-10) with m_j the
  running element-wise maximum of var_j over the training phase (frozen for retraining);
  w_j = v_j / (sum_k v_k + 1e-10); u(s) = clip(sum_j w_j v_j, 0, 1).
- Retraining: the stored reward is c_env * r + c_aux * (-u(s')) in OOD states, u from the
  frozen original actor at collection time, and u(s) is stored for the consolidation term
  (1 - u(s)) * (-c_consol * log pi(a_orig | s)) of the actor loss (`consolidation_term`).

SeRO's code keeps m_j per call over whatever batch it is given (acting states and replay
batches); here m_j is the maximum over every state the training phase acts in, from its
first training iteration on: not in the random-action prefill, whose unsettled observation
normaliser (SeRO's SAC has none) set every m_j in a CPU check (`make_plugin`'s training-phase
store; docs/design-notes.md).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from srlar_jax import methods, networks
from srlar_jax.config import SeroConfig
from srlar_jax.replay import Transition
from srlar_jax.sac import SAC, ActorTerm, SACState

# m_j before any state was seen: "very negative", as SeRO initialises it.
VARIANCE_MAX_INIT = -1e10


def feature_variance(actor: networks.Actor, params, obs, key, num_passes: int) -> jax.Array:
    """(..., hidden) sample variance (ddof 1) of the last hidden layer over `num_passes`
    dropout passes of the actor at `obs` (already normalised)."""

    def one(k):
        return actor.apply(params, obs, deterministic=False, return_features=True,
                           rngs={"dropout": k})[2]

    feats = jax.vmap(one)(jax.random.split(key, num_passes))
    return jnp.var(feats, axis=0, ddof=1)


def uncertainty(var: jax.Array, var_max: jax.Array) -> jax.Array:
    """u(s) in [0, 1] from per-unit variances `var` (..., hidden) and the frozen maxima."""
    v = var / (var_max + 1e-10)
    w = v / (jnp.sum(v, axis=-1, keepdims=True) + 1e-10)
    return jnp.clip(jnp.sum(w * v, axis=-1), 0.0, 1.0)


def consolidation_term(sac: SAC, consol_coef: float) -> ActorTerm:
    """SeRO's uncertainty-aware policy consolidation as SAC's actor term:
    E[(1 - u(s)) * c_consol * -log pi(a_orig | s)], a_orig drawn from the frozen original
    policy (the reference policy) with its dropout on, u(s) the batch's `uncertainty`."""

    def prepare(state: SACState, batch: Transition, key):
        ref_obs = sac.normalize(state.reference_normalizer, batch.obs)
        key, k_orig, k_orig_drop = jax.random.split(key, 3)
        o_mean, o_log_std = sac.losses.dist(state.reference_policy_params, ref_obs, k_orig_drop)
        u_orig = o_mean + jnp.exp(o_log_std) * jax.random.normal(k_orig, o_mean.shape)
        u_orig, certainty = jax.lax.stop_gradient((u_orig, 1.0 - batch.uncertainty))

        def term(policy_params, mean, log_std):
            nll = -networks.tanh_gaussian_log_prob(u_orig, mean, log_std)
            upc = jnp.mean(certainty * consol_coef * nll)
            return upc, {"consolidation": upc}

        return key, term

    return prepare


@struct.dataclass
class SeroState:
    variance_max: jax.Array  # (hidden,): m_j


def make_plugin(config: SeroConfig, sac: SAC, recover: bool,
                variance_max: jax.Array | None = None) -> methods.Plugin:
    """SeRO at the trainer's fixed points. Training phase: m_j from the states the policy
    acts in, from the first training iteration on (not the prefill). Retraining
    (`recover`): the frozen m_j `variance_max` of the training phase, u(s) and the reward's
    -u(s') in each chunk, the consolidation term in the actor loss."""
    hidden = sac.config.policy_hidden[-1]

    def init() -> SeroState:
        vm = (jnp.full((hidden,), VARIANCE_MAX_INIT) if variance_max is None
              else jnp.asarray(variance_max, jnp.float32))
        return SeroState(vm)

    if not recover:
        def observe(st: SeroState, sac_state: SACState, trs: Transition, key, prefill):
            """m_j <- max(m_j, var_j(s)) over the states the current policy acts in."""
            def seen() -> SeroState:
                obs = trs.obs
                o = sac.normalize(sac_state.normalizer, obs.reshape(-1, obs.shape[-1]))
                var = feature_variance(sac.actor, sac_state.policy_params, o, key,
                                       config.num_passes)
                return st.replace(variance_max=jnp.maximum(st.variance_max, jnp.max(var, axis=0)))

            return jax.lax.cond(prefill, lambda: st, seen), trs

        return methods.Plugin(init, observe)
    if variance_max is None:
        raise ValueError("method 'sero' retrains a dropout actor trained with "
                         "`--phase train --retrain.method sero`: initial_networks lacks "
                         "its 'sero_variance_max'")

    def u_of(st: SeroState, params, normalizer, obs, key):
        var = feature_variance(sac.actor, params, sac.normalize(normalizer, obs), key,
                               config.num_passes)
        return uncertainty(var, st.variance_max)

    def label(st: SeroState, sac_state: SACState, trs: Transition, key, prefill):
        """u(s) into `uncertainty` and c_aux * -u(s') added to the reward where s' is OOD,
        both with the frozen original actor (the reference policy)."""
        k_s, k_next = jax.random.split(key)
        params, norm = sac_state.reference_policy_params, sac_state.reference_normalizer
        u_s = u_of(st, params, norm, trs.obs, k_s)
        u_next = u_of(st, params, norm, trs.next_obs, k_next)
        reward = trs.reward - config.aux_coef * u_next * trs.ood
        return st, trs.replace(reward=reward, uncertainty=u_s)

    return methods.Plugin(
        init, label,
        consolidation_term(sac, config.consol_coef) if config.consol_coef > 0 else None,
        lambda batch: {"sero/uncertainty": jnp.mean(batch.uncertainty)})
