"""experiments/paper_tables.py and experiments/figure5.py on synthetic run directories.

Two tasks x three methods (srlar, sero, sac) with 2-3 seeds each; ant/srlar spans two run
directories, the second stopped early. Expected numbers are computed here with numpy from
the values written, never taken from the scripts. No JAX is imported.
"""

from __future__ import annotations

import csv
import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import _results
import figure5
import paper_tables

PRETRAINED_RETURN = 2000.0
CHUNK_SECONDS = 2.0
COLUMNS = ["chunk", "seed", "wall_time", "chunk_seconds", "env_steps", "eval/return",
           "eval/return_std", "eval/returned_fraction", "eval/steps_to_return",
           "eval/return_ratio_to_pretrained", "sac/alpha"]


def env_steps(chunks: int) -> list[float]:
    """The first chunk's env steps include a prefill of 1000; then 500 per chunk."""
    return [1000.0 + 500.0 * (k + 1) for k in range(chunks)]


def write_run(path: pathlib.Path, env: str, method: str, returns: np.ndarray,
              returned: np.ndarray, base_seed: int = 0, stopped: bool = False) -> pathlib.Path:
    """A run directory as the trainer writes it; returns[seed, chunk], returned[seed, chunk]."""
    n_seeds, chunks = returns.shape
    path.mkdir(parents=True)
    cfg = {"env": env, "phase": "recover", "seed": base_seed, "num_seeds": n_seeds,
           "num_envs": 4, "total_env_steps": 1000 + 500 * 6, "retrain": {"method": method}}
    meta = {"config": cfg, "command": f"python -m srlar_jax.train --env {env}",
            "git_revision": "abc1234", "device_kind": "NVIDIA H100 80GB HBM3"}
    (path / "config.json").write_text(json.dumps(meta))
    with open(path / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        for c, steps in enumerate(env_steps(chunks)):
            for s in range(n_seeds):
                ret = float(returns[s, c])
                w.writerow({"chunk": c + 1, "seed": s, "wall_time": 10 + CHUNK_SECONDS * (c + 1),
                            "chunk_seconds": CHUNK_SECONDS, "env_steps": steps,
                            "eval/return": ret, "eval/return_std": 5.0 + s,
                            "eval/returned_fraction": float(returned[s, c]),
                            "eval/steps_to_return": 100.0 + 10 * s + c if returned[s, c] > 0 else 0.0,
                            "eval/return_ratio_to_pretrained": ret / PRETRAINED_RETURN,
                            "sac/alpha": 0.1})
    (path / "summary.json").write_text(json.dumps({
        "device_kind": "NVIDIA H100 80GB HBM3", "git_revision": "abc1234", "env": env,
        "total_seconds": 42.5, "stopped_by_time_limit": stopped, "num_seeds": n_seeds}))
    return path


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict:
    """The synthetic run dirs and the per-group arrays written into them."""
    root = tmp_path_factory.mktemp("runs")
    rng = np.random.default_rng(0)
    data: dict[tuple[str, str], dict] = {}
    dirs: list[pathlib.Path] = []
    for env in ("ant", "hopper"):
        for method, n_seeds in (("srlar", 2), ("sero", 3), ("sac", 2)):
            returns = np.round(rng.uniform(0, 3000, size=(n_seeds, 6)), 3)
            returned = np.round(rng.uniform(0.1, 1.0, size=(n_seeds, 6)), 4)
            if method == "sac":
                returned[0] = 0.0  # seed 0 never returns: excluded from steps to return
            dirs.append(write_run(root / f"{env}-{method}", env, method, returns, returned))
            data[(env, method)] = {"returns": list(returns), "returned": list(returned),
                                   "steps": [env_steps(6)] * n_seeds,
                                   "index": list(range(n_seeds))}
    # ant/srlar: a second directory with one more seed, stopped after 4 of 6 chunks
    extra_ret = np.round(rng.uniform(0, 3000, size=(1, 4)), 3)
    extra_frac = np.full((1, 4), 0.5)
    dirs.append(write_run(root / "ant-srlar-seed7", "ant", "srlar", extra_ret, extra_frac,
                          base_seed=7, stopped=True))
    d = data[("ant", "srlar")]
    d["returns"].append(extra_ret[0])
    d["returned"].append(extra_frac[0])
    d["steps"].append(env_steps(4))
    d["index"].append(0)  # its seed index within its own directory
    return {"root": root, "dirs": dirs, "data": data}


def expected_cell(values, digits: int = 2) -> str:
    v = np.asarray(values, dtype=float)
    if len(v) == 1:
        return f"{v[0]:.{digits}f} (n=1)"
    return f"{np.mean(v):.{digits}f} ± {np.std(v, ddof=0):.{digits}f} (n={len(v)})"


def table_rows(text: str, heading: str) -> list[list[str]]:
    """The data rows (cells) of the first Markdown table after the heading line."""
    lines = text[text.index(heading):].splitlines()[1:]
    start = next(i for i, ln in enumerate(lines) if ln.startswith("|"))
    rows = []
    for ln in lines[start + 2:]:
        if not ln.startswith("|"):
            break
        rows.append([c.strip() for c in ln.strip("|").split("|")])
    return rows


def test_table1_means_stds_and_not_run(runs):
    groups, skipped = _results.load_groups(runs["dirs"])
    assert not skipped
    assert len(groups[("ant", "srlar")].seeds) == 3
    text = paper_tables.render(groups, skipped)
    rows = {r[0]: r for r in table_rows(text, "## Table 1")}
    assert list(rows) == ["Ant", "HalfCheetah", "Walker2d", "Hopper"]
    for task, label in (("ant", "Ant"), ("hopper", "Hopper")):
        for col, method in enumerate(("srlar", "sero", "sac"), start=1):
            finals = [r[-1] for r in runs["data"][(task, method)]["returns"]]
            assert rows[label][col] == expected_cell(finals)
    assert rows["HalfCheetah"][1:4] == ["not run"] * 3
    assert rows["Walker2d"][1:4] == ["not run"] * 3
    # the paper's numbers sit beside ours, labelled
    assert rows["Ant"][4:] == ["5862.46 ± 802.36", "5479.12 ± 877.46", "151.37 ± 97.14"]
    assert "(paper, gym-MuJoCo reward scale)" in text
    assert "ddof=0" in text
    # Table 2: no ablation run at all
    t2 = table_rows(text, "## Table 2")
    assert all(r[1:3] == ["not run", "not run"] for r in t2)
    assert t2[0][3:] == ["4367.59 ± 753.47", "2479.23 ± 865.52"]


def test_scale_free_table_and_auc(runs):
    groups, skipped = _results.load_groups(runs["dirs"])
    rows = {(r[0], r[1]): r for r in table_rows(paper_tables.render(groups, skipped),
                                                 "## Scale-free")}
    assert rows[("Ant", "Auxiliary Reward")][2] == "not run"
    for (task, label) in (("ant", "Ant"), ("hopper", "Hopper")):
        for method, mlabel in (("srlar", "SRL-AR"), ("sero", "SeRO"), ("sac", "SAC")):
            d = runs["data"][(task, method)]
            row = rows[(label, mlabel)]
            n = min(len(s) for s in d["steps"])  # the common prefix of env steps
            x = np.asarray(d["steps"][0][:n])
            ys = np.array([r[:n] for r in d["returns"]])
            auc = [np.sum(np.diff(x) * (y[1:] + y[:-1]) / 2) / (x[-1] - x[0]) for y in ys]
            finals = np.array([r[-1] for r in d["returns"]])
            fracs = np.array([r[-1] for r in d["returned"]])
            assert row[2] == str(len(finals))
            assert row[3] == expected_cell(finals)
            assert row[4] == expected_cell(auc)
            assert row[5] == f"{x[0]:.0f}–{x[-1]:.0f} ({n} evals)"
            assert row[6] == expected_cell(finals / PRETRAINED_RETURN, 3)
            last3 = np.array([np.mean(r[-3:]) for r in d["returns"]]) / PRETRAINED_RETURN
            assert row[7] == expected_cell(last3, 3)
            assert row[8] == expected_cell(fracs, 3)
            # steps to return: only seeds with a returned episode at their last evaluation
            stt = [100.0 + 10 * d["index"][s] + (len(d["steps"][s]) - 1)
                   for s in range(len(finals)) if fracs[s] > 0]
            assert row[9] == expected_cell(stt, 1)


def test_until_scores_each_seed_on_its_evaluations_up_to_those_env_steps(runs):
    groups, skipped = _results.load_groups(runs["dirs"], until=2500.0)
    rows = {(r[0], r[1]): r for r in table_rows(paper_tables.render(groups, skipped),
                                                 "## Scale-free")}
    d = runs["data"][("hopper", "sero")]  # env steps 1500, 2000, 2500 of 6 chunks kept
    x = np.asarray(env_steps(3))
    ys = np.array([r[:3] for r in d["returns"]])
    row = rows[("Hopper", "SeRO")]
    assert row[3] == expected_cell(ys[:, -1])
    assert row[4] == expected_cell([np.sum(np.diff(x) * (y[1:] + y[:-1]) / 2) / (x[-1] - x[0])
                                    for y in ys])
    assert row[5] == f"{x[0]:.0f}–{x[-1]:.0f} (3 evals)"
    assert row[7] == expected_cell(ys.mean(axis=1) / PRETRAINED_RETURN, 3)


def test_runs_table_provenance(runs):
    groups, skipped = _results.load_groups(runs["dirs"])
    text = paper_tables.render(groups, skipped)
    rows = {r[2]: r for r in table_rows(text, "## Runs")}
    stopped = rows[str(runs["root"] / "ant-srlar-seed7")]
    assert stopped[3:] == ["1", "3000", "NVIDIA H100 80GB HBM3", f"{4 * CHUNK_SECONDS:.1f}",
                           "42.5", f"{500 * 3 * 1 / (3 * CHUNK_SECONDS):.0f}", "True", "abc1234"]
    full = rows[str(runs["root"] / "hopper-sero")]
    assert full[4] == "4000" and full[8] == f"{500 * 5 * 3 / (5 * CHUNK_SECONDS):.0f}"
    assert "ant/srlar: seeds end at different env steps (3000, 4000)" in text
    assert "ran the same seeds" not in text  # ant/srlar's two dirs: --seed 0 and --seed 7


def test_aligned_cuts_to_common_prefix(runs):
    groups, _ = _results.load_groups(runs["dirs"])
    steps, values = groups[("ant", "srlar")].aligned()
    assert steps.tolist() == env_steps(4)
    expected = np.array([r[:4] for r in runs["data"][("ant", "srlar")]["returns"]])
    np.testing.assert_array_equal(values, expected)


def test_missing_metrics_names_the_directory(tmp_path, runs):
    bad = tmp_path / "half-written-run"
    bad.mkdir()
    (bad / "config.json").write_text(json.dumps({"config": {"env": "ant",
                                                            "retrain": {"method": "sac"}}}))
    with pytest.raises(_results.RunDirError, match="half-written-run.*metrics.csv"):
        _results.load_run(bad)
    for script in ("paper_tables.py", "figure5.py"):
        p = subprocess.run([sys.executable, str(ROOT / "experiments" / script),
                            str(runs["dirs"][0]), str(bad), "--out", str(tmp_path / "x")],
                           capture_output=True, text=True, cwd=ROOT, check=False)
        assert p.returncode == 2, p.stderr
        assert str(bad) in p.stderr and "metrics.csv" in p.stderr


def test_tables_command_line(tmp_path, runs):
    out = tmp_path / "tables.md"
    p = subprocess.run([sys.executable, str(ROOT / "experiments" / "paper_tables.py"),
                        *map(str, runs["dirs"]), "--out", str(out)],
                       capture_output=True, text=True, cwd=ROOT, check=False)
    assert p.returncode == 0, p.stderr
    assert out.read_text() == p.stdout
    finals = [r[-1] for r in runs["data"][("hopper", "sero")]["returns"]]
    assert expected_cell(finals) in p.stdout


def test_figure5_png(tmp_path, runs):
    import matplotlib.image

    groups, _ = _results.load_groups(runs["dirs"])
    _, mean, band, what = figure5.curve(groups[("hopper", "sac")])
    ys = np.array(runs["data"][("hopper", "sac")]["returns"])
    np.testing.assert_allclose(mean, ys.mean(axis=0))
    np.testing.assert_allclose(band, ys.std(axis=0, ddof=0))
    assert what == "± std over 2 seeds"

    out = tmp_path / "figure5.png"
    p = subprocess.run([sys.executable, str(ROOT / "experiments" / "figure5.py"),
                        *map(str, runs["dirs"]), "--out", str(out)],
                       capture_output=True, text=True, cwd=ROOT, check=False)
    assert p.returncode == 0, p.stderr
    assert out.stat().st_size > 20_000
    img = matplotlib.image.imread(out)
    assert img.shape[1] > img.shape[0] > 200  # two panels side by side
    assert img.std() > 0.05 and len(np.unique(img.reshape(-1, img.shape[-1]), axis=0)) > 50


def test_figure5_single_seed_band_is_episode_spread(tmp_path):
    run = write_run(tmp_path / "one", "walker2d", "kl_only", np.array([[1.0, 2.0, 3.0]]),
                    np.zeros((1, 3)))
    groups, _ = _results.load_groups([run])
    _, mean, band, what = figure5.curve(groups[("walker2d", "kl_only")])
    assert mean.tolist() == [1.0, 2.0, 3.0] and band.tolist() == [5.0, 5.0, 5.0]
    assert "1 seed" in what
    figure5.plot(groups, tmp_path / "one.png")
    assert (tmp_path / "one.png").stat().st_size > 10_000


def test_a_run_of_several_methods_is_grouped_by_each_seeds_method(tmp_path):
    # retrain.methods: one directory, a block of seeds per method; the reports group each
    # block under its method, as if each had been a run of its own.
    returns = np.array([[1.0] * 3, [2.0] * 3, [10.0] * 3, [20.0] * 3, [5.0] * 3, [7.0] * 3])
    path = write_run(tmp_path / "ant-methods", "ant", "srlar", returns, np.ones((6, 3)))
    meta = json.loads((path / "config.json").read_text())
    meta["config"]["retrain"]["methods"] = ["srlar", "sac", "kl_only"]
    (path / "config.json").write_text(json.dumps(meta))
    groups, _ = _results.load_groups([path])
    assert set(groups) == {("ant", "srlar"), ("ant", "sac"), ("ant", "kl_only")}
    for method, want in (("srlar", [1.0, 2.0]), ("sac", [10.0, 20.0]), ("kl_only", [5.0, 7.0])):
        np.testing.assert_array_equal(groups[("ant", method)].finals("eval/return"), want)
    # The program's throughput, all 6 seeds: 500 env steps a chunk over CHUNK_SECONDS.
    (srlar,) = groups[("ant", "srlar")].runs
    assert _results.env_steps_per_second(srlar) == pytest.approx(6 * 500 / CHUNK_SECONDS)


def test_a_beta_sweeps_blocks_are_methods_of_their_own_in_every_report(tmp_path):
    # retrain.kl_betas: srlar twice at two betas, then sac, one program. Each srlar block is a
    # group of its own, labelled with its beta, in the tables, the runs table and Figure 5.
    import figure5
    import paper_tables

    returns = np.array([[1.0] * 3, [2.0] * 3, [10.0] * 3, [20.0] * 3, [5.0] * 3, [7.0] * 3])
    path = write_run(tmp_path / "ant-sweep", "ant", "srlar", returns, np.ones((6, 3)))
    meta = json.loads((path / "config.json").read_text())
    meta["config"]["retrain"].update(methods=["srlar", "srlar", "sac"], kl_betas=[0.1, 0.01, 0])
    (path / "config.json").write_text(json.dumps(meta))
    groups, skipped = _results.load_groups([path])
    assert list(groups) == [("ant", "srlar beta 0.1"), ("ant", "srlar beta 0.01"), ("ant", "sac")]
    np.testing.assert_array_equal(groups[("ant", "srlar beta 0.01")].finals("eval/return"),
                                  [10.0, 20.0])
    text = paper_tables.render(groups, skipped)
    rows = [ln for ln in text.splitlines() if ln.startswith("| Ant | SRL-AR beta 0.01 | 2 |")]
    assert len(rows) == 1 and "15.00 ± 5.00 (n=2)" in rows[0]
    assert "| Ant | SRL-AR beta 0.1 | 2 | 1.50 ± 0.50 (n=2)" in text
    assert "| Ant | SRL-AR | not run |" in text  # no block at the default beta
    assert text.count(f"| Ant | SRL-AR beta 0.01 | {path} |") == 1  # the runs table
    assert "srlar beta 0.01, srlar beta 0.1: blocks of a sweep" in text
    assert figure5.plot(groups, tmp_path / "sweep.png") == []


def test_compare_by_updates_counts_updates_and_splits_method_blocks(tmp_path):
    import compare_by_updates

    rng = np.random.default_rng(3)
    returns = np.round(rng.uniform(0, 3000, size=(4, 3)), 3)
    run = write_run(tmp_path / "two-methods", "ant", "srlar", returns, np.ones((4, 3)))
    meta = json.loads((run / "config.json").read_text())
    meta["config"].update(num_envs=4, grad_updates_per_iteration=2, min_replay_size=998,
                          retrain={"method": "srlar", "methods": ["srlar", "sac"]})
    (run / "config.json").write_text(json.dumps(meta))
    got = compare_by_updates.rows(_results.load_run(run))
    assert [(r["method"], r["env_steps"]) for r in got] == [
        (m, s) for m in ("sac", "srlar") for s in env_steps(3)]
    for r in got:
        # warm-up: ceil(998 / 4) = 250 iterations of 4 env steps, no updates; then 2 an iteration
        assert r["updates"] == (r["env_steps"] - 1000) // 4 * 2
        block = slice(0, 2) if r["method"] == "srlar" else slice(2, 4)
        c = env_steps(3).index(r["env_steps"])
        assert r["ratio"] == pytest.approx(np.mean(returns[block, c]) / PRETRAINED_RETURN)
        assert r["above_half"] == int(np.sum(returns[block, c] / PRETRAINED_RETURN > 0.5))
    text = compare_by_updates.table(got)
    assert text.count("\n") == 2 + len(got) and "| SRL-AR | 4 envs x 2 updates | 0.2k |" in text
