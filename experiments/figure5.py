"""The paper's Figure 5 (learning curves in the retraining environments) from run directories.

    python experiments/figure5.py RUN_DIR [RUN_DIR ...] --out figure5.png

One panel per task present, one curve per retraining method: the mean over seeds of
eval/return (OOD reward zeroed) against env steps, with a band of ± std over seeds (ddof as in
_results.DDOF). A group of one seed has no spread over seeds; its band is ± eval/return_std,
the spread over that seed's eval episodes, and its legend entry says so. Seeds that stopped
early are cut to the env steps all seeds of the group evaluated at. Exit status 2 when a run
directory cannot be read (the message names it).
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import matplotlib

matplotlib.use("Agg")
import _results as res
import matplotlib.pyplot as plt
import numpy as np
from _results import DDOF, METHODS, RETURN, TASKS, Group

TASK_TITLES = {"ant": "Ant", "halfcheetah": "HalfCheetah", "walker2d": "Walker2d",
               "hopper": "Hopper"}


def curve(g: Group) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """(env steps, mean, band half-width, band description) of a group's eval/return."""
    steps, values = g.aligned(RETURN)
    if len(g.seeds) == 1:
        _, within = g.aligned("eval/return_std")
        return steps, values[0], np.nan_to_num(within[0]), "± std over eval episodes, 1 seed"
    return (steps, values.mean(axis=0), values.std(axis=0, ddof=DDOF),
            f"± std over {len(g.seeds)} seeds")


def plot(groups: dict[tuple[str, str], Group], out: pathlib.Path) -> list[str]:
    """Draws the figure into `out`; returns warnings (groups that could not be drawn)."""
    tasks = [t for t in TASKS if any(k[0] == t for k in groups)]
    tasks += sorted({k[0] for k in groups} - set(tasks))
    if not tasks:
        raise res.RunDirError("no retraining (phase recover) run among the run directories")
    warnings = []
    fig, axes = plt.subplots(1, len(tasks), figsize=(max(4.2 * len(tasks), 6.4), 3.6), squeeze=False)
    names = sorted(set(METHODS) | {m for _, m in groups}, key=res.method_order)
    colors = {m: f"C{i}" for i, m in enumerate(names)}
    for ax, task in zip(axes[0], tasks):
        for m in names:  # the paper's methods, and a beta sweep's blocks after theirs
            if (task, m) not in groups:
                continue
            steps, mean, band, what = curve(groups[(task, m)])
            if len(steps) == 0:
                warnings.append(f"{task}/{m}: its seeds share no eval env steps; not drawn")
                continue
            x = steps / 1e6
            ax.plot(x, mean, color=colors[m], label=f"{res.method_label(m)} ({what})")
            ax.fill_between(x, mean - band, mean + band, color=colors[m], alpha=0.2, lw=0)
        ax.set(title=TASK_TITLES.get(task, task), xlabel="env steps (M)",
               ylabel="eval return, OOD reward zeroed")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("Learning curves in the retraining environments (cf. the paper's Fig. 5)")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return warnings


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=pathlib.Path, help="run directories")
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("figure5.png"))
    a = p.parse_args(argv)
    try:
        groups, skipped = res.load_groups(a.runs)
        warnings = plot(groups, a.out)
    except res.RunDirError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for r in skipped:
        print(f"skipped {r.path}: phase {r.phase}, not a retraining run", file=sys.stderr)
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
