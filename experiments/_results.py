"""Loading retraining run directories for the report scripts (paper_tables.py, figure5.py).

A run directory written by `python -m srlar_jax.train` holds `config.json` ({"config": the
full Config, "git_revision", "device_kind", ...}), `metrics.csv` (one row per chunk and seed)
and, once the program ended, `summary.json`. Runs are grouped by (task, retraining method);
a group may span several directories, and every (directory, seed index) is one seed.
Only numpy, the standard library and srlar_jax.methods (plain Python) are used, no JAX: the
reports run wherever the package is installed (`pip install -e .`) or on PYTHONPATH. The
blocks of a run that sweeps Eq. 3's beta (retrain.kl_betas) are methods of their own here,
labelled "srlar beta 0.01" (`srlar_jax.methods.block_labels`).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import pathlib
from typing import Any

import numpy as np

from srlar_jax import methods as method_table  # plain Python, no JAX

TASKS = ("ant", "halfcheetah", "walker2d", "hopper")
"""Row order of the paper's tables."""
METHODS = ("srlar", "sero", "sac", "aux_only", "kl_only")
METHOD_LABELS = {"srlar": "SRL-AR", "sero": "SeRO", "sac": "SAC",
                 "aux_only": "Auxiliary Reward", "kl_only": "Regularization"}


def method_label(name: str) -> str:
    """A method's (or a beta sweep's block's) name in the tables: "SRL-AR", "SRL-AR beta 0.01"."""
    base, beta = method_table.label_parts(name)
    return METHOD_LABELS.get(base, base) + (f" beta {beta}" if beta else "")


def is_sweep_block(name: str) -> bool:
    """Whether `name` is a block of a sweep of Eq. 3's beta ("srlar beta 0.01")."""
    return bool(method_table.label_parts(name)[1])


def method_order(name: str) -> tuple[int, str]:
    """Sort key: the paper's method order (METHODS), a sweep's blocks after their method's."""
    base = method_table.label_parts(name)[0]
    return (METHODS.index(base) if base in METHODS else len(METHODS), name)


DDOF = 0
"""Degrees of freedom of every std over seeds (0: the population std, numpy's default)."""

RETURN = "eval/return"
"""The score: mean return of the deterministic eval episodes, reward zeroed in OOD states."""


class RunDirError(ValueError):
    """A run directory that cannot be read; the message names the directory."""


@dataclasses.dataclass(frozen=True)
class Seed:
    """One seed of one run: its metrics rows in chunk order (numeric columns only)."""

    run_dir: pathlib.Path
    index: int
    rows: tuple[dict[str, float], ...]

    @property
    def label(self) -> str:
        return f"{self.run_dir}#{self.index}"

    def last(self, key: str) -> float:
        """The key in the seed's last evaluation row (nan when that row lacks it)."""
        return self.rows[-1].get(key, float("nan"))

    def column(self, key: str) -> np.ndarray:
        return np.array([r.get(key, np.nan) for r in self.rows], dtype=float)


@dataclasses.dataclass(frozen=True)
class Run:
    """One run directory: its config.json, summary.json (None if absent) and seeds."""

    path: pathlib.Path
    meta: dict[str, Any]
    summary: dict[str, Any] | None
    seeds: tuple[Seed, ...]
    of_method: str | None = None  # one method's block of a run with retrain.methods
    program_seeds: int | None = None  # then: the seeds of the whole program, every method's

    @property
    def config(self) -> dict[str, Any]:
        return self.meta["config"]

    @property
    def env(self) -> str:
        return self.config["env"]

    @property
    def method(self) -> str:
        return self.of_method or self.config["retrain"]["method"]

    def by_method(self) -> list["Run"]:
        """A run with retrain.methods (several methods in one program, a block of seeds each)
        as one Run per method; a run of one method as itself."""
        r = self.config["retrain"]
        methods = r.get("methods") or []
        if not methods or self.of_method:
            return [self]
        block = self.config["num_seeds"] // len(methods)
        labels = method_table.block_labels(methods, r.get("kl_betas"))
        return [dataclasses.replace(self, of_method=m, program_seeds=len(self.seeds), seeds=tuple(
            s for s in self.seeds if s.index // block == j)) for j, m in enumerate(labels)]

    @property
    def phase(self) -> str:
        return self.config.get("phase", "recover")


def _read_json(path: pathlib.Path, run_dir: pathlib.Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise RunDirError(f"run directory {run_dir}: cannot read {path.name}: {e}") from e


def _number(text: str | None) -> float | None:
    try:
        return float(text)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None


def load_run(path: str | pathlib.Path) -> Run:
    """Reads a run directory; raises RunDirError (naming it) when a file is missing or bad."""
    run_dir = pathlib.Path(path)
    if not run_dir.is_dir():
        raise RunDirError(f"run directory {run_dir}: not a directory")
    for name in ("config.json", "metrics.csv"):
        if not (run_dir / name).is_file():
            raise RunDirError(f"run directory {run_dir}: no {name} (not a finished or "
                              f"started run of python -m srlar_jax.train?)")
    meta = _read_json(run_dir / "config.json", run_dir)
    cfg = meta.get("config")
    if not isinstance(cfg, dict) or "env" not in cfg or "method" not in cfg.get("retrain", {}):
        raise RunDirError(f"run directory {run_dir}: config.json lacks config.env or "
                          f"config.retrain.method")
    summary_path = run_dir / "summary.json"
    summary = _read_json(summary_path, run_dir) if summary_path.is_file() else None

    by_seed: dict[int, dict[int, dict[str, float]]] = {}
    with open(run_dir / "metrics.csv", newline="") as f:
        for raw in csv.DictReader(f):
            row = {k: v for k, v in ((k, _number(t)) for k, t in raw.items()) if v is not None}
            if "seed" not in row or "chunk" not in row or "env_steps" not in row:
                raise RunDirError(f"run directory {run_dir}: metrics.csv row without "
                                  f"chunk, seed or env_steps")
            # keyed by chunk: a chunk written twice (a resumed run) keeps its last row
            by_seed.setdefault(int(row["seed"]), {})[int(row["chunk"])] = row
    if not by_seed:
        raise RunDirError(f"run directory {run_dir}: metrics.csv has no rows")
    seeds = tuple(Seed(run_dir, s, tuple(rows[c] for c in sorted(rows)))
                  for s, rows in sorted(by_seed.items()))
    return Run(run_dir, meta, summary, seeds)


@dataclasses.dataclass(frozen=True)
class Group:
    """The runs of one (task, method): all their seeds together."""

    env: str
    method: str
    runs: tuple[Run, ...]

    @property
    def seeds(self) -> tuple[Seed, ...]:
        return tuple(s for r in self.runs for s in r.seeds)

    def finals(self, key: str) -> np.ndarray:
        """The key in each seed's last evaluation row."""
        return np.array([s.last(key) for s in self.seeds], dtype=float)

    def last_mean(self, key: str, n: int) -> np.ndarray:
        """The mean of the key over each seed's last `n` evaluation rows (all, if fewer)."""
        return np.array([np.mean(s.column(key)[-n:]) for s in self.seeds], dtype=float)

    def aligned(self, key: str = RETURN) -> tuple[np.ndarray, np.ndarray]:
        """(env steps, values[seed, step]) on the env steps every seed has evaluated at: the
        common prefix when a seed stopped early. Both empty when the seeds share none (runs of
        different sizes in one group)."""
        common = set.intersection(*(set(s.column("env_steps").tolist()) for s in self.seeds))
        steps = np.array(sorted(common), dtype=float)
        values = np.array([[dict(zip(s.column("env_steps").tolist(), s.column(key).tolist()))[x]
                            for x in steps] for s in self.seeds], dtype=float)
        return steps, values.reshape(len(self.seeds), len(steps))

    def config_differences(self) -> list[str]:
        """The config fields (seed and num_seeds excepted) whose values differ between the group's runs."""
        flat = [_flatten(r.config) for r in self.runs]
        keys = sorted(set().union(*flat) - {"seed", "num_seeds"})
        out = []
        for k in keys:
            vals = [json.dumps(f.get(k, "(absent)")) for f in flat]
            if len(set(vals)) > 1:
                out.append(f"{k}: " + " / ".join(vals))
        return out


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def group_runs(runs: list[Run]) -> dict[tuple[str, str], Group]:
    """Groups recovery-phase runs by (env, method), in the order the runs were given."""
    groups: dict[tuple[str, str], list[Run]] = {}
    for r in (one for run in runs for one in run.by_method()):
        groups.setdefault((r.env, r.method), []).append(r)
    return {k: Group(k[0], k[1], tuple(v)) for k, v in groups.items()}


def load_groups(paths: list[str | pathlib.Path], until: float | None = None
                ) -> tuple[dict[tuple[str, str], Group], list[Run]]:
    """Loads and groups the recovery-phase runs; also returns the training-phase runs skipped.
    `until`: keep each seed's evaluation rows up to this many env steps only."""
    runs = [load_run(p) for p in paths]
    if until is not None:
        runs = [dataclasses.replace(r, seeds=tuple(
            dataclasses.replace(s, rows=tuple(row for row in s.rows if row["env_steps"] <= until))
            for s in r.seeds)) for r in runs]
    return (group_runs([r for r in runs if r.phase == "recover"]),
            [r for r in runs if r.phase != "recover"])


def mean_std(values: np.ndarray) -> tuple[float, float]:
    """Mean and std (ddof=DDOF) over seeds."""
    v = np.asarray(values, dtype=float)
    return float(np.mean(v)), float(np.std(v, ddof=DDOF))


def normalised_auc(steps: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Area under each row's curve over env steps (trapezoid), divided by the span: the mean
    of the curve over env steps. With one evaluation, that evaluation's value."""
    steps, values = np.asarray(steps, dtype=float), np.atleast_2d(values)
    if len(steps) < 2:
        return values[:, 0].astype(float)
    widths = np.diff(steps)
    area = np.sum(widths * (values[:, 1:] + values[:, :-1]) / 2, axis=1)
    return area / (steps[-1] - steps[0])


def chunk_seconds(run: Run) -> np.ndarray:
    """Seconds of each chunk (all seeds of a run step together); empty when not recorded."""
    col = run.seeds[0].column("chunk_seconds")
    return col[np.isfinite(col)]


def env_steps_per_second(run: Run) -> float | None:
    """Env steps per second of the run, all its seeds together (for one method of a
    retrain.methods run, the whole program's), from metrics.csv: the env steps after the first
    chunk over those chunks' seconds (the first chunk's env steps include the replay
    prefill). None when fewer than two chunks or no chunk_seconds."""
    steps, secs = run.seeds[0].column("env_steps"), run.seeds[0].column("chunk_seconds")
    if len(steps) < 2 or not np.all(np.isfinite(secs[1:])) or np.sum(secs[1:]) <= 0:
        return None
    seeds = run.program_seeds or len(run.seeds)  # a methods run's block: the whole program's
    return float((steps[-1] - steps[0]) * seeds / np.sum(secs[1:]))
