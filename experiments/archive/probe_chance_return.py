"""How often does each task's flipped spawn return to the training distribution by chance, and
does pi_pre? (CPU, MJX; issue 5: which tasks give a retraining learner returns to learn from.)

For each task's recovery env (`envs.make(task, "recover")`: spawned out of distribution) it
rolls N envs for T steps with, in turn:

- ``random-kN``: uniform actions in [-1, 1], each held for N control steps (the retraining
  prefill holds them for `Config.prefill_action_repeat` = 5);
- ``pi_pre``: the shipped training-phase policy (`srlar_jax/assets/pretrained/<task>`),
  deterministic (tanh of its mean).

An episode ends as the recovery env ends it: when the agent is out of distribution again after
a return (`info["termination"]`; nothing ends it before a return), or at T. Per policy it
prints: the fraction of episodes that return (`info["returned"]` ever 1), the median first
return step among them, the fraction of returned episodes still in distribution at T (stayed
up), and the mean episode return with the reward zeroed in OOD states (the env's recovery
reward, the paper's score), counted until the episode ends.

With `--native-cheetah N` it also rolls N HalfCheetah episodes per hold in native MuJoCo
(the env's own `mj_model` and solver options, its spawn with velocity noise 0.1, 5 physics
steps per control step, NumPy random actions), and reports how close each came to a return:
the smallest |root pitch| it reached (a return needs <= 90 degrees). A check of the MJX
figure that does not go through MJX. With `--cheetah-cem ITERS` a cross-entropy search over
open-loop programs of piecewise-constant actions (a new action every 10 control steps, 300
steps, population 64) looks for any action sequence that turns the native HalfCheetah over:
the best program's smallest |root pitch| per iteration. Both native runs take
`--cheetah-joints sero` (SeRO's back-thigh joint: range to 120 degrees, gear 150, applied to
our model file), `--cheetah-thigh DEG` (the spawn's back-thigh angle; the env's is 60) and
`--cheetah-thigh-stiffness K` (the back thigh's joint spring; the model's is 240).
`--mjx-joints sero` runs the MJX rollouts on our model files with every joint difference of
SeRO's files applied (`_SERO_JOINTS`), without pi_pre.

    python experiments/archive/probe_chance_return.py [--tasks hopper walker2d halfcheetah ant]
        [--envs 128] [--steps 1000] [--holds 1 5] [--native-cheetah 100] [--cheetah-cem 30]
        [--mjx-joints ours|sero] [--cheetah-joints ours|sero] [--cheetah-thigh DEG]
        [--cheetah-thigh-stiffness K] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from srlar_jax import checkpoint, envs, sac as sac_lib


def rollout(env, act, n: int, steps: int, seed: int = 0):
    """Roll `n` envs for `steps` steps with `act(obs, key, t) -> action` (`key`: the episode's,
    the same at every step); per-env arrays."""

    def one(key):
        k0, key = jax.random.split(key)
        s = env.reset(k0)

        def body(carry, t):
            s, alive, ret, first = carry
            s = env.step(s, act(s.obs, key, t))
            ret = ret + alive * s.reward
            returned = s.info["returned"] > 0
            first = jnp.where((first < 0) & returned, t + 1, first)
            alive = alive * (1.0 - s.info["termination"])
            return (s, alive, ret, first), None

        init = (s, jnp.ones(()), jnp.zeros(()), jnp.where(s.info["returned"] > 0, 0, -1))
        (s, alive, ret, first), _ = jax.lax.scan(body, init, jnp.arange(steps))
        # still up at the end: never ended after a return and in distribution at the last step
        up = (alive > 0) & (s.metrics["ood"] < 0.5) & (first >= 0)
        return {"first_return_step": first, "return": ret, "up_at_end": up}

    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    return jax.tree.map(np.asarray, jax.jit(jax.vmap(one))(keys))


def random_policy(action_size: int, hold: int):
    def act(obs, key, t):
        # one draw per block of `hold` steps
        k = jax.random.fold_in(key, t // hold)
        return jax.random.uniform(k, (action_size,), minval=-1.0, maxval=1.0)

    return act


def summarize(r: dict) -> dict:
    first = r["first_return_step"]
    ret_mask = first >= 0
    return {
        "episodes": int(first.size),
        "returned_fraction": float(ret_mask.mean()),
        "median_first_return_step": float(np.median(first[ret_mask])) if ret_mask.any() else None,
        "stayed_up_fraction_of_returned": (float(r["up_at_end"][ret_mask].mean())
                                           if ret_mask.any() else None),
        "mean_return_ood_zeroed": float(r["return"].mean()),
        "std_return_ood_zeroed": float(r["return"].std()),
    }


# SeRO's model files (SNUChanKim/SeRO, envs/assets) differ from gym's, and so from ours, in a
# few joints; these edits apply those differences to our files (nothing of SeRO's is copied):
# HalfCheetah's back thigh reaches 120 degrees (2.094 rad; gym 1.05) with gear 150 (gym 120);
# Ant's ankles reach 0 degrees (straight; gym stops at 30); Walker2d's thighs only reach -30
# degrees (-0.5236 rad; gym -150). Hopper's file is gym's.
_SERO_JOINTS = {
    "halfcheetah": (('range="-.52 1.05"', 'range="-.52 2.094"'),
                    ('<motor gear="120" joint="bthigh"', '<motor gear="150" joint="bthigh"')),
    "ant": tuple((f'name="ankle_{i}" pos="0.0 0.0 0.0" range="{r}"',
                  f'name="ankle_{i}" pos="0.0 0.0 0.0" range="{n}"')
                 for i, r, n in ((1, "30 70", "0 70"), (2, "-70 -30", "-70 0"),
                                 (3, "-70 -30", "-70 0"), (4, "30 70", "0 70"))),
    "walker2d": tuple((f'name="{j}" pos="0 0 0" axis="0 -1 0" range="-2.61799 0"',
                       f'name="{j}" pos="0 0 0" axis="0 -1 0" range="-0.523599 0"')
                      for j in ("thigh_joint", "thigh_left_joint")),
    "hopper": (),
}


def _task_class(task: str) -> type:
    """The registered env class of a built-in task (read its `xml` without building an env)."""
    return envs.env_class(task, "brax")  # the model of its 2026-12-18 runs


def sero_joints_xml(task: str) -> str:
    """Our model file of `task` with SeRO's joint differences applied."""
    name = _task_class(task).xml
    xml = (envs.ASSETS / name).read_text()
    for old, new in _SERO_JOINTS[task]:
        if xml.count(old) != 1:
            raise RuntimeError(f"{name} no longer has exactly one {old!r}")
        xml = xml.replace(old, new)
    return xml


def make_env(task: str, joints: str, steps: int):
    """The recovery env of `task`, on our model or with SeRO's joints (a subclass whose model
    file is the edited copy, written to a temporary directory)."""
    if joints == "ours":
        return envs.make(task, "recover", episode_length=steps, model="brax")
    import tempfile

    base = _task_class(task)
    path = os.path.join(tempfile.mkdtemp(prefix="sero-joints-"), base.xml)
    with open(path, "w") as f:
        f.write(sero_joints_xml(task))
    # envs.ASSETS / an absolute path is that path.
    return type(base.__name__ + "SeroJoints", (base,), {"xml": path})(
        phase="recover", episode_length=steps)


def _cheetah(joints: str = "ours", thigh_deg: float | None = None,
             thigh_stiffness: float | None = None):
    """The recovery env, the native model (ours, or with SeRO's back-thigh joint; the back
    thigh's joint stiffness replaced by `thigh_stiffness`) and the spawn qpos (the env's, or
    with the back thigh at `thigh_deg`, rested on the floor)."""
    import mujoco

    env = envs.make("halfcheetah", "recover", model="brax")
    m, spawn = env.mj_model, np.asarray(env._spawn_q, np.float64)
    if joints == "sero":
        m = mujoco.MjModel.from_xml_string(sero_joints_xml("halfcheetah"))
    if thigh_stiffness is not None:
        m = copy.deepcopy(m)  # never edit the env's own model
        m.jnt_stiffness[m.joint("bthigh").id] = thigh_stiffness
    if thigh_deg is not None:
        q = spawn.copy()
        q[m.joint("bthigh").qposadr[0]] = np.deg2rad(thigh_deg)
        spawn = envs.rest_on_floor(m, q, env.z_index)
    return env, m, spawn


def _pitch_wrap(a):
    # A NumPy twin of envs.wrap_angle (jnp), for HalfCheetah.is_ood's rule (|wrapped root
    # pitch| > pi/2) in the native loop: a jax call per physics step would dominate it.
    return (a + np.pi) % (2 * np.pi) - np.pi


def cheetah_closest_pitch(env, m, spawn, actions: np.ndarray, qvel0: np.ndarray) -> float:
    """Smallest |root pitch| (radians) native MuJoCo's HalfCheetah (model `m`) reaches from
    the flipped `spawn` (velocity `qvel0`) under `actions` (one row per control step); stops
    at a return."""
    import mujoco

    d = mujoco.MjData(m)
    d.qpos[:] = spawn
    d.qvel[:] = qvel0
    mujoco.mj_forward(m, d)
    best = np.pi
    for a in actions:
        d.ctrl[:] = a
        for _ in range(env.n_frames):
            mujoco.mj_step(m, d)
        best = min(best, abs(_pitch_wrap(d.qpos[2])))
        if best <= np.pi / 2:
            break
    return best


def cheetah_cem(iters: int, pop: int = 64, steps: int = 300, seg: int = 10, seed: int = 0,
                elite: int = 8, **model) -> dict:
    """Cross-entropy search for an open-loop program that turns the native HalfCheetah over
    (`model`: `_cheetah`'s arguments)."""
    env, m, spawn = _cheetah(**model)
    rng = np.random.default_rng(seed)
    shape = (int(np.ceil(steps / seg)), m.nu)
    mean, std = np.zeros(shape), np.ones(shape)
    history, best = [], (np.pi, None)
    for it in range(iters):
        xs = mean + std * rng.standard_normal((pop, *shape))
        progs = np.clip(xs, -1.0, 1.0)
        scores = np.array([cheetah_closest_pitch(env, m, spawn, np.repeat(x, seg, 0)[:steps],
                                                 np.zeros(m.nv)) for x in progs])
        order = np.argsort(scores)
        if scores[order[0]] < best[0]:
            best = (float(scores[order[0]]), progs[order[0]])
        el = xs[order[:elite]]
        mean, std = 0.7 * el.mean(0) + 0.3 * mean, 0.7 * el.std(0) + 0.3 * std + 0.02
        history.append(float(np.degrees(scores[order[0]])))
        print(f"  cem iteration {it + 1}/{iters}: best |pitch| {history[-1]:.0f} deg "
              f"(a return needs <= 90)", flush=True)
        if best[0] <= np.pi / 2:
            break
    return {"task": "halfcheetah", "policy": "native-cem-open-loop", **model,
            "spawn_qpos": spawn.tolist(), "population": pop,
            "steps": steps, "segment": seg, "iterations": len(history),
            "best_pitch_deg_per_iteration": history, "returned": best[0] <= np.pi / 2,
            "best_pitch_deg": float(np.degrees(best[0])),
            "best_program": None if best[1] is None else best[1].tolist()}


def native_cheetah(episodes: int, steps: int, hold: int, seed: int = 0, **model) -> dict:
    """Smallest |root pitch| (degrees) per native-MuJoCo HalfCheetah episode from the flipped
    spawn (velocity noise as the env's reset draws it) under uniform random actions held
    `hold` steps; an episode stops at its return (`model`: `_cheetah`'s arguments)."""
    env, m, spawn = _cheetah(**model)
    rng = np.random.default_rng(seed)
    closest = []
    for _ in range(episodes):
        qvel0 = env.reset_noise * rng.standard_normal(m.nv)
        actions = np.repeat(rng.uniform(-1.0, 1.0, (-(-steps // hold), m.nu)), hold, 0)[:steps]
        closest.append(np.degrees(cheetah_closest_pitch(env, m, spawn, actions, qvel0)))
    c = np.asarray(closest)
    return {"task": "halfcheetah", "policy": f"native-random-k{hold}", **model,
            "spawn_qpos": spawn.tolist(), "episodes": episodes,
            "returned_fraction": float(np.mean(c <= 90.0)),
            "closest_pitch_deg_median": float(np.median(c)),
            "closest_pitch_deg_p10": float(np.percentile(c, 10)),
            "closest_pitch_deg_min": float(c.min())}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="*", default=["hopper", "walker2d", "halfcheetah", "ant"],
                   choices=envs.TASKS, help="MJX rollouts of these tasks (none: only the "
                                            "native HalfCheetah runs)")
    p.add_argument("--envs", type=int, default=128, help="episodes per policy")
    p.add_argument("--steps", type=int, default=1000, help="control steps per episode")
    p.add_argument("--holds", type=int, nargs="+", default=[1, 5],
                   help="random actions are held for each of these numbers of steps")
    p.add_argument("--no-pi-pre", action="store_true", help="skip the shipped policy")
    p.add_argument("--native-cheetah", type=int, default=0, metavar="N",
                   help="also N native-MuJoCo HalfCheetah episodes per hold (closest approach)")
    p.add_argument("--cheetah-cem", type=int, default=0, metavar="ITERS",
                   help="also a cross-entropy search of ITERS iterations for an open-loop "
                        "program that turns the native HalfCheetah over")
    p.add_argument("--mjx-joints", choices=("ours", "sero"), default="ours",
                   help="MJX rollouts on our models, or with SeRO's joint ranges and gears "
                        "(Ant's ankles, HalfCheetah's back thigh, Walker2d's thighs); with "
                        "sero, pi_pre (trained on ours) is skipped")
    p.add_argument("--cheetah-joints", choices=("ours", "sero"), default="ours",
                   help="native HalfCheetah runs only: our model, or with SeRO's back-thigh "
                        "joint (range to 120 degrees, gear 150)")
    p.add_argument("--cheetah-thigh", type=float, default=None, metavar="DEG",
                   help="native HalfCheetah runs only: the spawn's back-thigh angle in degrees "
                        "(default: the env's spawn, 60)")
    p.add_argument("--cheetah-thigh-stiffness", type=float, default=None, metavar="K",
                   help="native HalfCheetah runs only: the back thigh's joint stiffness "
                        "(default: the model's, 240; 0 turns its spring off)")
    p.add_argument("--out", default=None, help="JSON file for the results")
    a = p.parse_args(argv)
    for name, v in (("--envs", a.envs), ("--steps", a.steps), *(("--holds", h) for h in a.holds)):
        if v < 1:
            p.error(f"{name} must be >= 1, got {v}")
    dev = jax.devices()[0]
    result = {"device_kind": dev.device_kind, "args": vars(a), "rows": []}
    print(f"| task | policy | episodes returned | median first return step | returned and up at "
          f"step {a.steps} | mean return (OOD reward zeroed) |\n|---|---|---:|---:|---:|---:|",
          flush=True)
    for task in a.tasks:
        env = make_env(task, a.mjx_joints, a.steps)
        policies = [(f"random-k{h}", random_policy(env.action_size, h)) for h in a.holds]
        if not a.no_pi_pre and a.mjx_joints == "ours":
            cfg = sac_lib.SACConfig()
            nets, _ = checkpoint.load_pretrained(task, env.observation_size, env.action_size, cfg, model="brax")
            sac = sac_lib.make_sac(env.observation_size, env.action_size, cfg)
            policies.append(("pi_pre", lambda obs, key, t, sac=sac, nets=nets: sac.policy(
                nets["policy_params"], nets["normalizer"], obs, key, deterministic=True)))
        for pname, act in policies:
            t0 = time.perf_counter()
            row = {"task": task, "policy": pname, "joints": a.mjx_joints,
                   **summarize(rollout(env, act, a.envs, a.steps))}
            row["seconds"] = time.perf_counter() - t0
            result["rows"].append(row)
            fmt = lambda x, s: "n/a" if x is None else format(x, s)
            print(f"| {task} | {pname} | {row['returned_fraction']:.1%} | "
                  f"{fmt(row['median_first_return_step'], '.0f')} | "
                  f"{fmt(row['stayed_up_fraction_of_returned'], '.1%')} | "
                  f"{row['mean_return_ood_zeroed']:.1f} ± {row['std_return_ood_zeroed']:.1f} |",
                  flush=True)
            save(result, a.out)
    cheetah_model = dict(joints=a.cheetah_joints, thigh_deg=a.cheetah_thigh,
                         thigh_stiffness=a.cheetah_thigh_stiffness)
    for h in a.holds if a.native_cheetah else ():
        row = native_cheetah(a.native_cheetah, a.steps, h, **cheetah_model)
        result["rows"].append(row)
        print(f"native MuJoCo halfcheetah, random actions held {h}: returned "
              f"{row['returned_fraction']:.1%} of {row['episodes']}; closest |pitch| median "
              f"{row['closest_pitch_deg_median']:.0f} deg, p10 {row['closest_pitch_deg_p10']:.0f}, "
              f"min {row['closest_pitch_deg_min']:.0f} (a return needs <= 90)", flush=True)
        save(result, a.out)
    if a.cheetah_cem:
        print("native MuJoCo halfcheetah, cross-entropy search over open-loop programs:")
        row = cheetah_cem(a.cheetah_cem, **cheetah_model)
        result["rows"].append(row)
        print(f"  best |pitch| {row['best_pitch_deg']:.0f} deg after {row['iterations']} "
              f"iterations; returned: {row['returned']}", flush=True)
        save(result, a.out)
    return 0


def save(result: dict, out: str | None) -> None:
    if out:  # after every row, so a run cut short keeps what it measured
        with open(out + ".part", "w") as f:
            json.dump(result, f, indent=1)
        os.replace(out + ".part", out)


if __name__ == "__main__":
    raise SystemExit(main())
