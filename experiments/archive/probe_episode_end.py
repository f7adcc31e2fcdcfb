"""How each seed's retrained Ant episode goes after its return, and why it ends (CPU, a minute).

For every seed of a run directory (its policy/), deterministic recovery episodes as the trainer
evaluates them; per seed: steps to the first return, length, the task reward per step after the
return split into its terms (forward velocity, healthy 1, control cost 0.5 |a|^2), and what
ended the episode: the torso below or above the healthy heights, the body flipped (up-z < 0),
or the time limit.

    python experiments/archive/probe_episode_end.py RUN_DIR [--episodes 8] [--out F.json]
"""

import argparse
import json

import jax
import numpy as np

from srlar_jax import envs, evaluate


def episode_ends(run_dir: str, episodes: int, seed: int = 0) -> list[dict]:
    """One dict per policy seed of `run_dir` (see the module docstring)."""
    first = evaluate.load_run_policy(run_dir, 0)
    env = evaluate.make_env(first)
    assert first.env_name == "ant", "the height and flip rules read here are the Ant's"
    run = evaluate.make_rollout(env, first.sac, env.episode_length, episodes)
    lo, hi = env.healthy_z
    out, index = [], 0
    while True:
        try:
            policy = evaluate.load_run_policy(run_dir, index)
        except evaluate.EvaluateError:
            break
        traj = jax.device_get(run(policy.policy_params, policy.normalizer, jax.random.PRNGKey(seed)))
        alive = traj.alive
        a2 = np.sum(np.asarray(traj.action) ** 2, axis=-1)
        qpos = np.asarray(traj.qpos)
        up_z = np.asarray(jax.vmap(jax.vmap(envs._quat_up_z))(qpos[..., 3:7]))
        ret = np.asarray(traj.returned)[1:] > 0  # after step t+1, the episode had returned
        after = alive & ret
        lengths = alive.sum(0)
        ood, returned = np.asarray(traj.ood), np.asarray(traj.returned)
        causes = {"time limit": 0, "torso low": 0, "torso high": 0, "flipped": 0}
        for n, length in enumerate(lengths):
            # A recovery episode terminates in an OOD state after an earlier return.
            if not (ood[length, n] and returned[length - 1, n]):
                causes["time limit"] += 1
                continue
            z, u = qpos[length, n, 2], up_z[length, n]
            causes["flipped" if u < 0 else "torso low" if z < lo else "torso high"] += 1
        steps_after = after.sum(0)
        tr = np.asarray(traj.true_reward)
        ctrl = 0.5 * a2
        velocity = tr - 1.0 + ctrl  # the Ant's task reward is v + 1 - 0.5 |a|^2
        mean_after = lambda x: float(np.sum(x * after) / max(after.sum(), 1))
        out.append({
            "seed": index,
            "eval_return": float(np.mean(np.sum(np.asarray(traj.reward) * alive, 0))),
            "length": float(lengths.mean()),
            "steps_to_return": float(np.mean([np.argmax(returned[:, n] > 0)
                                              for n in range(episodes) if returned[:, n].any()]
                                             or [np.nan])),
            "steps_after_return": float(steps_after.mean()),
            "after_return_per_step": {"task_reward": mean_after(tr), "velocity": mean_after(velocity),
                                      "control_cost": mean_after(ctrl)},
            "before_return_control_cost": float(np.sum(ctrl * alive * ~ret) / max((alive & ~ret).sum(), 1)),
            "ended_by": causes,
            "torso_z_at_end": float(np.mean([qpos[l, n, 2] for n, l in enumerate(lengths)])),
        })
        index += 1
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--out")
    args = p.parse_args()
    rows = episode_ends(args.run_dir, args.episodes)
    for r in rows:
        a = r["after_return_per_step"]
        print(f"seed {r['seed']}: return {r['eval_return']:7.1f}, length {r['length']:6.1f}, "
              f"return after {r['steps_to_return']:5.1f} steps, {r['steps_after_return']:6.1f} "
              f"steps in after it; per step after: reward {a['task_reward']:5.2f} = v "
              f"{a['velocity']:5.2f} + 1 - ctrl {a['control_cost']:4.2f} (before: ctrl "
              f"{r['before_return_control_cost']:4.2f}); ended by {r['ended_by']}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
