"""Can our trainer learn to get a flipped planar agent (HalfCheetah, Hopper, Walker2d) back up?
(CPU, minutes; issue 5: is the turn-over learnable on our MJX models at all, and do the
methods learn it.)

`probe_chance_return.py` found that the recovery HalfCheetah (SeRO's spawn, a16adec) can be
turned over by an open-loop action program, but never returns by chance: 0 of 128 random
episodes, 0 for pi_pre; Hopper and Walker2d get up by chance in 16% and 22% of random episodes
but almost never stay up. A retraining learner then gets little or no return to learn from
unless its OOD reward guides it there, which is what Eq. 2's aux reward (and SeRO's) are for.
This probe asks the question beneath that, with a guide that is known to point the right way:
plain SAC, retrained from the shipped pi_pre of `--env` (`--retrain.method sac`, no KL, no
encoder), in the recovery env whose OOD reward is `shaping * (1 - |pitch| / pi)` (the wrapped
root pitch, qpos[2] on all three models: 0 upside down, `shaping / 2` at 90 degrees) instead of
0. In distribution the reward is the task's, and the episode ends on leaving it again, as in the
recovery env.

`--shaping 0` is the recovery env itself (plain SAC), the control. `--methods` retrains with
other methods of the trainer as well (`srlar`, `aux_only`, `kl_only`; at the demo preset's
retraining settings, the shipped anchor set): at `--shaping 0` the question of issue 5, whether
Eq. 2's aux reward is the guide that gets the agent up. Reported per chunk: the
share of training episodes that returned, the eval episodes' returned fraction and the mean
eval return (shaped reward included, so compare only the returned fractions across shapings).
Training episodes are `--episode-length` steps (200: five times the spawns of the paper's 1000
for the same env steps). At the end the final policy, and pi_pre for reference, are scored as
the paper scores retraining: in the unshaped recovery env, `--score-envs` episodes of 1000
steps, deterministic actions, the reward zeroed in OOD states; with the returned fraction and
the ratio of that score to pi_pre's normal-env eval return (pretrained.json).

    python experiments/archive/probe_shaped_retrain.py [--env halfcheetah] [--shaping 0 1]
        [--methods sac] [--num-envs 16] [--total-env-steps 200000] [--episode-length 200]
        [--score-envs 32] [--seed 0] [--num-seeds 1] [--pretrained DIR] [--out FILE.json]
    python experiments/archive/probe_shaped_retrain.py --table FILE.json ...   # the Markdown table
    python experiments/archive/probe_shaped_retrain.py --seed-table FILE.json ...   # scores over seeds

`--pretrained DIR` retrains from another pi_pre than the shipped one: a training run's
`pretrained/` (its networks, normal-env eval return and anchor set); the tables then name it.

(Named `probe_cheetah_shaped.py`, HalfCheetah only, until `--env` came; `--env halfcheetah`,
the default, is that probe unchanged.) This is a probe of reachability by learning, not a
method: the shaped reward knows the answer.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import platform
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from srlar_jax import checkpoint, cli, config as config_lib, envs, train


# The planar tasks: qpos[2] is the root pitch (rooty) on each of their models.
PLANAR = {"halfcheetah": envs.HalfCheetah, "hopper": envs.Hopper, "walker2d": envs.Walker2d}


def shaped_class(env_name: str, shaping: float):
    """The recovery env of `env_name` with `shaping * (1 - |pitch| / pi)` as its OOD reward."""

    class Shaped(PLANAR[env_name]):
        def step(self, state, action):
            nxt = super().step(state, action)
            if self.phase != "recover" or shaping == 0:
                return nxt
            pitch = jnp.abs(envs.wrap_angle(nxt.pipeline_state.q[2]))
            ood = nxt.metrics["ood"] > 0
            bonus = shaping * (1.0 - pitch / jnp.pi)
            return nxt.replace(reward=jnp.where(ood, bonus, nxt.reward))

    return Shaped


def make_score(cfg, env_name: str, pi_pre: dict, num_envs: int):
    """The paper's retraining score of a policy, as the trainer evaluates (`Trainer.evaluate`):
    the stock recovery env, `num_envs` episodes of 1000 steps, the OOD-zeroed reward
    summed until the episode ends, deterministic actions. One compiled function for every
    SACState of `cfg`'s networks."""
    cfg = dataclasses.replace(cfg, env=env_name, episode_length=envs.EPISODE_LENGTH,
                              num_eval_envs=num_envs,
                              retrain=dataclasses.replace(cfg.retrain, method="sac"))
    evaluate = jax.jit(train.make_trainer(cfg, pi_pre).evaluate)

    def score(sac_state, key) -> dict:
        m = jax.device_get(evaluate(sac_state, key))
        return {"return_mean": float(m["eval/return"]), "return_std": float(m["eval/return_std"]),
                "returned_fraction": float(m["eval/returned_fraction"])}

    return score


def run(shaping: float, method: str, args) -> list[dict]:
    """One run per seed: `--num-seeds` 1 trains PRNGKey(--seed) (the runs committed before
    the option came); more train the trainer's own seed keys (`train.seed_keys`, the CLI's
    `--num-seeds`) vmapped in one program."""
    name = f"{args.env}_shaped_{shaping:g}".replace(".", "_")
    envs.register(name, shaped_class(args.env, shaping), overwrite=True)
    base = config_lib.preset(args.env, "demo", "recover", protocol="fast")
    cfg = dataclasses.replace(
        base, env=name, num_envs=args.num_envs, total_env_steps=args.total_env_steps,
        episode_length=args.episode_length, num_evals=args.num_evals,
        num_eval_envs=args.num_eval_envs, buffer_size=args.total_env_steps,
        grad_updates_per_iteration=args.updates, seed=args.seed, num_seeds=args.num_seeds,
        retrain=dataclasses.replace(base.retrain, method=method))
    if args.aux_alpha is not None:
        cfg = dataclasses.replace(cfg, retrain=dataclasses.replace(cfg.retrain,
                                                                   aux_alpha=args.aux_alpha))
    config_lib.validate(cfg)
    env = envs.make(name, "recover", cfg.episode_length, model="brax")
    source = pathlib.Path(args.pretrained or checkpoint.shipped_dir(args.env, model="brax"))
    pi_pre, meta = checkpoint.load_pretrained_dir(source, args.env, env.observation_size,
                                                  env.action_size, cfg.sac)
    initial = dict(pi_pre)  # pi_pre itself is scored below, without the anchor set
    if cfg.retrain.uses_aux_reward:
        initial["anchor_set"] = checkpoint.load_anchor_set(source, env.observation_size,
                                                           env.action_size)
        if initial["anchor_set"] is None:
            raise SystemExit(f"{source} holds no anchor set ({checkpoint.ANCHORS}/), which "
                             f"method {method} needs; a training run writes one into "
                             "run_dir/pretrained")
    t0 = time.time()
    train_one = train.make_train(cfg, initial)
    if cfg.num_seeds == 1:
        final, metrics = jax.jit(train_one)(jax.random.PRNGKey(cfg.seed))
        final, metrics = jax.tree.map(lambda x: x[None], (final, metrics))
    else:
        final, metrics = jax.jit(jax.vmap(train_one))(train.seed_keys(cfg))
    metrics = jax.device_get(metrics)
    wall = time.time() - t0
    normal = float(meta["eval/return"])
    key = jax.random.PRNGKey(10_000 + cfg.seed)
    score = make_score(cfg, args.env, pi_pre, args.score_envs)
    first = jax.tree.map(lambda x: x[0], final.sac)
    pi_pre_score = score(first.replace(**pi_pre), key)
    keys = ["env_steps", "train/returned_fraction", "train/episodes", "eval/returned_fraction",
            "eval/return", "retrain/aux_reward"]
    print(f"{args.env}, shaping {shaping:g}, method {method}, {cfg.num_seeds} seed(s): "
          f"{wall:.0f}s (compile included)")
    out = []
    for i in range(cfg.num_seeds):
        scores = {"retrained": score(jax.tree.map(lambda x: x[i], final.sac), key),
                  "pi_pre": dict(pi_pre_score)}
        for s in scores.values():
            s["ratio_to_pi_pre_normal_return"] = s["return_mean"] / normal
        rows = [{k: float(np.asarray(metrics[k])[i, c]) for k in keys if k in metrics}
                for c in range(cfg.num_chunks)]
        seed = str(cfg.seed) if cfg.num_seeds == 1 else f"{cfg.seed}/{i}"
        print(f"  seed {seed}")
        for r in rows:
            print("  " + " | ".join(f"{k} {v:.3g}" for k, v in r.items()))
        for who, s in scores.items():
            print(f"  score ({who}, recovery env, 1000 steps, {args.score_envs} episodes): "
                  f"return {s['return_mean']:.1f} +- {s['return_std']:.1f}, returned "
                  f"{s['returned_fraction']:.2f}, ratio to pi_pre's normal-env return "
                  f"{normal:.0f}: {s['ratio_to_pi_pre_normal_return']:.2f}")
        out.append({"env": args.env, "shaping": shaping, "method": method, "seed": seed,
                    "pretrained": args.pretrained or "shipped",
                    "aux_alpha": cfg.retrain.aux_alpha,
                    "wall_s": wall, "chunks": rows, "score": scores,
                    "pi_pre_normal_return": normal,
                    "config": {k: v for k, v in dataclasses.asdict(cfg).items()
                               if not isinstance(v, dict)}})
    return out


def table(paths) -> str:
    """The Markdown table of the runs in the probe's JSON files, one row per run."""
    lines = ["| env | shaping | method | seed | training episodes returned, per chunk | "
             "r_aux per step, first -> last chunk | score: returned | score: return | "
             "ratio to pi_pre's normal-env return |", "|---|---:|---|---|---|---|---:|---:|---:|"]
    runs = [r for path in paths for r in json.loads(pathlib.Path(path).read_text())["runs"]]
    extra = _optional_columns(runs)
    lines = _with_headers(lines, extra)
    for r in runs:
        chunks = r["chunks"]
        returned = ", ".join(f"{c['train/returned_fraction']:.0%}" for c in chunks)
        aux = ""
        if "retrain/aux_reward" in chunks[0]:
            aux = (f"{chunks[0]['retrain/aux_reward']:.3f} -> "
                   f"{chunks[-1]['retrain/aux_reward']:.3f}")
        s = r["score"]["retrained"]
        lines.append(
            f"| {r.get('env', 'halfcheetah')} | {r['shaping']:g} | {r.get('method', 'sac')} | "
            f"{r.get('seed', r['config']['seed'])} | "
            f"{returned} | {aux} | {s['returned_fraction']:.2f} | {s['return_mean']:.0f} +- "
            f"{s['return_std']:.0f} | {s['ratio_to_pi_pre_normal_return']:.2f} |"
            + _cells(r, extra))
    return "\n".join(lines)


DEFAULT_AUX_ALPHA = config_lib.RetrainConfig().aux_alpha


def _aux_alpha(run: dict) -> float:
    """Eq. 2's alpha of a run; files written before --aux-alpha came used the default."""
    return run.get("aux_alpha", DEFAULT_AUX_ALPHA)


def _pretrained(run: dict) -> str:
    """The pi_pre a run started from; files written before --pretrained came used the shipped."""
    return run.get("pretrained", "shipped")


def _optional_columns(runs: list[dict]) -> list[tuple[str, str, Callable[[dict], str]]]:
    """The columns both tables add only where some run left a default: pi_pre where some run did
    not start from the shipped one, aux_alpha where some run changed Eq. 2's alpha. Each is
    (header, Markdown alignment, the cell of a run)."""
    columns = []
    if any(_pretrained(r) != "shipped" for r in runs):
        columns.append(("pi_pre", "---", _pretrained))
    if any(_aux_alpha(r) != DEFAULT_AUX_ALPHA for r in runs):
        columns.append(("aux_alpha", "---:", lambda r: f"{_aux_alpha(r):g}"))
    return columns


def _with_headers(lines: list[str], columns) -> list[str]:
    """A table's header and alignment lines with the optional columns appended."""
    return [lines[0] + "".join(f" {name} |" for name, _, _ in columns),
            lines[1] + "".join(f"{align}|" for _, align, _ in columns)]


def _cells(run: dict, columns) -> str:
    """A run's cells in the optional columns, to append to its row."""
    return "".join(f" {cell(run)} |" for _, _, cell in columns)


def seed_table(paths) -> str:
    """The Markdown table of the scores over seeds: one row per (env, shaping, method) across the
    runs of the probe's JSON files, in the order first met, with the mean and population std."""
    groups: dict[tuple, list[dict]] = {}
    for path in paths:
        for r in json.loads(pathlib.Path(path).read_text())["runs"]:
            key = (r.get("env", "halfcheetah"), r["shaping"], r.get("method", "sac"),
                   _pretrained(r), _aux_alpha(r))
            groups.setdefault(key, []).append(r)
    lines = ["| env | shaping | method | seeds | scores | mean +- std | "
             "ratio to pi_pre's normal-env return, mean | score: returned |",
             "|---|---:|---|---|---|---:|---:|---|"]
    extra = _optional_columns([r for runs in groups.values() for r in runs])
    lines = _with_headers(lines, extra)
    for (env, shaping, method, _, _), runs in groups.items():  # pi_pre, alpha: one per group
        scores = np.array([r["score"]["retrained"]["return_mean"] for r in runs])
        seeds = ", ".join(str(r.get("seed", r["config"]["seed"])) for r in runs)
        returned = ", ".join(f"{r['score']['retrained']['returned_fraction']:.2f}" for r in runs)
        ratio = scores.mean() / runs[0]["pi_pre_normal_return"]
        lines.append(f"| {env} | {shaping:g} | {method} | {seeds} | "
                     f"{', '.join(f'{x:.0f}' for x in scores)} | {scores.mean():.0f} +- "
                     f"{scores.std():.0f} | {ratio:.2f} | {returned} |" + _cells(runs[0], extra))
    return "\n".join(lines)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="halfcheetah", choices=tuple(PLANAR))
    p.add_argument("--shaping", type=float, nargs="+", default=[0.0, 1.0])
    p.add_argument("--methods", nargs="+", default=["sac"],
                   choices=("sac", "srlar", "aux_only", "kl_only"))
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--total-env-steps", type=int, default=200_000)
    p.add_argument("--episode-length", type=int, default=200)
    p.add_argument("--updates", type=int, default=4, help="grad updates per iteration")
    p.add_argument("--num-evals", type=int, default=10)
    p.add_argument("--num-eval-envs", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num-seeds", type=int, default=1,
                   help="seeds vmapped in one program (more than 1: the trainer's seed keys)")
    p.add_argument("--score-envs", type=int, default=32)
    p.add_argument("--pretrained", default=None, metavar="DIR",
                   help="pi_pre (and its anchor set) from this pretrained directory (a run's "
                        "pretrained/) instead of the one shipped for --env")
    p.add_argument("--aux-alpha", type=float, default=None, metavar="ALPHA",
                   help="retrain.aux_alpha (Eq. 2's alpha) of the runs; default: the preset's "
                        f"({config_lib.RetrainConfig().aux_alpha:g}); the tables show it only "
                        "where some run changed it")
    p.add_argument("--out", default=None)
    p.add_argument("--table", nargs="+", metavar="FILE.json",
                   help="print the Markdown table of these result files and exit")
    p.add_argument("--seed-table", nargs="+", metavar="FILE.json",
                   help="print the Markdown table of the scores over seeds and exit")
    args = p.parse_args()
    if args.table:
        print(table(args.table))
        return
    if args.seed_table:
        print(seed_table(args.seed_table))
        return
    # The CLI's revision helper, over the whole checkout (this script and the library):
    # "-dirty" when tracked code differs from HEAD, so the hash alone would not name it.
    rev = cli.git_revision(pathlib.Path(__file__).resolve().parents[2])
    result = {"args": vars(args), "git": rev, "device": jax.devices()[0].device_kind,
              "host": platform.node(),
              "runs": [r for s in args.shaping for m in args.methods for r in run(s, m, args)]}
    if args.out:
        checkpoint.write_json(args.out, result)


if __name__ == "__main__":
    main()
