"""Retraining runs of different env-steps-per-update side by side, by method and evaluation.

    python experiments/compare_by_updates.py RUN_DIR [RUN_DIR ...] [--out table.md]

For every run and method block (a run with retrain.methods is split into its methods) and
every evaluation: the env steps per seed, the gradient updates per seed by then (updates per
iteration x training iterations, none during the uniform warm-up), and over the block's seeds
the mean eval ratio to pi_pre, the seeds above a ratio of 0.5, the mean share of training
episodes that returned, and the mean alpha. One markdown table, rows sorted by updates.
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import _results  # noqa: E402

RATIO = "eval/return_ratio_to_pretrained"


def updates_per_seed(config: dict, env_steps: float) -> int:
    """Gradient updates a seed has made after env_steps (the warm-up makes none)."""
    spi = config["num_envs"] * config.get("unroll_length", 1)
    warmup = math.ceil(config["min_replay_size"] / spi) * spi
    return max(0, round((env_steps - warmup) / spi)) * config["grad_updates_per_iteration"]


def _order(row: dict) -> tuple:
    return row["method"], row["updates"], row["setting"]


def rows(run: _results.Run) -> list[dict]:
    cfg = run.config
    setting = f"{cfg['num_envs']} envs x {cfg['grad_updates_per_iteration']} updates"
    out = []
    for block in run.by_method():
        n_evals = min(len(s.rows) for s in block.seeds)
        for i in range(n_evals):
            at = [s.rows[i] for s in block.seeds]
            col = lambda k: np.array([r.get(k, np.nan) for r in at], dtype=float)  # noqa: E731
            steps = at[0]["env_steps"]
            out.append({"run": run.path.name, "setting": setting, "method": block.method,
                        "env_steps": steps, "updates": updates_per_seed(cfg, steps),
                        "ratio": float(np.mean(col(RATIO))),
                        "above_half": int(np.sum(col(RATIO) > 0.5)), "seeds": len(at),
                        "train_returned": float(np.mean(col("train/returned_fraction"))),
                        "alpha": float(np.mean(col("sac/alpha")))})
    return sorted(out, key=_order)


def table(all_rows: list[dict]) -> str:
    lines = ["| method | setting | updates per seed | env steps per seed | mean ratio | "
             "seeds > 0.5 | training episodes returned | alpha |", "|---" * 8 + "|"]
    for r in all_rows:
        label = _results.method_label(r["method"])
        lines.append(f"| {label} | {r['setting']} | {r['updates'] / 1e3:.1f}k | "
                     f"{r['env_steps'] / 1e3:.1f}k | {r['ratio']:.2f} | {r['above_half']} of "
                     f"{r['seeds']} | {r['train_returned']:.2f} | {r['alpha']:.2g} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="Run directories (each with config.json and metrics.csv).")
    p.add_argument("--out", help="Markdown file to write (default: print).")
    args = p.parse_args(argv)
    try:
        runs = [_results.load_run(r) for r in args.runs]
    except _results.RunDirError as e:
        sys.exit(f"compare_by_updates: {e}")
    text = table(sorted((r for run in runs for r in rows(run)), key=_order))
    if args.out:
        tmp = pathlib.Path(args.out).with_suffix(".tmp")
        tmp.write_text(text)
        tmp.replace(args.out)
    else:
        print(text, end="")


if __name__ == "__main__":
    main()
