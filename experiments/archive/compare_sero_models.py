"""Our SeRO models against SeRO's own model files in native MuJoCo: the compiled models and the
trajectories from the same states under the same actions.

    python experiments/archive/compare_sero_models.py SERO_ASSETS --out compare.json

SERO_ASSETS is a directory with SeRO's ant.xml, half_cheetah.xml, hopper.xml and walker2d.xml
(its repository's envs/assets; nothing of it is kept here). Its Hopper and Walker2d use global
coordinates, which MuJoCo >= 2.3.4 refuses: convert them once with MuJoCo 2.3.3 in a venv of
its own (`pip install mujoco==2.3.3`; first write Hopper's foot `pos="0.13/2 0 0.1"`, which
2.3.3 refuses, as `0.065 0 0.1`), `mujoco.mj_saveLastXML(out,
MjModel.from_xml_path(in))`, and pass a directory with the converted Hopper and Walker2d beside
the original Ant and HalfCheetah (a converted HalfCheetah loses its settotalmass). The copies
carry 6 significant digits, so differences of ~1e-6 in them are the conversion's.

    python experiments/archive/compare_sero_models.py --raw SERO_ASSETS --out raw.json

compiles gymnasium's files (srlar_jax/assets/gymnasium, unedited) beside SeRO's and lists every
array that differs, without srlar_jax: run it with MuJoCo 2.3.3 on SeRO's original files (the
Hopper's foot written out as above) for the exact differences.
"""

from __future__ import annotations

import argparse
import copy
import json
import pathlib

import mujoco
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[2]
GYMNASIUM = ROOT / "srlar_jax" / "assets" / "gymnasium"
FILES = {"ant": "ant.xml", "halfcheetah": "half_cheetah.xml", "hopper": "hopper.xml",
         "walker2d": "walker2d.xml"}
# World-frame quantities after mj_forward: what the physics sees, whatever the body frames.
WORLD = ("xipos", "ximat", "geom_xpos", "geom_xmat", "xanchor", "xaxis", "cinert", "qM",
         "qfrc_bias", "qfrc_passive", "qacc")  # qM: the mass matrix (M in newer MuJoCo)
_SKIP = ("name_", "names", "text_", "tex_", "paths", "buffer")


_OBJ = {"body": mujoco.mjtObj.mjOBJ_BODY, "geom": mujoco.mjtObj.mjOBJ_GEOM,
        "jnt": mujoco.mjtObj.mjOBJ_JOINT, "actuator": mujoco.mjtObj.mjOBJ_ACTUATOR}


def _element(m: mujoco.MjModel, field: str, i: int) -> str:
    """The name of row i of array `field` (its body, geom, joint or actuator) where it has one."""
    prefix = field.split("_")[0]
    if prefix == "dof":
        prefix, i = "jnt", int(m.dof_jntid[i])
    name = mujoco.mj_id2name(m, _OBJ[prefix], i) if prefix in _OBJ else None
    return name or str(i)


def compiled_differences(a: mujoco.MjModel, b: mujoco.MjModel) -> dict[str, dict]:
    """Every numeric MjModel array and option field in which a and b differ: the max |a - b|
    and, per differing row, its element's name and both values."""
    out = {}
    for k in dir(a):
        if k.startswith("_") or k.startswith(_SKIP):
            continue
        try:
            x, y = getattr(a, k), getattr(b, k)
        except Exception:
            continue
        if k == "opt":
            for f in dir(x):
                if f.startswith("_"):
                    continue
                u, v = getattr(x, f), getattr(y, f)
                if isinstance(u, (int, float, np.ndarray)) and not np.array_equal(u, v):
                    d = float(np.max(np.abs(np.subtract(u, v, dtype=float))))
                    out["opt." + f] = dict(max=d, rows={"": [np.asarray(u).tolist(),
                                                             np.asarray(v).tolist()]})
            continue
        if not isinstance(x, np.ndarray) or x.dtype.kind not in "fiub" or x.size == 0:
            continue
        if x.shape != y.shape:
            out[k] = dict(max=float("nan"), rows={"shape": [list(x.shape), list(y.shape)]})
            continue
        d = np.abs(x.astype(float) - y.astype(float)).reshape(len(x), -1)
        d[np.isnan(d)] = 0.0  # equal infinities
        if d.max() > 0:
            rows = np.flatnonzero(d.max(1) > 0)
            out[k] = dict(max=float(d.max()), rows={_element(a, k, int(i)): [
                x[i].tolist(), y[i].tolist()] for i in rows[:16]})
    return out


def world_differences(a, b, states) -> dict[str, float]:
    """Max |a - b| of the WORLD quantities over `states` ((qpos, qvel) pairs)."""
    da, db, out = mujoco.MjData(a), mujoco.MjData(b), {}
    for q, qd in states:
        for m, d in ((a, da), (b, db)):
            d.qpos[:], d.qvel[:], d.ctrl[:] = q, qd, 0.0
            mujoco.mj_forward(m, d)
        for k in WORLD:
            f = k if hasattr(da, k) else "M"
            out[k] = max(out.get(k, 0.0), float(np.abs(getattr(da, f) - getattr(db, f)).max()))
    return out


def step(m, d, action, n_frames):
    """One env step: n_frames of mj_step with ctrl = action."""
    d.ctrl[:] = action
    for _ in range(n_frames):
        mujoco.mj_step(m, d)


def trajectories(a, b, q0, qd0, actions, n_frames) -> dict:
    """Both models from (q0, qd0) under `actions`: the free-running qpos difference per env
    step, and the one-step difference of b stepped from a's state at every step."""
    da, db, dc = mujoco.MjData(a), mujoco.MjData(b), mujoco.MjData(b)
    for d in (da, db):
        d.qpos[:], d.qvel[:] = q0, qd0
    roll, one_q, one_qd = [], [], []
    for act in actions:
        dc.qpos[:], dc.qvel[:], dc.qacc_warmstart[:] = da.qpos, da.qvel, da.qacc_warmstart
        step(a, da, act, n_frames)
        step(b, db, act, n_frames)
        step(b, dc, act, n_frames)
        roll.append(float(np.abs(da.qpos - db.qpos).max()))
        one_q.append(float(np.abs(da.qpos - dc.qpos).max()))
        one_qd.append(float(np.abs(da.qvel - dc.qvel).max()))
    return dict(rollout_qpos=roll, one_step_qpos=max(one_q), one_step_qvel=max(one_qd))


def compare_task(name: str, theirs: mujoco.MjModel, steps: int, n_normal: int, seed: int) -> dict:
    """Our sero env's model against SeRO's compiled file `theirs`."""
    import jax

    from srlar_jax import envs

    env = envs.make(name, "recover", model="sero")
    # The env's model as its spec compiles it (env.mj_model is the same but for the +-inf that
    # Brax's load_model writes into unused ranges).
    spec = mujoco.MjSpec.from_file(str(envs.ASSETS / env.xml))
    env.edit_model(spec)
    ours = spec.compile()
    rng = np.random.default_rng(seed)
    keys = jax.random.split(jax.random.PRNGKey(seed), n_normal + 1)
    f64 = lambda x: np.asarray(x, np.float64)
    starts = {"spawn": (env.recovery_qpos(), f64(env.recovery_reset(keys[0])[1]))}
    for i in range(n_normal):
        starts[f"normal_{i}"] = tuple(f64(x) for x in env.normal_reset(keys[i + 1]))
    # The converted copies write ranges to 6 digits: the same rollouts on our model with those
    # rounded ranges tell the rounding from any other difference.
    rounded = copy.deepcopy(ours)
    close = np.abs(ours.jnt_range - theirs.jnt_range) < 1e-5
    rounded.jnt_range[close] = theirs.jnt_range[close]
    res = dict(file=FILES[name], compiled=compiled_differences(ours, theirs),
               world=world_differences(ours, theirs, list(starts.values())), starts={})
    for k, (q, qd) in starts.items():
        actions = rng.uniform(-1, 1, (steps, env.action_size))
        res["starts"][k] = trajectories(ours, theirs, q, qd, actions, env._n_frames)
        res["starts"][k]["rounded_ranges_max_qpos"] = max(
            trajectories(rounded, theirs, q, qd, actions, env._n_frames)["rollout_qpos"])
    return res


def _load(path: pathlib.Path) -> mujoco.MjModel:
    try:
        return mujoco.MjModel.from_xml_path(str(path))
    except ValueError as e:
        raise SystemExit(f"{path}: {e}\n(global coordinates? convert it with MuJoCo 2.3.3: "
                         "see this script's docstring)")


def _table(results: dict, report: list[int]) -> str:
    head = ("| task | start | " + " | ".join(f"qpos step {t}" for t in report)
            + " | max qpos, all steps | one-step qpos | one-step qvel | max qpos, copies' "
            "ranges |")
    rows = [head, "|" + "---|" * (head.count("|") - 1)]
    for name, r in results.items():
        for k, s in r["starts"].items():
            roll = s["rollout_qpos"]
            rows.append(f"| {name} | {k} | " + " | ".join(f"{roll[t - 1]:.1e}" for t in report)
                        + f" | {max(roll):.1e} | {s['one_step_qpos']:.1e} | "
                        f"{s['one_step_qvel']:.1e} | {s['rounded_ranges_max_qpos']:.1e} |")
    return "\n".join(rows)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("sero_assets", type=pathlib.Path,
                   help="directory of SeRO's model files (Hopper and Walker2d converted)")
    p.add_argument("--raw", action="store_true",
                   help="only compile gymnasium's unedited files beside SeRO's and list the "
                        "differing arrays (no srlar_jax; for MuJoCo 2.3.3)")
    p.add_argument("--tasks", nargs="+", default=list(FILES), choices=list(FILES))
    p.add_argument("--steps", type=int, default=200, help="env steps per start")
    p.add_argument("--normal-starts", type=int, default=3, help="normal resets besides the spawn")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=pathlib.Path)
    a = p.parse_args(argv)
    out = dict(mujoco=mujoco.__version__, sero_assets=str(a.sero_assets), tasks={})
    for name in a.tasks:
        theirs = _load(a.sero_assets / FILES[name])
        if a.raw:
            gym = _load(GYMNASIUM / FILES[name])
            rng = np.random.default_rng(a.seed)
            states = [(gym.qpos0 + rng.uniform(-0.3, 0.3, gym.nq), rng.normal(0, 0.3, gym.nv))
                      for _ in range(4)]
            out["tasks"][name] = dict(file=FILES[name], compiled=compiled_differences(gym, theirs),
                                      world=world_differences(gym, theirs, states))
        else:
            out["tasks"][name] = compare_task(name, theirs, a.steps, a.normal_starts, a.seed)
        print(f"{name}: compiled arrays that differ (max |diff|): "
              + (", ".join(f"{k} {v['max']:.2g} ({', '.join(v['rows'])})"
                           for k, v in out["tasks"][name]["compiled"].items())
                 or "none"), flush=True)
        w = out["tasks"][name]["world"]
        print(f"{name}: world-frame quantities, max |diff|: {max(w.values()):.1e} "
              f"({max(w, key=w.get)})", flush=True)
    if not a.raw:
        report = [t for t in (10, 30, 100, 200, 1000) if t <= a.steps]
        out["report_steps"] = report
        print(_table(out["tasks"], report))
    if a.out:
        a.out.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
