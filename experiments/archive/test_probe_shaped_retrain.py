"""probe_shaped_retrain.py's tables (--table, --seed-table) on synthetic JSON files. Outside the
default test run with the rest of the archive: `python -m pytest experiments/archive`.

Expected figures are computed here with numpy from the values written, never taken from the
script. Importing the script traces nothing, so this compiles no JAX.
"""

from __future__ import annotations

import json
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import probe_shaped_retrain as probe

NORMAL = 3000.0


def fake_run(method: str, seed: int, ret: float, pretrained: str | None = "shipped",
             aux_alpha: float | None = None) -> dict:
    chunks = [{"env_steps": 1000.0 * (k + 1), "eval/return": ret, "eval/returned_fraction": 0.0,
               "train/episodes": 10.0, "train/returned_fraction": 0.1 * k} for k in range(3)]
    if method == "srlar":
        for k, c in enumerate(chunks):
            c["retrain/aux_reward"] = 0.01 * (k + 1)
    r = {"env": "hopper", "shaping": 0.0, "method": method, "seed": seed, "wall_s": 1.0,
         "chunks": chunks, "pi_pre_normal_return": NORMAL, "config": {"seed": seed},
         "score": {"pi_pre": {}, "retrained": {"return_mean": ret, "return_std": 0.0,
                                               "returned_fraction": 0.5,
                                               "ratio_to_pi_pre_normal_return": ret / NORMAL}}}
    if pretrained is not None:  # files written before --pretrained came have no key
        r["pretrained"] = pretrained
    if aux_alpha is not None:  # nor, before --aux-alpha, this one
        r["aux_alpha"] = aux_alpha
    return r


def write(tmp_path: pathlib.Path, name: str, runs: list[dict]) -> str:
    path = tmp_path / name
    path.write_text(json.dumps({"runs": runs}))
    return str(path)


def cells(line: str) -> list[str]:
    assert line.startswith("|") and line.endswith("|"), line
    return [c.strip() for c in line[1:-1].split("|")]


def check_shape(text: str) -> list[list[str]]:
    """Every row has the header's number of columns; returns the rows' cells, header first."""
    rows = [cells(line) for line in text.splitlines()]
    assert all(len(r) == len(rows[0]) for r in rows), text
    return [rows[0]] + rows[2:]


def test_old_files_get_no_extra_columns(tmp_path):
    """Runs from before --pretrained and --aux-alpha, or with their defaults, add no column."""
    f = write(tmp_path, "a.json", [fake_run("sac", 0, 100.0, pretrained=None),
                                   fake_run("srlar", 0, 0.0, aux_alpha=probe.DEFAULT_AUX_ALPHA)])
    for text in (probe.table([f]), probe.seed_table([f])):
        header = check_shape(text)[0]
        assert "pi_pre" not in header and "aux_alpha" not in header


@pytest.mark.parametrize("make", ["table", "seed_table"])
def test_changed_source_and_alpha_get_columns(tmp_path, make):
    a = write(tmp_path, "a.json", [fake_run("srlar", 0, 0.0)])
    b = write(tmp_path, "b.json", [fake_run("srlar", 0, 50.0, aux_alpha=10.0),
                                   fake_run("srlar", 1, 70.0, pretrained="runs/x/pretrained",
                                            aux_alpha=10.0)])
    rows = check_shape(getattr(probe, make)([a, b]))
    header = rows[0]
    assert header[-2:] == ["pi_pre", "aux_alpha"]
    assert [r[-2:] for r in rows[1:]] == [["shipped", "1"], ["shipped", "10"],
                                          ["runs/x/pretrained", "10"]]


def test_seed_table_groups_and_statistics(tmp_path):
    """Seeds of one (env, shaping, method, pi_pre, alpha) pool; a different alpha does not."""
    scores = [120.0, 40.0, 95.0]
    f = write(tmp_path, "a.json", [fake_run("sac", s, x) for s, x in enumerate(scores)]
              + [fake_run("sac", 0, 500.0, aux_alpha=10.0)])
    rows = check_shape(probe.seed_table([f]))
    head = rows[0]
    pooled, other = (dict(zip(head, r)) for r in rows[1:])
    x = np.array(scores)
    assert pooled["seeds"] == "0, 1, 2"
    assert pooled["mean +- std"] == f"{x.mean():.0f} +- {x.std():.0f}"
    assert pooled["ratio to pi_pre's normal-env return, mean"] == f"{x.mean() / NORMAL:.2f}"
    assert other["scores"] == "500" and other["aux_alpha"] == "10"


def test_table_rows(tmp_path):
    f = write(tmp_path, "a.json", [fake_run("srlar", 3, 1234.0)])
    head, row = check_shape(probe.table([f]))
    r = dict(zip(head, row))
    assert r["seed"] == "3"
    assert r["training episodes returned, per chunk"] == "0%, 10%, 20%"
    assert r["r_aux per step, first -> last chunk"] == "0.010 -> 0.030"
    assert r["score: return"] == "1234 +- 0"
    assert r["ratio to pi_pre's normal-env return"] == f"{1234.0 / NORMAL:.2f}"
