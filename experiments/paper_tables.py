"""The paper's Table 1 and Table 2 (and a scale-free table) from retraining run directories.

    python experiments/paper_tables.py RUN_DIR [RUN_DIR ...] [--out tables.md]

Runs are grouped by (config.env, config.retrain.method); a group may span several run
directories, and every seed of every directory counts. Each seed's score is its LAST
evaluation row of metrics.csv. Prints Markdown (and writes it to --out): Table 1 (srlar, sero,
sac), Table 2 (aux_only, kl_only), both beside the paper's numbers; a table of scale-free
measures and the area under the learning curve; and the runs behind each group (env steps,
card, wall-clock, throughput, git revision). Groups without a run print "not run".
Exit status 2 when a run directory cannot be read (the message names it).
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import _results as res
import numpy as np
from _results import DDOF, METHOD_LABELS, METHODS, RETURN, TASKS, Group

TASK_LABELS = {"ant": "Ant", "halfcheetah": "HalfCheetah", "walker2d": "Walker2d",
               "hopper": "Hopper"}

# The paper's Section 4 (gym-MuJoCo -v2 tasks, their reward scale), mean ± std as printed.
PAPER_TABLE1: dict[str, dict[str, tuple[float, float]]] = {
    "halfcheetah": {"srlar": (11377.96, 371.65), "sero": (11467.76, 764.58),
                    "sac": (3371.59, 452.76)},
    "ant": {"srlar": (5862.46, 802.36), "sero": (5479.12, 877.46), "sac": (151.37, 97.14)},
    "walker2d": {"srlar": (3832.76, 332.19), "sero": (3648.29, 412.32),
                 "sac": (137.49, 82.48)},
    "hopper": {"srlar": (3531.93, 219.75), "sero": (3354.76, 378.24), "sac": (114.83, 76.56)},
}
PAPER_TABLE2: dict[str, dict[str, tuple[float, float]]] = {
    "halfcheetah": {"aux_only": (9374.96, 513.65), "kl_only": (2113.48, 602.16)},
    "ant": {"aux_only": (4367.59, 753.47), "kl_only": (2479.23, 865.52)},
    "walker2d": {"aux_only": (3814.35, 319.31), "kl_only": (1732.60, 523.79)},
    "hopper": {"aux_only": (2932.81, 428.20), "kl_only": (2468.59, 921.46)},
}
PAPER_LABEL = "paper, gym-MuJoCo reward scale"
NOT_RUN = "not run"
LAST_EVALS = 3  # the scale-free table's steadier ratio: each seed's mean over its last 3 evals


def fmt_mean_std(values: np.ndarray, digits: int = 2) -> str:
    """'mean ± std (n=k)' over seeds; 'value (n=1)' for a single seed."""
    v = np.asarray(values, dtype=float)
    if len(v) == 0:
        return "n/a"
    m, s = res.mean_std(v)
    return f"{m:.{digits}f} (n=1)" if len(v) == 1 else f"{m:.{digits}f} ± {s:.{digits}f} (n={len(v)})"


def _row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _header(cells: list[str]) -> list[str]:
    return [_row(cells), "|" + "---|" * len(cells)]


def return_table(groups: dict[tuple[str, str], Group], methods: tuple[str, ...],
                 paper: dict[str, dict[str, tuple[float, float]]]) -> list[str]:
    """One row per task: our final eval/return per method, then the paper's."""
    lines = _header(["Task"] + [f"{METHOD_LABELS[m]} (ours)" for m in methods]
                    + [f"{METHOD_LABELS[m]} ({PAPER_LABEL})" for m in methods])
    for task in TASKS:
        ours = [fmt_mean_std(groups[(task, m)].finals(RETURN)) if (task, m) in groups
                else NOT_RUN for m in methods]
        theirs = [f"{paper[task][m][0]:.2f} ± {paper[task][m][1]:.2f}" for m in methods]
        lines.append(_row([TASK_LABELS[task]] + ours + theirs))
    return lines


def _steps_to_return(g: Group) -> str:
    """Mean steps to return over the seeds whose last evaluation had a returned episode (the
    metric is 0, meaningless, when none returned)."""
    steps, frac = g.finals("eval/steps_to_return"), g.finals("eval/returned_fraction")
    some = steps[frac > 0]
    return fmt_mean_std(some, 1) if len(some) else "none returned"


def scale_free_table(groups: dict[tuple[str, str], Group]) -> list[str]:
    """Per task with a run and per method: final return, its AUC, ratio, returned fraction."""
    lines = _header(["Task", "Method", "Seeds", "Final eval/return", "AUC of eval/return",
                     "AUC over env steps", "Ratio to pi_pre (normal env)",
                     f"Ratio, mean of the last {LAST_EVALS} evals", "Returned fraction",
                     "Steps to return"])
    for task in [t for t in TASKS if any(k[0] == t for k in groups)]:
        # The paper's methods, and the blocks of a beta sweep (retrain.kl_betas) after theirs.
        names = set(METHODS) | {m for t, m in groups if t == task}
        for m in sorted(names, key=res.method_order):
            head = [TASK_LABELS[task], res.method_label(m)]
            if (task, m) not in groups:
                lines.append(_row(head + [NOT_RUN] + [""] * 7))
                continue
            g = groups[(task, m)]
            steps, values = g.aligned(RETURN)
            auc, span = ((fmt_mean_std(res.normalised_auc(steps, values)),
                          f"{steps[0]:.0f}–{steps[-1]:.0f} ({len(steps)} evals)")
                         if len(steps) else ("n/a", "seeds share no eval env steps"))
            lines.append(_row(head + [
                str(len(g.seeds)), fmt_mean_std(g.finals(RETURN)), auc, span,
                fmt_mean_std(g.finals("eval/return_ratio_to_pretrained"), 3),
                fmt_mean_std(g.last_mean("eval/return_ratio_to_pretrained", LAST_EVALS), 3),
                fmt_mean_std(g.finals("eval/returned_fraction"), 3), _steps_to_return(g)]))
    return lines


def _summary_value(run: res.Run, key: str) -> object | None:
    return None if run.summary is None else run.summary.get(key)


def git_revision(run: res.Run) -> str:
    revs = [run.meta.get("git_revision"), _summary_value(run, "git_revision")]
    revs = [r for r in revs if r]
    if not revs:
        return "n/a"
    return revs[0] if len(set(revs)) == 1 else f"{revs[0]} (summary: {revs[1]})"


def runs_table(groups: dict[tuple[str, str], Group]) -> list[str]:
    """One row per run directory, grouped: what ran where, for how long, at which revision."""
    lines = _header(["Task", "Method", "Run dir", "Seeds", "Env steps per seed (last eval)",
                     "Card", "Chunk seconds (sum)", "Last call's seconds (summary.json)",
                     "Env steps/s (all seeds of its program)", "Stopped by time limit", "Git revision"])
    for (task, m), g in sorted(groups.items(), key=lambda kv: (
            TASKS.index(kv[0][0]) if kv[0][0] in TASKS else len(TASKS), res.method_order(kv[0][1]))):
        for run in g.runs:
            steps = sorted({int(s.last("env_steps")) for s in run.seeds})
            secs = res.chunk_seconds(run)
            sps = res.env_steps_per_second(run)
            total = _summary_value(run, "total_seconds")
            stopped = _summary_value(run, "stopped_by_time_limit")
            lines.append(_row([
                TASK_LABELS.get(task, task), res.method_label(m), str(run.path),
                str(len(run.seeds)), ", ".join(str(s) for s in steps),
                str(_summary_value(run, "device_kind") or run.meta.get("device_kind") or "n/a"),
                f"{np.sum(secs):.1f}" if len(secs) else "n/a",
                f"{total:.1f}" if isinstance(total, (int, float)) else "n/a",
                f"{sps:.0f}" if sps is not None else "n/a",
                "no summary.json (still running or killed)" if run.summary is None
                else str(stopped if stopped is not None else "n/a"),
                git_revision(run)]))
    return lines


def _same_seed_runs(g: Group) -> list[list[res.Run]]:
    """Runs of a group with the same base seed and seed count: the same PRNG streams."""
    by_seed: dict[tuple, list[res.Run]] = {}
    for r in g.runs:
        by_seed.setdefault((r.config.get("seed"), r.config.get("num_seeds")), []).append(r)
    return [rs for rs in by_seed.values() if len(rs) > 1]


def render(groups: dict[tuple[str, str], Group], skipped: list[res.Run]) -> str:
    """The whole Markdown report."""
    std = f"std over seeds with ddof={DDOF}" + (" (population std)" if DDOF == 0 else "")
    intro = (f"Ours: each seed's last evaluation of `{RETURN}` (mean return of the deterministic "
             "eval episodes from the OOD spawn, reward zeroed in OOD states); mean ± "
             f"{std}; n = number of seeds. The paper's numbers ({PAPER_LABEL}) are typed from "
             "its tables; our tasks are the MJX ports, so compare returns across the two with "
             "care and prefer the scale-free table.")
    scale_free = (f"Ratio: final `{RETURN}` over pi_pre's normal-env eval return "
                  "(`eval/return_ratio_to_pretrained`). AUC: trapezoid of the eval/return curve "
                  "over env steps divided by the span (the curve's mean over env steps), on the "
                  "env steps that every seed of the group evaluated at. The mean of the last "
                  f"{LAST_EVALS} evals: each seed's ratio averaged over its last {LAST_EVALS} "
                  "evaluations, a steadier score than one evaluation. Steps to return: over "
                  f"the seeds whose last evaluation had a returned episode. All: mean ± {std}.")
    throughput = ("Env steps/s from metrics.csv: env steps after the first chunk (which "
                  "includes the replay prefill) times seeds, over those chunks' seconds.")
    out = [
        "# Retraining results against the paper's Section 4", "", intro, "",
        "## Table 1: cumulative reward after retraining (SRL-AR and baselines)", "",
        *return_table(groups, ("srlar", "sero", "sac"), PAPER_TABLE1), "",
        "## Table 2: ablations (auxiliary reward only, KL regularisation only)", "",
        *return_table(groups, ("aux_only", "kl_only"), PAPER_TABLE2), "",
        "## Scale-free measures and area under the learning curve", "",
        scale_free, "",
        *scale_free_table(groups), "",
        "## Runs", "",
        throughput, "",
        *runs_table(groups),
    ]
    sweeps = sorted({g.method for g in groups.values() if res.is_sweep_block(g.method)},
                    key=res.method_order)
    notes = [f"- {', '.join(sweeps)}: blocks of a sweep of Eq. 3's beta (retrain.kl_betas), in "
             "the scale-free table only"] if sweeps else []
    notes += [f"- {g.env}/{g.method} mixes configs (values in the Runs table's order): "
              + "; ".join(diff)
              for g in groups.values() if (diff := g.config_differences())]
    notes += [f"- {g.env}/{g.method}: seeds end at different env steps "
              f"({', '.join(f'{x:.0f}' for x in sorted(set(g.finals('env_steps'))))})"
              for g in groups.values() if len(set(g.finals("env_steps"))) > 1]
    notes += [f"- {g.env}/{g.method}: {', '.join(str(r.path) for r in twins)} ran the same "
              f"seeds (--seed {twins[0].config.get('seed')}, --num-seeds "
              f"{twins[0].config.get('num_seeds')}); each counts as separate seeds here"
              for g in groups.values() for twins in _same_seed_runs(g)]
    notes += [f"- skipped {r.path}: phase {r.phase}, not a retraining run" for r in skipped]
    if notes:
        out += ["", "## Notes", "", *notes]
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=pathlib.Path, help="run directories")
    p.add_argument("--out", type=pathlib.Path, default=None, help="also write the Markdown here")
    p.add_argument("--until", type=float, default=None, metavar="ENV_STEPS",
                   help="score each seed on its evaluations up to this many env steps")
    a = p.parse_args(argv)
    try:
        groups, skipped = res.load_groups(a.runs, a.until)
        text = render(groups, skipped)
    except res.RunDirError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(text, end="")
    if a.out is not None:
        a.out.write_text(text)
        print(f"wrote {a.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
