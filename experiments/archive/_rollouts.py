"""The probes' exploration rollout: recovery resets and uniform random actions, each held for
`hold` control steps, as the retraining prefill explores (`prefill_action_repeat`).

Shared by probe_after_return.py, probe_aux_shaping.py, probe_kl_balance.py and
probe_turn_over_step.py, so that the same key gives the same rollout in each.
"""

from __future__ import annotations

import jax


def held_random_start(env, key: jax.Array, num_envs: int, num_steps: int, hold: int):
    """(the vmapped reset states of `num_envs` envs, actions of shape
    (ceil(num_steps / hold), num_envs, action_size) in [-1, 1]): step t acts with
    `actions[t // hold]`."""
    k_reset, k_act = jax.random.split(key)
    state = jax.vmap(env.reset)(jax.random.split(k_reset, num_envs))
    blocks = -(-num_steps // hold)
    actions = jax.random.uniform(k_act, (blocks, num_envs, env.action_size), minval=-1.0,
                                 maxval=1.0)
    return state, actions
