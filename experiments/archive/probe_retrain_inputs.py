"""Two facts behind retraining's defaults, from the shipped Ant pi_pre (CPU, about a minute).

1. `retrain.label_critic = "pretrained"`: pi_pre's target critic, V(s) = min Q(s, tanh(mean
   pi_pre(s))), on its anchor states, on normal-env states and on flipped (recovery) states
   (64 resets each plus 100 steps of uniform random actions, sampled every 20 steps).
2. `retrain.freeze_normalizer = True`: pi_pre's normaliser statistics of the torso
   quaternion (obs[1:5]), and what they would become after 2^20 observations at the flipped
   spawn pose (the retraining prefill's size), by the exact pooled mean/variance formula.

    python experiments/archive/probe_retrain_inputs.py
"""

import jax
import jax.numpy as jnp
import numpy as np

from srlar_jax import checkpoint, envs, sac as sac_lib


def main():
    cfg = sac_lib.SACConfig()
    normal, flipped = envs.make("ant", "train", model="brax"), envs.make("ant", "recover", model="brax")
    nets, _ = checkpoint.load_pretrained("ant", normal.observation_size, normal.action_size, cfg, model="brax")
    sac = sac_lib.make_sac(normal.observation_size, normal.action_size, cfg)

    @jax.jit
    def value(obs):
        x = sac.normalize(nets["normalizer"], obs)
        mean, _ = sac.actor.apply(nets["policy_params"], x)
        return jnp.min(sac.critic.apply(nets["target_q_params"], x, jnp.tanh(mean)), -1)

    anchors = checkpoint.load_anchor_set(checkpoint.shipped_dir("ant", model="brax"), normal.observation_size,
                                         normal.action_size)
    print(f"anchor set: return_to_go median {np.median(anchors.return_to_go):.1f}, "
          f"max {anchors.return_to_go.max():.1f}; V_pre median {np.median(value(anchors.obs)):.1f}")
    for name, env in (("normal", normal), ("flipped", flipped)):
        state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 64))
        step = jax.jit(jax.vmap(env.step))
        vals, key = [np.asarray(value(state.obs))], jax.random.PRNGKey(1)
        for t in range(100):
            key, k = jax.random.split(key)
            state = step(state, jax.random.uniform(k, (64, env.action_size), minval=-1, maxval=1))
            if t % 20 == 19:
                vals.append(np.asarray(value(state.obs)))
        v = np.concatenate(vals)
        print(f"V_pre on {name} states: median {np.median(v):.1f}, "
              f"10%-90% {np.percentile(v, 10):.1f} to {np.percentile(v, 90):.1f}")

    n = nets["normalizer"]
    count, mean = float(n.count), np.asarray(n.mean)
    var = np.asarray(n.m2) / count
    spawn = np.asarray(jax.jit(flipped.reset)(jax.random.PRNGKey(0)).obs)
    extra = 2.0**20
    pooled_mean = (count * mean + extra * spawn) / (count + extra)
    pooled_var = (count * (var + (mean - pooled_mean) ** 2)
                  + extra * (spawn - pooled_mean) ** 2) / (count + extra)
    print(f"normaliser count {count:.3g}; torso quaternion obs[1:5]: spawn {spawn[1:5].round(3)}, "
          f"std {np.sqrt(var[1:5]).round(3)} -> {np.sqrt(pooled_var[1:5]).round(3)} after 2^20 "
          "spawn-pose observations")


if __name__ == "__main__":
    main()
