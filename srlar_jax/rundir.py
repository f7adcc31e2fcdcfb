"""A run directory's rules: a new one, a resumed one (same config), its checkpoints and its
metrics rows.

`python -m srlar_jax.train` writes `config.json`, `metrics.csv`, `checkpoints/chunk_NNNNN`,
`policy/`, `pretrained/` and `summary.json` into it; `--resume DIR` continues it from its last
checkpoint. These functions check and prepare such a directory and keep its CSV consistent.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import pathlib
import re
import shutil

import jax
import numpy as np

from srlar_jax import checkpoint
from srlar_jax.config import Config


class RunDirError(ValueError):
    """A run directory that cannot be used as asked; the CLI prints it on one line and exits
    with status 2."""


def committed_checkpoints(ckpt_dir: pathlib.Path) -> list[pathlib.Path]:
    """The chunk checkpoints orbax finished writing, oldest first (an interrupted save leaves a
    temporary directory under another name, never a chunk_NNNNN one)."""
    if not ckpt_dir.is_dir():
        return []
    return sorted(p for p in ckpt_dir.iterdir()
                  if p.is_dir() and re.fullmatch(r"chunk_\d{5}", p.name))


def config_diff(saved: dict, current: dict, prefix: str = "") -> list[str]:
    """Dotted names of the fields where two asdict'ed configs differ (tuples == lists)."""
    out = []
    for k in sorted(set(saved) | set(current)):
        a, b = saved.get(k), current.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_diff(a, b, f"{prefix}{k}.")
        elif json.loads(json.dumps(a, default=str)) != json.loads(json.dumps(b, default=str)):
            out.append(f"{prefix}{k} ({a!r} in the run, {b!r} now)")
    return out


# Config fields of the device layout: a run may resume under another (its buffer re-laid out).
LAYOUT_FIELDS = ("devices", "seed_devices")


def saved_data_shards(run_dir: pathlib.Path) -> int:
    """The data shards (devices per seed group) of the run saved in `run_dir`."""
    saved = json.loads((run_dir / "config.json").read_text())["config"]
    return saved.get("devices", 1) // saved.get("seed_devices", 1)


def reshard_seeds(buffer, capacity: int, old: int, new: int):
    """`replay.reshard` of every seed's buffer (a seeds-batched BufferState, on the host)."""
    from srlar_jax import replay

    per_seed = [replay.reshard(jax.tree.map(lambda x, i=i: np.asarray(x)[i], buffer),
                               capacity, old, new)
                for i in range(np.asarray(buffer.size).shape[0])]
    return jax.tree.map(lambda *xs: np.stack(xs), *per_seed)


def is_complete(run_dir: pathlib.Path) -> bool:
    """Whether the run in `run_dir` finished: a summary.json not stopped by the time limit."""
    summary = pathlib.Path(run_dir) / "summary.json"
    return summary.exists() and not json.loads(summary.read_text()).get("stopped_by_time_limit")


def with_defaults(saved: dict, defaults: dict) -> dict:
    """`saved` (an asdict'ed config from a run's config.json) with the fields it lacks, ones
    added to Config after the run was made, at their defaults: a new field's default keeps
    the behaviour from before it existed, so such a run resumes."""
    out = dict(saved)
    for k, v in defaults.items():
        if k not in out:
            out[k] = v
        elif isinstance(v, dict) and isinstance(out[k], dict):
            out[k] = with_defaults(out[k], v)
    return out


def check_resume(run_dir: pathlib.Path, cfg: Config) -> None:
    """Refuses to resume `run_dir` with `cfg` where there is no run, the run is complete, or its
    config differs from `cfg` (except in LAYOUT_FIELDS)."""
    if not (run_dir / "config.json").exists():
        raise RunDirError(f"--resume {run_dir}: no run there (no config.json)")
    if is_complete(run_dir):
        raise RunDirError(f"--resume {run_dir}: the run is complete (summary.json exists)")
    saved = with_defaults(json.loads((run_dir / "config.json").read_text())["config"],
                          dataclasses.asdict(Config()))
    diff = config_diff({k: v for k, v in saved.items() if k not in LAYOUT_FIELDS},
                       {k: v for k, v in dataclasses.asdict(cfg).items()
                        if k not in LAYOUT_FIELDS})
    if diff:
        raise RunDirError(f"--resume {run_dir}: the config differs from the run's: "
                          + "; ".join(diff) + ". Leave out the flags that change it "
                          "(--resume DIR alone repeats the run's command)")


# Options of one call or machine, not of the run: a bare `--resume DIR` does not take them
# from the run.
PER_CALL_OPTIONS = ("--run-dir", "--overwrite", "--time-limit", "--resume", "--compile-cache",
                    "--coordinator", "--num-processes", "--process-id")


def _option_groups(argv: list[str]) -> list[list[str]]:
    """`argv` cut before each `--option`: [option, its values...] (words before any option: a
    group of their own)."""
    groups: list[list[str]] = []
    for a in argv:
        if a.startswith("--") or not groups:
            groups.append([a])
        else:
            groups[-1].append(a)
    return groups


def _option_name(word: str) -> str:
    return word.split("=", 1)[0].replace("_", "-")  # tyro takes --time_limit too


def resumed_argv(argv: list[str]) -> list[str]:
    """`argv` with the run's own arguments before it where it holds `--resume DIR` and DIR has
    a config.json: the command that started the run less PER_CALL_OPTIONS and less the options
    `argv` gives again, so that a bare `--resume DIR` continues the run and a flag given now
    wins (a config flag that differs is still refused by `check_resume`). Unchanged otherwise."""
    run_dir = None
    for i, a in enumerate(argv):
        if a == "--resume" and i + 1 < len(argv):
            run_dir = argv[i + 1]
        elif a.startswith("--resume="):
            run_dir = a.split("=", 1)[1]
    if run_dir is None or not (pathlib.Path(run_dir) / "config.json").is_file():
        return list(argv)
    try:
        meta = json.loads((pathlib.Path(run_dir) / "config.json").read_text())
    except ValueError:
        return list(argv)
    saved = meta.get("argv")
    if saved is None:  # runs from before config.json kept the argv: its words, joined by " "
        words = str(meta.get("command", "")).split()
        saved = words[3:] if words[:3] == ["python", "-m", "srlar_jax.train"] else []
    given = {_option_name(a) for a in argv if a.startswith("--")}
    kept = [a for group in _option_groups(list(saved))
            if _option_name(group[0]) not in PER_CALL_OPTIONS + tuple(given) for a in group]
    return kept + list(argv)


def check_new(path: pathlib.Path, overwrite: bool) -> None:
    """Refuses a non-empty run directory unless `overwrite`; changes nothing."""
    if path.exists() and not path.is_dir():
        raise RunDirError(f"run directory {path} is a file; choose another --run-dir")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise RunDirError(f"run directory {path} exists and is not empty; pass "
                          "--overwrite to replace it or choose another --run-dir")


def row_writer(f, resumed: pathlib.Path | None, first_row: dict) -> csv.DictWriter:
    """The metrics writer on `f`: a new CSV gets `first_row`'s columns and a header; a resumed
    one (`resumed`, its path) keeps the columns of its header, so rows of newer code leave out
    columns the run's older header lacks instead of shifting the others."""
    header = None
    if resumed is not None:
        with open(resumed, newline="") as old:
            header = next(csv.reader(old), None)
    writer = csv.DictWriter(f, fieldnames=header or list(first_row), restval="",
                            extrasaction="ignore")
    if not header:
        writer.writeheader()
    return writer


def keep_csv_rows(path: pathlib.Path, chunks: int) -> list[dict]:
    """Drops metrics rows of chunks after the checkpoint a resumed run continues from, and
    returns the rows kept (none where the run resumes from before its first checkpoint)."""
    if not path.exists():
        return []
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    kept = [r for r in rows if int(r["chunk"]) <= chunks]
    out = io.StringIO()
    if rows:
        w = csv.DictWriter(out, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(kept)
    checkpoint.write_text(path, out.getvalue())
    return kept


def prepare(path: pathlib.Path, overwrite: bool) -> None:
    """An empty run directory at `path` (`check_new` first: a non-empty one is replaced
    only with `overwrite`)."""
    check_new(path, overwrite)
    if path.exists() and any(path.iterdir()):
        shutil.rmtree(path)
    path.mkdir(parents=True, exist_ok=True)
