"""Tables (and, with matplotlib, curves) of retraining runs from their metrics.csv.

    python experiments/summarize_retrain.py RUN_DIR [RUN_DIR ...] [--plot curves.png]

Per run and seed: the last evaluation's OOD-zeroed return, returned fraction and
ratio to pi_pre's normal-env return, the best evaluation return on the way, and the
extremes of Q, alpha and the entropy (the signs of a diverging run).
"""

from __future__ import annotations

import argparse
import csv
import pathlib


def load(run: pathlib.Path) -> dict[int, list[dict]]:
    by_seed: dict[int, list[dict]] = {}
    with open(run / "metrics.csv") as f:
        for row in csv.DictReader(f):
            by_seed.setdefault(int(row["seed"]), []).append(
                {k: float(v) for k, v in row.items() if v not in ("", None)})
    return by_seed


def summarize(run: pathlib.Path) -> list[dict]:
    out = []
    for seed, rows in sorted(load(run).items()):
        last = rows[-1]
        g = lambda k, f: f(r.get(k, float("nan")) for r in rows)  # noqa: E731
        out.append({
            "run": run.name, "seed": seed, "env_steps": int(last["env_steps"]),
            "eval_return": last["eval/return"],
            "best_eval_return": g("eval/return", max),
            "eval_returned_fraction": last["eval/returned_fraction"],
            "eval_steps_to_return": last["eval/steps_to_return"],
            "ratio_to_pretrained": last.get("eval/return_ratio_to_pretrained", float("nan")),
            "train_returned_fraction_max": g("train/returned_fraction", max),
            "q_mean_min": g("sac/q_mean", min), "alpha_max": g("sac/alpha", max),
            "entropy_min": g("sac/entropy", min),
        })
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=pathlib.Path)
    p.add_argument("--plot", type=pathlib.Path, default=None)
    a = p.parse_args()
    rows = [r for run in a.runs for r in summarize(run)]
    keys = list(rows[0])
    print("| " + " | ".join(keys) + " |")
    print("|" + "---|" * len(keys))
    for r in rows:
        print("| " + " | ".join(f"{v:.3g}" if isinstance(v, float) else str(v)
                                for v in r.values()) + " |")
    if a.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
        for run in a.runs:
            for seed, rs in sorted(load(run).items()):
                x = [r["env_steps"] / 1e6 for r in rs]
                label = f"{run.name} seed {seed}"
                ax[0].plot(x, [r["eval/return"] for r in rs], label=label)
                ax[1].plot(x, [r["eval/returned_fraction"] for r in rs], label=label)
        ax[0].set(xlabel="env steps (M)", ylabel="eval return, OOD reward zeroed")
        ax[1].set(xlabel="env steps (M)", ylabel="eval episodes that returned")
        ax[0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(a.plot, dpi=120)
        print(f"wrote {a.plot}")


if __name__ == "__main__":
    main()
