"""Experiment scripts end to end on the CPU at tiny sizes: the profiling scripts write what
they claim (structure only: CPU timings mean nothing, and benchmarks are not timed tests), and
the paper-runs queue picks up where the last call stopped."""

from __future__ import annotations

import dataclasses
import json
import pathlib
import subprocess
import sys
import time
import types

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))  # paper_runs, as test_experiment_reports does
sys.path.insert(0, str(ROOT / "experiments" / "benchmarks"))  # bench_compile, _args


def _run(script, *args, timeout=900, env=None):
    return subprocess.run([sys.executable, str(ROOT / "experiments" / script), *args],
                          capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env)


@pytest.mark.slow  # 5-12 min on a 2-core CPU: `pytest -m slow`
def test_profile_step_times_every_stage_of_each_variant(tmp_path):
    out = tmp_path / "profile.json"
    p = _run("benchmarks/profile_step.py", "--env", "hopper", "--size", "demo", "--variants", "kl_only",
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
    p = _run("benchmarks/bench_compile.py", "--env", "hopper", "--size", "demo", "--variants", "train_sac",
             "--out", str(out))
    assert p.returncode == 0, p.stderr[-3000:]
    (row,) = json.loads(out.read_text())["rows"]
    assert row["variant"] == "train_sac" and row["phase"] == "train"
    assert all(row[k] > 0 for k in ("init_s", "chunk_s", "train_chunk_s", "evaluate_s"))
    assert abs(row["chunk_minus_evaluate_s"] - (row["chunk_s"] - row["evaluate_s"])) < 1e-9


def test_encoder_step_bench_agrees_with_the_pair_loss(tmp_path):
    out = tmp_path / "enc.json"
    p = _run("benchmarks/bench_encoder_step.py", "--batch", "64", "--repeats", "2", "--out", str(out))
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["max_abs_difference"] < 1e-4 and res["now_ms"] > 0 and res["before_ms"] > 0


@pytest.mark.slow  # ~30 s on a 2-core CPU; the equality itself is test_train's
def test_riding_evaluation_bench_times_both_paths_and_compares_their_evaluations(tmp_path):
    out = tmp_path / "riding.json"
    p = _run("benchmarks/bench_riding_evaluation.py", "--train-args",
             "--env probe --phase train --size demo --num-seeds 2", "--chunks", "1",
             "--out", str(out))
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(out.read_text())
    assert len(res["seconds"]["A"]) == len(res["seconds"]["B"]) == 1
    assert res["ratio_riding_to_separate"] > 0 and res["num_seeds"] == 2
    # The same episodes of the same policy: equal up to the sums' rounding.
    assert max(res["max_abs_difference_of_the_evaluations"].values()) < 1e-3


def test_torch_sero_bench_refuses_to_run_without_pytorch(tmp_path):
    try:
        import torch  # noqa: F401
        pytest.skip("PyTorch is importable here")
    except ImportError:
        pass
    p = _run("benchmarks/bench_torch_sero.py", "--out", str(tmp_path / "t.json"), timeout=300)
    assert p.returncode == 2 and "PyTorch is not importable" in p.stderr, p.stderr[-2000:]
    assert not (tmp_path / "t.json").exists()


def test_torch_sero_bench_uncertainty_is_seros_u():
    torch = pytest.importorskip("torch")
    import numpy as np
    import jax.numpy as jnp
    import bench_torch_sero
    from srlar_jax import sero

    torch.manual_seed(0)
    actor = bench_torch_sero.build(torch, 11, 3, 32, 0.1)[0]()
    s, var_max = torch.randn(5, 11), torch.rand(32) * 0.05 + 1e-3
    torch.manual_seed(1)
    u = actor.uncertainty(s, var_max, 30).numpy()[:, 0]
    torch.manual_seed(1)  # the same 30 dropout masks, stacked: the reference's sample variance
    with torch.no_grad():
        feats = np.stack([actor.trunk(s).numpy() for _ in range(30)])
    ref = sero.uncertainty(jnp.asarray(feats.var(0, ddof=1)), jnp.asarray(var_max.numpy()))
    np.testing.assert_allclose(u, np.asarray(ref), atol=1e-5)
    assert 0 < u.min() < 1  # the comparison is not only of values clipped at 1


def test_compile_bench_puts_each_option_set_first_once_in_enough_rounds():
    import bench_compile
    for n in (1, 2, 3):
        for repeats in (1, n, n + 2):
            order = bench_compile.compile_order(repeats, n)
            assert len(order) == repeats
            assert all(sorted(o) == list(range(n)) for o in order)  # each round compiles each set
            firsts = [o[0] for o in order]
            assert set(firsts) == set(range(min(repeats, n)))  # as many first places as rounds allow
            if repeats >= n:
                assert all(firsts.count(j) >= repeats // n for j in range(n))


def test_xla_options_must_be_json_objects():
    import argparse
    from _args import json_object
    assert json_object('{"xla_gpu_autotune_level": 0}') == {"xla_gpu_autotune_level": 0}
    assert json_object("{}") == {}
    for bad in ("[1]", '"x"', "3", "{oops"):
        with pytest.raises(argparse.ArgumentTypeError, match="JSON"):
            json_object(bad)
    # Each script that takes option sets refuses one at parse time, before compiling anything.
    for script, flag in (("benchmarks/bench_compile.py", "--xla-options"),
                         ("benchmarks/trace_chunk.py", "--xla-options"),
                         ("benchmarks/bench_throughput.py", "--our-xla-options")):
        p = _run(script, "--out", "unused.json", flag, "{}", "[1]", timeout=300)
        assert p.returncode == 2 and "a JSON object of XLA options is needed" in p.stderr, (
            script, p.stderr[-2000:])


class _StandInCLI:
    """`python -m srlar_jax.train` for the queue's tests, in-process and without training: it
    parses each command with the CLI's own parser (so every flag the queue writes must be one
    the CLI takes, and the config valid), refuses a resume as the CLI does (`rundir.check_resume`:
    no run there, a complete run, a changed config), and keeps the run directory's contract
    (config.json at the start; per chunk a checkpoint and a metrics row; summary.json at the
    end, `stopped_by_time_limit` when --time-limit stops it after one chunk). The CLI itself,
    its time limit and its resume, are tested in test_train.py; here the queue's logic is."""

    CHUNKS = 2

    def __init__(self, fail=()):
        self.calls, self.fail = [], set(fail)

    def run(self, cmd, stdout=None, stderr=None):
        from srlar_jax import cli, rundir

        assert cmd[:3] == [sys.executable, "-m", "srlar_jax.train"], cmd
        self.calls.append((pathlib.Path(cmd[-1]).name, cmd[3:]))
        try:
            return subprocess.CompletedProcess(cmd, self._train(cmd[3:]))
        except (cli.UsageError, rundir.RunDirError) as e:  # as cli.main reports them
            print(f"error: {e}", file=stdout, flush=True)
            return subprocess.CompletedProcess(cmd, 2)

    def _train(self, argv):
        from srlar_jax import checkpoint, cli, rundir

        args, _ = cli.parse(argv)
        cfg, run = args.config, pathlib.Path(args.resume or args.run_dir)
        if run.name in self.fail:
            raise cli.UsageError("a failing job")
        if args.resume is not None:
            rundir.check_resume(run, cfg)
            done = len(rundir.committed_checkpoints(run / "checkpoints"))
        else:
            assert not run.exists(), f"{run} started twice"
            checkpoint.write_json(run / "config.json", {"config": dataclasses.asdict(cfg)})
            done = 0
        stopped = args.time_limit is not None and args.time_limit < 2
        todo = 1 if stopped else self.CHUNKS - done
        for c in range(done + 1, done + todo + 1):
            (run / "checkpoints" / f"chunk_{c:05d}").mkdir(parents=True)
            with open(run / "metrics.csv", "a") as f:
                f.write(f"{c}\n")
        if stopped:
            time.sleep(args.time_limit)  # the CLI runs until its time limit
        checkpoint.write_json(run / "summary.json", {
            "stopped_by_time_limit": done + todo < self.CHUNKS, "chunks_completed": done + todo})
        return 0


def _queue(monkeypatch, tmp_path, fake, *args):
    import paper_runs

    monkeypatch.setattr(paper_runs, "subprocess", types.SimpleNamespace(
        run=fake.run, STDOUT=subprocess.STDOUT))
    monkeypatch.setenv("OUT", str(tmp_path / "out"))
    return paper_runs.main(["--root", str(tmp_path / "runs"), *args])


def _status(tmp_path):
    return json.loads((tmp_path / "runs" / "status.json").read_text())


def test_paper_runs_queue_continues_where_the_last_call_stopped(tmp_path, monkeypatch, capsys):
    import tarfile

    fake, root = _StandInCLI(), tmp_path / "runs"
    extra = ["--", "--num-envs", "4", "--total-env-steps", "448"]  # to every job
    base = ["--tasks", "hopper", "--methods", "sac", "kl_only", "--size", "demo"]
    # A 1 s budget: the first job runs one chunk and stops at its time limit; the second is
    # not started. Exit 3: jobs remain.
    assert _queue(monkeypatch, tmp_path, fake, *base, "--budget", "1", "--min-seconds", "0",
                  *extra) == 3
    status = _status(tmp_path)
    assert status["retrain-hopper-sac"] == "started"
    assert status["retrain-hopper-kl_only"].startswith("new: not continued")
    ((name, argv),) = fake.calls
    assert name == "retrain-hopper-sac" and "--run-dir" in argv
    assert argv[argv.index("--time-limit") + 1] == "1" and argv[-6:-2] == extra[1:]
    assert argv[argv.index("--retrain.method") + 1] == "sac"
    first = json.loads((root / "retrain-hopper-sac" / "summary.json").read_text())
    assert first == {"stopped_by_time_limit": True, "chunks_completed": 1}
    # A call with other flags after "--": the CLI refuses to resume a changed config (exit 2),
    # and the queue stops there (exit 1), the run left as it was.
    assert _queue(monkeypatch, tmp_path, fake, *base, "--budget", "900", "--", "--num-envs",
                  "8", "--total-env-steps", "448") == 1
    assert _status(tmp_path)["retrain-hopper-sac"] == (
        "started: exit 2 (see retrain-hopper-sac.log)")
    assert "the config differs from the run's: num_envs" in (
        root / "retrain-hopper-sac.log").read_text()
    assert len(fake.calls) == 2
    # The next call, with the first call's flags, resumes the first job and runs the second:
    # the queue is done.
    assert _queue(monkeypatch, tmp_path, fake, *base, "--budget", "900", *extra) == 0
    assert _status(tmp_path) == {"retrain-hopper-sac": "done", "retrain-hopper-kl_only": "done"}
    assert [(n, "--resume" in a) for n, a in fake.calls[2:]] == [
        ("retrain-hopper-sac", True), ("retrain-hopper-kl_only", False)]
    out = capsys.readouterr().out
    assert "== retrain-hopper-sac (continued" in out and "== retrain-hopper-kl_only (started" in out
    done = json.loads((root / "retrain-hopper-sac" / "summary.json").read_text())
    assert done == {"stopped_by_time_limit": False, "chunks_completed": 2}
    with tarfile.open(tmp_path / "out" / "retrain-hopper-sac.tar.gz") as tar:
        names = tar.getnames()
    assert {"retrain-hopper-sac/metrics.csv", "retrain-hopper-sac/paper_runs.log"} <= set(names)
    assert not any("checkpoints" in n for n in names)
    assert not list((tmp_path / "out").glob(".*.part"))  # no half-written tarball left
    # A last call finds nothing to do.
    assert _queue(monkeypatch, tmp_path, fake, *base, "--budget", "900", *extra) == 0
    assert len(fake.calls) == 4 and "==" not in capsys.readouterr().out


def test_paper_runs_queue_waits_for_pi_pre_and_stops_at_a_failing_job(tmp_path, monkeypatch):
    # --pi-pre train: the retraining jobs wait for their training phase, and get its pi_pre.
    fake = _StandInCLI()
    base = ["--tasks", "hopper", "--methods", "srlar", "sero", "--size", "demo", "--pi-pre",
            "train"]
    assert _queue(monkeypatch, tmp_path, fake, *base, "--budget", "1", "--min-seconds", "0") == 3
    assert _status(tmp_path) == {
        "train-hopper": "started", "train-hopper-sero": "new: not continued (0s left)",
        "retrain-hopper-srlar": "waiting for train-hopper",
        "retrain-hopper-sero": "waiting for train-hopper-sero"}
    assert _queue(monkeypatch, tmp_path, fake, *base) == 0
    runs = tmp_path / "runs"
    pre = {n: a[a.index("--retrain.pretrained") + 1] for n, a in fake.calls
           if "--retrain.pretrained" in a}
    assert pre == {"retrain-hopper-srlar": str(runs / "train-hopper" / "pretrained"),
                   "retrain-hopper-sero": str(runs / "train-hopper-sero" / "pretrained")}
    # A job that fails stops the queue (later calls would repeat the failure): exit 1, and
    # the jobs after it are not reached.
    fail = _StandInCLI(fail={"retrain-hopper-sac"})
    other = tmp_path / "other"
    other.mkdir()
    assert _queue(monkeypatch, other, fail, "--tasks", "hopper", "--methods", "sac", "kl_only",
                  "--size", "demo") == 1
    assert _status(other) == {"retrain-hopper-sac": "new: exit 2 (see retrain-hopper-sac.log)",
                              "retrain-hopper-kl_only": "not reached"}
    assert "a failing job" in (other / "runs" / "retrain-hopper-sac.log").read_text()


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


def test_paper_phase_packs_each_runs_results_and_resumes_a_started_run(tmp_path):
    # A stand-in `python3` that writes what a run leaves behind: the script's own packing and
    # its resume rule are what is tested, not training.
    fake = tmp_path / "bin"
    fake.mkdir()
    (fake / "python3").write_text(
        "#!/bin/sh\n"
        'case "$1" in -c) exec ' + sys.executable + ' "$@";; esac\n'
        'echo "$@"; while [ $# -gt 0 ]; do case "$1" in --run-dir|--resume) d=$2;; esac; shift; done\n'
        'mkdir -p "$d/pretrained" "$d/policy"\n'
        'for f in config.json metrics.csv summary.json pretrained/pretrained.json policy/a; do echo x > "$d/$f"; done\n')
    (fake / "python3").chmod(0o755)
    work, out = tmp_path / "work", tmp_path / "out"
    work.mkdir()
    env = {"PATH": f"{fake}:/usr/bin:/bin", "OUT": str(out), "METHODS": "sero sac"}

    def phase():
        return subprocess.run(["bash", str(ROOT / "experiments" / "paper_phase.sh"), "recover",
                               "ant", "30"], capture_output=True, text=True, cwd=work, env=env,
                              timeout=60)

    phase()
    for method in ("sero", "sac"):
        log = (out / f"recover-{method}.log").read_text()
        assert f"--retrain.method {method}" in log and "--run-dir" in log
        names = subprocess.run(["tar", "tzf", str(out / f"recover-{method}.tgz")],
                               capture_output=True, text=True).stdout.split()
        assert {"config.json", "metrics.csv", "summary.json", "pretrained/pretrained.json"} <= set(names)
        policy = subprocess.run(["tar", "tzf", str(out / f"recover-{method}-policy.tgz")],
                                capture_output=True, text=True).stdout.split()
        assert "policy/a" in policy
    # A policy archive too big for $OUT comes back in parts that join into the archive.
    env["PART_SIZE"] = "64"
    phase()
    assert "--resume runs/paper-ant-recover-sero" in (out / "recover-sero.log").read_text()
    parts = sorted(out.glob("recover-sac-policy.tgz.part*"))
    assert len(parts) >= 2 and not (out / "recover-sac-policy.tgz").exists()
    assert all(p.stat().st_size <= 64 for p in parts)
    joined = b"".join(p.read_bytes() for p in parts)
    listing = subprocess.run(["tar", "tz"], input=joined, capture_output=True).stdout.split()
    assert b"policy/a" in listing


def test_paper_runs_one_program_runs_the_sac_based_methods_as_one_job(tmp_path, monkeypatch):
    import paper_runs

    queue = paper_runs.jobs(["ant"], ["srlar", "sero", "sac", "kl_only"], "shipped", one_program=True)
    assert [j["name"] for j in queue] == ["retrain-ant-srlar-sac-kl_only", "retrain-ant-sero"]
    fake = _StandInCLI()
    assert _queue(monkeypatch, tmp_path, fake, "--tasks", "hopper", "--methods", "srlar", "sac",
                  "--size", "demo", "--one-program", "--", "--num-seeds", "5") == 0
    ((name, argv),) = fake.calls
    assert name == "retrain-hopper-srlar-sac"
    assert argv[argv.index("--retrain.methods") + 1: argv.index("--retrain.methods") + 3] == [
        "srlar", "sac"]
    assert argv[argv.index("--num-seeds") + 1] == "10"  # 5 per method
    assert paper_runs.seeds_for(queue[0], []) == ["--num-seeds", "3"]
    assert paper_runs.seeds_for(queue[0], ["--num-seeds=2"]) == ["--num-seeds=6"]
