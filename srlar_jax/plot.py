"""`python -m srlar_jax.plot RUN_DIR [--out PATH]`: learning curves of a run as a PNG.

    python -m srlar_jax.plot runs/ant-recover-20261213-011817            # -> RUN_DIR/curves.png
    python -m srlar_jax.plot runs/h --out figures/hopper.png

From a run's ``metrics.csv`` (a row per chunk and seed, as `python -m srlar_jax.train` writes
it) one panel per figure, against env steps per seed, each with the seeds' mean, a band of one
standard deviation over the seeds and every seed as a thin line:

- eval return (in the recovery phase the OOD reward is 0, the paper's scoring; the return with
  the task reward in OOD states too is drawn dashed beside it),
- the recovery figures (recovery phase only): fraction of eval episodes that returned to the
  training distribution, steps to return, return over pi_pre's normal-env return,
- the method's own figures: SRL-AR's aux reward, encoder loss and the share of labelled rows
  in the positive bins B+; SeRO's uncertainty u(s); the KL to pi_pre,
- SAC's diagnostics: mean Q, temperature alpha (log scale), policy entropy.

Only the panels whose columns the CSV has are drawn. From a notebook:

    from srlar_jax.plot import plot_run
    png = plot_run("runs/h")               # pathlib.Path of the PNG

The figure is drawn with matplotlib's Agg canvas (no pyplot, no global backend change) and
written whole or not at all (a temporary file, then renamed).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import pathlib
import sys
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

import srlar_jax
from srlar_jax import methods as method_table


class PlotError(ValueError):
    """Input `plot_run` cannot draw (no run, no metrics); the CLI prints it and exits 2."""


class Panel(NamedTuple):
    title: str
    columns: tuple[str, ...]  # the first is the main series; others are drawn dashed
    ylabel: str = ""
    log_y: bool = False
    recovery_only: bool = False  # a training-phase run has these columns, but constant
    fraction: bool = False  # drawn on a fixed [0, 1] axis


UNIT_AXIS = (-0.02, 1.02)  # [0, 1] with a margin for the markers


# What each series is, as the legends and the README name it.
LABELS = {
    "eval/return": "task reward, 0 in OOD states (the paper's score)",
    "eval/true_return": "task reward in OOD states too",
    "retrain/aux_reward": "r_aux of Eq. 2, batch mean",
    "retrain/aux_reward_applied": "r_aux added to the reward (OOD rows)",
}


def panels(phase: str | None) -> tuple[Panel, ...]:
    """The panels for a run of `phase` ("train", "recover" or None when unknown), in order; a
    training-phase run has no recovery panels (its episodes start in distribution)."""
    ret = (Panel("eval return (OOD reward 0)", ("eval/return", "eval/true_return"), "return")
           if phase == "recover" else Panel("eval return", ("eval/return",), "return"))
    every = (
        ret,
        Panel("returned to the training distribution", ("eval/returned_fraction",),
              "fraction of eval episodes", recovery_only=True, fraction=True),
        Panel("steps to return (episodes that returned)", ("eval/steps_to_return",), "env steps",
              recovery_only=True),
        Panel("return / pi_pre's return", ("eval/return_ratio_to_pretrained",), "ratio",
              recovery_only=True),
        Panel("SRL-AR: aux reward (Eq. 2)", ("retrain/aux_reward", "retrain/aux_reward_applied"),
              "reward per step", recovery_only=True),
        Panel("SRL-AR: encoder loss (Eq. 1)", ("encoder/loss",), "loss", recovery_only=True),
        Panel("SRL-AR: labelled rows in B+", ("retrain/positive_fraction",), "fraction",
              recovery_only=True, fraction=True),
        Panel("SeRO: uncertainty u(s)", ("sero/uncertainty",), "u(s), batch mean"),
        Panel("KL to pi_pre (Eq. 3)", ("sac/kl_to_pretrained",), "nats", recovery_only=True),
        Panel("SAC: mean Q", ("sac/q_mean",), "Q"),
        Panel("SAC: temperature alpha", ("sac/alpha",), "alpha", log_y=True),
        Panel("SAC: policy entropy", ("sac/entropy",), "entropy"),
    )
    return tuple(p for p in every if not (p.recovery_only and phase == "train"))


def _float(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def load_metrics(run_dir) -> dict[str, np.ndarray]:
    """The columns of RUN_DIR/metrics.csv as float arrays (one entry per row; unparsable cells
    are NaN). Raises `PlotError` naming the path for a missing directory or an absent or empty
    CSV (no data rows)."""
    run_dir = pathlib.Path(run_dir)
    if not run_dir.is_dir():
        raise PlotError(f"run directory {run_dir} does not exist" if not run_dir.exists()
                        else f"{run_dir} is not a directory")
    path = run_dir / "metrics.csv"
    if not path.is_file():
        raise PlotError(f"{run_dir} has no metrics.csv (is it a run directory of "
                        "`python -m srlar_jax.train`?)")
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise PlotError(f"cannot read {path}: {e}") from None
    if not rows:
        raise PlotError(f"{path} is empty: no metrics rows yet (the run has not finished a chunk)")
    columns = [c for c in rows[0] if c is not None]
    return {c: np.array([_float(r.get(c)) for r in rows]) for c in columns}


def load_seed_methods(run_dir) -> list[str] | None:
    """Each row's method of a run with retrain.methods (metrics.csv's "method" column); None
    for a run of one method."""
    with open(pathlib.Path(run_dir) / "metrics.csv", newline="") as f:
        reader = csv.DictReader(f)
        if "method" not in (reader.fieldnames or []):
            return None
        return [r["method"] for r in reader]


def seed_curves(metrics: dict[str, np.ndarray], column: str
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[int, tuple]]:
    """(x, mean, std, per_seed) of `column` over chunks: x = the chunk's env steps per seed
    (the chunk number if the CSV has no env_steps), mean and std over the seeds that reported
    that chunk (NaN cells left out), per_seed = {seed: (x, y)}."""
    chunk = metrics.get("chunk", np.arange(len(metrics[column])) + 1.0)
    seed = metrics.get("seed", np.zeros_like(chunk))
    steps = metrics.get("env_steps", chunk)
    y = metrics[column]
    chunks = np.unique(chunk[np.isfinite(chunk)])
    xs, means, stds = [], [], []
    for c in chunks:
        sel = (chunk == c) & np.isfinite(y)
        if not sel.any():
            continue
        xs.append(np.nanmean(steps[chunk == c]))
        means.append(y[sel].mean())
        stds.append(y[sel].std())
    per_seed = {}
    for s in np.unique(seed[np.isfinite(seed)]):
        sel = (seed == s) & np.isfinite(y)
        order = np.argsort(chunk[sel], kind="stable")
        per_seed[int(s)] = (steps[sel][order], y[sel][order])
    return np.asarray(xs), np.asarray(means), np.asarray(stds), per_seed


def _mask_no_return(metrics: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """steps_to_return as NaN where no eval episode returned (the trainer writes 0 there,
    which would read as an instant return)."""
    if "eval/steps_to_return" not in metrics or "eval/returned_fraction" not in metrics:
        return metrics
    steps = np.where(metrics["eval/returned_fraction"] > 0, metrics["eval/steps_to_return"],
                     np.nan)
    return {**metrics, "eval/steps_to_return": steps}


def _run_title(run_dir: pathlib.Path) -> tuple[str, str | None]:
    """(title, phase) from RUN_DIR/config.json when it is readable, else the directory name."""
    try:
        cfg = json.loads((run_dir / "config.json").read_text())["config"]
    except (OSError, ValueError, KeyError, TypeError):
        return run_dir.name, None
    phase = cfg.get("phase")
    retrain = cfg.get("retrain") or {}
    methods = retrain.get("methods") if phase == "recover" else None
    method = retrain.get("method") if phase == "recover" else None
    parts = [str(cfg.get("env", "?")), f"phase {phase}"]
    if methods and isinstance(cfg.get("num_seeds"), int):
        labels = method_table.block_labels(methods, retrain.get("kl_betas"))
        parts += [f"methods {', '.join(labels)}", f"{cfg['num_seeds'] // len(methods)} seed(s) each"]
    else:
        parts += ([f"method {method}"] if method else []) + [f"{cfg.get('num_seeds', '?')} seed(s)"]
    return f"{run_dir.name}: " + " / ".join(parts), phase


def _fmt_steps(x, _pos=None) -> str:
    return f"{x / 1e6:g}M" if abs(x) >= 1e6 else f"{x / 1e3:g}k" if abs(x) >= 1e3 else f"{x:g}"


def _atomic_savefig(fig, out: pathlib.Path, dpi: int) -> None:
    fd, tmp = srlar_jax.temp_file_beside(out, ".tmp.png")
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=dpi, format="png")
        os.replace(tmp, out)
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise


def plot_run(run_dir, out=None, *, dpi: int = 110) -> pathlib.Path:
    """Draws the learning curves of the run in `run_dir` into the PNG `out` (default
    RUN_DIR/curves.png) and returns its path. Raises `PlotError` for a missing run directory,
    a missing or empty metrics.csv, a CSV with none of the plotted columns, or an `out` whose
    directory does not exist."""
    run_dir = pathlib.Path(run_dir)
    out = pathlib.Path(out) if out is not None else run_dir / "curves.png"
    fig = figure(run_dir)
    if not out.parent.is_dir():
        raise PlotError(f"cannot write {out}: directory {out.parent} does not exist")
    if out.is_dir():
        raise PlotError(f"cannot write {out}: it is a directory")
    _atomic_savefig(fig, out, dpi)
    return out


# One line per term the panels use, written in the figure's spare panel.
GLOSSARY = (
    ("eval/returned_fraction", "returned: the episode reached the training distribution"),
    ("eval/steps_to_return", "steps to return: mean over the episodes that returned"),
    ("eval/return_ratio_to_pretrained", "ratio: eval return / pi_pre's normal-env return"),
    ("retrain/positive_fraction", "B+: the top return bins of Eq. 1 (the positives)"),
    ("sero/uncertainty", "u(s): SeRO's MC-dropout uncertainty in [0, 1]"),
)


def figure(run_dir):
    """The learning curves of the run in `run_dir` as a matplotlib Figure (Agg canvas); raises
    `PlotError` as `plot_run` does."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter

    run_dir = pathlib.Path(run_dir)
    metrics = load_metrics(run_dir)
    title, phase = _run_title(run_dir)
    metrics = _mask_no_return(metrics)
    n_seeds = len(np.unique(metrics.get("seed", np.zeros(1))))
    row_methods = load_seed_methods(run_dir)
    if row_methods is not None:  # one colour per method, its seeds' mean and band
        names = list(dict.fromkeys(row_methods))
        of = np.asarray(row_methods)
        groups = [(name, {k: v[of == name] for k, v in metrics.items()}) for name in names]
        title += (f"\nline: mean over each method's {n_seeds // len(names)} seeds, band: +-1 std, "
                  "thin lines: each seed")
    else:
        groups = [(None, metrics)]
        if n_seeds > 1:
            title += f"\nline: mean over {n_seeds} seeds, band: +-1 std, thin lines: each seed"
    shown = [p for p in panels(phase) if p.columns[0] in metrics]
    if not shown:
        wanted = sorted({p.columns[0] for p in panels(phase)})
        raise PlotError(f"{run_dir / 'metrics.csv'} has none of the plotted columns "
                        f"({', '.join(wanted)})")

    notes = [line for col, line in GLOSSARY if col in metrics and any(
        col in p.columns for p in shown)]
    slots = len(shown) + bool(notes)  # a spare panel holds the glossary
    ncols = min(4, slots)
    nrows = math.ceil(slots / ncols)
    fig = Figure(figsize=(4.2 * ncols, 3.3 * nrows + 0.5), layout="constrained")
    fig.suptitle(title, fontsize=11)
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    for ax, panel in zip(axes, shown):
        # A run of several methods draws each method's first column of the panel.
        curves = [(i, col, name, sub) for i, col in enumerate(c for c in panel.columns if c in metrics)
                  for name, sub in groups if name is None or i == 0]
        for n, (i, col, name, sub) in enumerate(curves):
            x, mean, std, per_seed = seed_curves(sub, col)
            if not len(x):
                continue
            color = f"C{n}" if name is not None else f"C{i}"
            label = name if name is not None else LABELS.get(col, col.split("/", 1)[-1])
            if len(per_seed) > 1:
                for sx, sy in per_seed.values():
                    ax.plot(sx, sy, color=color, lw=0.6, alpha=0.35)
                lo, hi = mean - std, mean + std
                if panel.log_y:
                    lo = np.where(lo > 0, lo, mean)
                ax.fill_between(x, lo, hi, color=color, alpha=0.2, lw=0)
            ax.plot(x, mean, color=color, lw=1.8, ls="-" if i == 0 else "--",
                    marker="o" if len(x) < 12 else None, ms=3, label=label)
        if not np.isfinite(metrics[panel.columns[0]]).any():
            ax.text(0.5, 0.5, "no eval episode returned" if "steps_to_return" in panel.columns[0]
                    else "no finite values", ha="center", va="center", transform=ax.transAxes)
        ax.set_title(panel.title, fontsize=10)
        ax.set_xlabel("env steps per seed" if "env_steps" in metrics else "chunk", fontsize=9)
        if panel.ylabel:
            ax.set_ylabel(panel.ylabel, fontsize=9)
        y = metrics[panel.columns[0]][np.isfinite(metrics[panel.columns[0]])]
        if panel.log_y and len(y) and y.min() > 0 and y.max() > 20 * y.min():
            ax.set_yscale("log")
        if panel.fraction:
            ax.set_ylim(*UNIT_AXIS)
        elif len(y) and np.ptp(y) == 0:  # a constant series: 0 at the bottom, else centred
            c, half = y[0], max(abs(y[0]), 1.0) * 0.05
            ax.set_ylim(*(UNIT_AXIS if c == 0 else (c - half, c + half)))
        ax.xaxis.set_major_formatter(FuncFormatter(_fmt_steps))
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3)
        if len(panel.columns) > 1 or len(groups) > 1:
            ax.legend(fontsize=7, loc="best")
    spare = axes[len(shown):]
    for ax in spare:
        ax.set_axis_off()
    if notes and len(spare):
        spare[0].text(0.0, 1.0, "\n".join(notes), ha="left", va="top", fontsize=8,
                      wrap=True, transform=spare[0].transAxes)
    return fig


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m srlar_jax.plot",
                                description="Learning curves of a run directory as a PNG.")
    p.add_argument("run_dir", help="a run directory of `python -m srlar_jax.train`")
    p.add_argument("--out", default=None, help="the PNG to write (default RUN_DIR/curves.png)")
    p.add_argument("--dpi", type=int, default=110)
    p.add_argument("--verbose", action="store_true",
                   help="show the dependencies' start-up messages, which the command drops")
    args = p.parse_args(argv)
    try:
        out = plot_run(args.run_dir, args.out, dpi=args.dpi)
    except PlotError as e:
        print(f"error: {e}", file=sys.stderr)
        if argv is None:  # the command itself
            srlar_jax.end_command(2)
        return 2
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
