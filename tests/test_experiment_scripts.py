"""Experiment scripts end to end on the CPU at tiny sizes: the profiling scripts write what
they claim (structure only: CPU timings mean nothing, and benchmarks are not timed tests), and
the paper-runs queue picks up where the last call stopped."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))  # paper_runs, as test_experiment_reports does


def _run(script, *args, timeout=900, env=None):
    return subprocess.run([sys.executable, str(ROOT / "experiments" / script), *args],
                          capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env)


@pytest.mark.slow  # 5-12 min on a 2-core CPU: `pytest -m slow`
def test_profile_step_times_every_stage_of_each_variant(tmp_path):
    out = tmp_path / "profile.json"
    p = _run("profile_step.py", "--env", "hopper", "--size", "demo", "--variants", "kl_only",
             "srlar", "--iterations", "4", "--repeats", "1", "--loop", "2", "--out", str(out))
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(out.read_text())
    assert set(res["variants"]) == {"kl_only", "srlar"}
    for v in res["variants"].values():
        assert all(v["ms"][s] > 0 for s in ("collect", "store", "sample", "update"))
        assert abs(sum(v["share_of_stage_sum"].values()) - 1) < 1e-3
    e = res["encoder_and_aux"]
    srlar, kl = res["variants"]["srlar"]["ms"], res["variants"]["kl_only"]["ms"]
    assert abs(e["update_ms"] - (srlar["update"] - kl["update"])) < 1e-2
    assert "| srlar |" in res["table"]


@pytest.mark.slow  # 5-12 min on a 2-core CPU: `pytest -m slow`
def test_compile_bench_times_each_program(tmp_path):
    out = tmp_path / "compile.json"
    p = _run("bench_compile.py", "--env", "hopper", "--size", "demo", "--variants", "train_sac",
             "--out", str(out))
    assert p.returncode == 0, p.stderr[-3000:]
    (row,) = json.loads(out.read_text())["rows"]
    assert row["variant"] == "train_sac" and row["phase"] == "train"
    assert all(row[k] > 0 for k in ("init_s", "chunk_s", "train_chunk_s", "evaluate_s"))
    assert abs(row["chunk_minus_evaluate_s"] - (row["chunk_s"] - row["evaluate_s"])) < 1e-9


def test_encoder_step_bench_agrees_with_the_pair_loss(tmp_path):
    out = tmp_path / "enc.json"
    p = _run("bench_encoder_step.py", "--batch", "64", "--repeats", "2", "--out", str(out))
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["max_abs_difference"] < 1e-4 and res["now_ms"] > 0 and res["before_ms"] > 0


def test_paper_runs_queue_continues_where_the_last_call_stopped(tmp_path):
    import os
    import tarfile

    root, out = tmp_path / "runs", tmp_path / "out"
    env = {**os.environ, "OUT": str(out)}
    # Tiny jobs (the flags after "--" go to every job): the queue's logic, not the runs, is
    # under test. Two chunks each; the shipped pi_pre fixes the networks at 256x256.
    tiny = ["--", "--num-envs", "4", "--min-replay-size", "64", "--episode-length", "30",
            "--num-eval-envs", "2", "--batch-size", "32", "--total-env-steps", "448",
            "--num-evals", "2"]
    base = ["--tasks", "hopper", "--methods", "sac", "kl_only", "--size", "demo", "--root",
            str(root)]
    # A 1 s budget: the first job runs one chunk and stops at its time limit; the second is
    # not started. Exit 3: jobs remain.
    p = _run("paper_runs.py", *base, "--budget", "1", "--min-seconds", "0", *tiny, env=env)
    assert p.returncode == 3, p.stdout + p.stderr
    status = json.loads((root / "status.json").read_text())
    assert status["retrain-hopper-sac"] == "started"
    assert status["retrain-hopper-kl_only"].startswith("new: not continued")
    first = json.loads((root / "retrain-hopper-sac" / "summary.json").read_text())
    assert first["stopped_by_time_limit"] and first["chunks_completed"] < 2
    # The next call resumes the first job and runs the second: the queue is done.
    p = _run("paper_runs.py", *base, "--budget", "900", *tiny, env=env)
    assert p.returncode == 0, p.stdout + p.stderr
    assert json.loads((root / "status.json").read_text()) == {
        "retrain-hopper-sac": "done", "retrain-hopper-kl_only": "done"}
    done = json.loads((root / "retrain-hopper-sac" / "summary.json").read_text())
    assert not done["stopped_by_time_limit"]
    assert done["chunks_completed"] > first["chunks_completed"]
    assert "== retrain-hopper-sac (continued" in p.stdout
    assert "== retrain-hopper-kl_only (started" in p.stdout
    with tarfile.open(out / "retrain-hopper-sac.tar.gz") as tar:
        names = tar.getnames()
    assert "retrain-hopper-sac/metrics.csv" in names
    assert not any("checkpoints" in n for n in names)
    # A third call finds nothing to do.
    p = _run("paper_runs.py", *base, "--budget", "900", *tiny, env=env)
    assert p.returncode == 0 and "==" not in p.stdout


def test_paper_runs_jobs_train_pi_pre_only_when_asked():
    import paper_runs

    shipped = paper_runs.jobs(["hopper"], ["srlar", "sero"], "shipped")
    assert [(j["name"], j["pre"]) for j in shipped] == [
        ("retrain-hopper-srlar", None), ("retrain-hopper-sero", None)]
    trained = paper_runs.jobs(["hopper"], ["srlar", "sero"], "train")
    assert [(j["name"], j.get("pre")) for j in trained] == [
        ("train-hopper", None), ("train-hopper-sero", None),
        ("retrain-hopper-srlar", "train-hopper"), ("retrain-hopper-sero", "train-hopper-sero")]
    assert trained[1]["args"][-2:] == ["--retrain.method", "sero"]
    # Without sero there is no SeRO training phase to wait for.
    assert [j["name"] for j in paper_runs.jobs(["ant"], ["sac"], "train")] == [
        "train-ant", "retrain-ant-sac"]
