"""Does the action on the last OOD step of a turn-over decide it? (CPU, minutes)

Run 8's `probe_kl_balance.py` found that every retraining policy with the KL of Eq. 3 over the
batch's in-distribution states acts like pi_pre on the last OOD step of a turn-over (action
difference 0.34-0.44, against 0.87-0.97 without the KL), although no KL acts on that state. This
probe asks whether that step's action matters.

Recovery Ants act with uniform random actions held `--hold` steps, as the retraining prefill
does. Every state is also stepped once more with each policy's deterministic action (the same
physics state, another action; the rollout itself goes on with the random one). A turn-over
step is an OOD state whose random action brings the Ant back in distribution. Per policy:
- the share of turn-over steps whose next state is in distribution under the policy's action
  instead (1: the step is carried by the turn-over's momentum, whatever the action);
- the share of the other OOD steps that the policy's action brings back (a policy that can
  finish a turn-over the random actions did not).

With `--lead K [K ...]`, also earlier in the turn-over: for each env's first turn-over (its
step t), the rollout's state at step t - K is handed to each policy, which acts from there
(deterministic) for up to K + `--window` steps. Reported: the share of those envs the policy
brings back in distribution within that time. The random actions did, by construction, in K
steps; a policy that finishes turn-overs already under way scores near 1.

    python experiments/archive/probe_turn_over_step.py POLICY [POLICY ...] [--lead 3 10] [--window 20] [--envs 128] [--steps 1000] [--hold 5] [--out F.json]

POLICY: `pi_pre` (the shipped Ant policy), `zero` (the zero action), or a retraining run
directory (its final policy, RUN_DIR/policy).
"""

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from _rollouts import held_random_start
from srlar_jax import checkpoint, envs, evaluate, sac as sac_lib


def load_actors(names, env):
    """{name: deterministic action of a batch of observations} for each POLICY argument."""
    cfg = sac_lib.SACConfig()
    actors = {}
    for name in names:
        if name == "zero":
            actors[name] = lambda obs: jnp.zeros(obs.shape[:-1] + (env.action_size,))
        elif name == "pi_pre":
            nets, _ = checkpoint.load_pretrained("ant", env.observation_size, env.action_size, cfg, model="brax")
            sac = sac_lib.make_sac(env.observation_size, env.action_size, cfg)
            actors[name] = lambda obs, sac=sac, nets=nets: sac.policy(
                nets["policy_params"], nets["normalizer"], obs, deterministic=True)
        else:
            run = evaluate.load_run_policy(name)
            actors[name] = lambda obs, run=run: run.sac.policy(
                run.policy_params, run.normalizer, obs, deterministic=True)
    return actors


def make_probe(env, actors, num_envs: int, num_steps: int, hold: int):
    """A jitted `probe(key)`: per step, the OOD flag of the state, of the next state under the
    random action, and of the next state under each policy's action."""
    v_step = jax.vmap(env.step)

    def probe(key):
        state, actions = held_random_start(env, key, num_envs, num_steps, hold)

        def step(state, t):
            nxt = v_step(state, actions[t // hold])
            alt = {n: v_step(state, act(state.obs)).metrics["ood"] for n, act in actors.items()}
            return nxt, (state.metrics["ood"], nxt.metrics["ood"], alt)

        _, out = jax.lax.scan(step, state, jnp.arange(num_steps))
        return out

    return jax.jit(probe)


def _where(mask, a, b):
    """Per-env select between two batched pytrees (mask: (num_envs,))."""
    return jax.tree.map(lambda x, y: jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)),
                                               x, y), a, b)


def make_lead_probe(env, actors, leads, window: int, num_envs: int, num_steps: int, hold: int):
    """A jitted `probe(key, first_turn)`: the same random rollout as `make_probe`'s (same key);
    for each policy and lead K, a branch of every env started at step first_turn - K and acted
    by the policy for K + window steps. Returns {(name, K): came back in distribution}."""
    v_step = jax.vmap(env.step)

    def probe(key, first_turn):
        state, actions = held_random_start(env, key, num_envs, num_steps, hold)
        keys = [(n, k) for n in actors for k in leads]
        branches = {nk: state for nk in keys}
        back = {nk: jnp.zeros(num_envs, bool) for nk in keys}

        def step(carry, t):
            state, branches, back = carry
            new_b, new_back = {}, {}
            for (name, k) in keys:
                start = first_turn - k
                b = _where(t == start, state, branches[(name, k)])
                active = (first_turn >= k) & (t >= start) & (t < start + k + window)
                b_next = v_step(b, actors[name](b.obs))
                new_b[(name, k)] = _where(active, b_next, b)
                new_back[(name, k)] = back[(name, k)] | (active & (b_next.metrics["ood"] < 0.5))
            return (v_step(state, actions[t // hold]), new_b, new_back), None

        (_, _, back), _ = jax.lax.scan(step, (state, branches, back), jnp.arange(num_steps))
        return back

    return jax.jit(probe)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("policies", nargs="+", help="pi_pre, zero, or retraining run directories")
    p.add_argument("--envs", type=int, default=128)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--hold", type=int, default=5)
    p.add_argument("--lead", type=int, nargs="*", default=[],
                   help="also hand the state K steps before each env's first turn-over to each policy")
    p.add_argument("--window", type=int, default=20,
                   help="steps past the original turn-over a policy has to bring the Ant back")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    a = p.parse_args()
    env = envs.make("ant", "recover", model="brax")
    actors = load_actors(a.policies, env)
    ood, next_ood, alt = jax.device_get(
        make_probe(env, actors, a.envs, a.steps, a.hold)(jax.random.PRNGKey(a.seed)))
    turn = (ood > 0.5) & (next_ood < 0.5)
    other = (ood > 0.5) & (next_ood > 0.5)
    print(f"ant recover, {a.envs} envs x {a.steps} steps of random actions held {a.hold} steps: "
          f"{int(turn.sum())} turn-over steps, {int(other.sum())} other OOD steps")
    if not turn.any():
        raise SystemExit("no turn-over step was reached: raise --envs or --steps")
    print("| policy | turn-over steps still back with its action | other OOD steps it brings back |")
    print("|---|---|---|")
    rows = []
    for name in a.policies:
        back = alt[name] < 0.5
        row = dict(policy=name, turn_over_steps=int(turn.sum()),
                   turn_over_still_back=float(back[turn].mean()),
                   other_ood_steps=int(other.sum()), other_ood_brought_back=float(back[other].mean()))
        rows.append(row)
        print(f"| {name} | {row['turn_over_still_back']:.2f} | {row['other_ood_brought_back']:.5f} |")
    lead_rows = []
    if a.lead:
        # Each env's first turn-over step (-1: none in the rollout).
        first = np.where(turn.any(0), turn.argmax(0), -1).astype(np.int32)
        back = jax.device_get(make_lead_probe(env, actors, a.lead, a.window, a.envs, a.steps,
                                              a.hold)(jax.random.PRNGKey(a.seed), first))
        print(f"\n{int((first >= 0).sum())} envs turned over; the state K steps before the first "
              f"turn-over, handed to each policy for K + {a.window} steps:")
        print("| policy | " + " | ".join(f"K = {k}: back" for k in a.lead) + " |")
        print("|---|" + "---|" * len(a.lead))
        for name in a.policies:
            cells = []
            for k in a.lead:
                valid = first >= k
                share = float(back[(name, k)][valid].mean()) if valid.any() else float("nan")
                lead_rows.append(dict(policy=name, lead=k, envs=int(valid.sum()),
                                      window=a.window, back=share))
                cells.append(f"{share:.2f} of {int(valid.sum())}")
            print(f"| {name} | " + " | ".join(cells) + " |")
    if a.out:
        checkpoint.write_json(a.out, dict(args={k: str(v) for k, v in vars(a).items()},
                                          rows=rows, lead_rows=lead_rows))


if __name__ == "__main__":
    main()
