"""The trainer's command line: run directories, resume after SIGKILL, refusals."""

import csv
import dataclasses
import json
import os
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest

from srlar_jax import checkpoint, config as config_lib, train


def _cli(*args, timeout=900):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run([sys.executable, "-m", "srlar_jax.train", *args], capture_output=True,
                          text=True, timeout=timeout, env=env)


def _saved_sac_target(cfg):
    """The abstract SAC state of a one-seed run of `cfg`, as RUN_DIR/policy stores it."""
    target = jax.eval_shape(train.make_trainer(cfg).init, jax.random.PRNGKey(0)).sac
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct((1,) + x.shape, x.dtype), target)


def test_cli_rejects_bad_input(tmp_path):
    r = _cli("--env", "humanoid")
    assert r.returncode == 2 and "known envs: ant, halfcheetah, hopper, walker2d, probe" in r.stderr
    r = _cli("--env", "hopper", "--batch-size", "0", "--run-dir", str(tmp_path / "x"))
    assert r.returncode == 2 and "'batch_size'" in r.stderr
    assert not (tmp_path / "x").exists()  # nothing written for a refused config
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("results")
    r = _cli("--env", "hopper", "--size", "demo", "--protocol", "fast", "--run-dir", str(tmp_path / "full"))
    assert r.returncode == 2 and "--overwrite" in r.stderr
    assert (tmp_path / "full" / "keep.txt").read_text() == "results"
    r = _cli("--env", "hopper", "--size", "demo", "--protocol", "fast", "--compile-cache",
             str(tmp_path / "full" / "keep.txt" / "xla"), "--run-dir", str(tmp_path / "y"))
    assert r.returncode == 2 and "--compile-cache" in r.stderr and not (tmp_path / "y").exists()
    r = _cli("--env", "hopper", "--size", "demo", "--protocol", "fast", "--policy-every", "-1", "--run-dir",
             str(tmp_path / "z"))
    assert r.returncode == 2 and "--policy-every must be >= 0" in r.stderr
    assert not (tmp_path / "z").exists()


def test_git_revision_says_when_the_code_differs_from_head(tmp_path):
    # A run records the code it ran as HEAD's hash, marked "-dirty" when a tracked file of the
    # package differs from HEAD (on the device machine, a newer working tree is copied over an
    # older .git: the bare hash named code that did not run).
    from srlar_jax import cli

    assert cli.git_revision(tmp_path) == "unknown"  # not a checkout
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-c", "commit.gpgsign=false"]
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "a.py").write_text("x = 1\n")
    subprocess.run(git + ["init", "-q"], cwd=tmp_path, check=True)
    subprocess.run(git + ["add", "."], cwd=tmp_path, check=True)
    subprocess.run(git + ["commit", "-q", "-m", "c"], cwd=tmp_path, check=True)
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=tmp_path, text=True,
                          capture_output=True, check=True).stdout.strip()
    assert cli.git_revision(pkg) == head
    (tmp_path / "notes.md").write_text("outside the package: untracked\n")
    assert cli.git_revision(pkg) == head
    (pkg / "a.py").write_text("x = 2\n")
    assert cli.git_revision(pkg) == head + "-dirty"


# The CLI tests' training run: the probe task (no MuJoCo: it compiles in seconds) at the demo size, 4 envs, 48 iterations a chunk. The
# chunk's program depends on the iterations a chunk, so the runs below keep 48 (6 chunks of
# 1200 env steps, or 2 of 448) and compile it once, into the session's compilation cache.
CLI_RUN = ["--env", "probe", "--phase", "train", "--size", "demo", "--protocol", "fast", "--num-envs", "4",
           "--min-replay-size", "64", "--episode-length", "30", "--num-eval-envs", "2",
           "--batch-size", "32"]
TWO_CHUNKS = ["--total-env-steps", "448", "--num-evals", "2"]


def _cli_config(total_env_steps, num_evals):
    """The Config the CLI builds from CLI_RUN with these two flags."""
    return config_lib.preset("probe", "demo", phase="train", num_envs=4, min_replay_size=64,
                             episode_length=30, num_eval_envs=2, batch_size=32,
                             total_env_steps=total_env_steps, num_evals=num_evals, protocol="fast")


def test_cli_tiny_run_writes_its_run_directory(tmp_path):
    run = tmp_path / "run"
    r = _cli(*CLI_RUN, *TWO_CHUNKS, "--run-dir", str(run), "--policy-every", "1")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "size demo (chosen with --size)" in r.stdout
    assert "[chunk 2/2]" in r.stdout and "env steps/s" in r.stdout
    assert "  compiling: the first run of a config on this machine takes" in r.stdout
    assert " 0.0k env steps/s" not in r.stdout  # rates under 1000/s in steps, not 0.0k
    tail = r.stdout.strip().splitlines()[-3:]  # what the figures mean, the run, what next
    assert tail[0].startswith("  eval return: the task reward")
    assert tail[1] == "  448 env steps per seed"  # a training phase: no demo caveat
    assert tail[2] == (f"  next: python -m srlar_jax.plot {run} | python -m srlar_jax.evaluate "
                       f"--run {run} --episodes 16 [--video {run}/episode.mp4]")
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["config"]["env"] == "probe" and cfg["config"]["num_envs"] == 4
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert [int(r["chunk"]) for r in rows] == [1, 2]
    assert "eval/return" in rows[0] and "env_steps" in rows[0]
    # The evaluation's own program, timed apart from the chunk's training.
    assert 0 < float(rows[0]["evaluation_seconds"]) < float(rows[0]["chunk_seconds"])
    summary = json.loads((run / "summary.json").read_text())
    assert summary["env_steps_per_seed"] >= 448
    assert (run / "policy").is_dir() and len(list((run / "checkpoints").iterdir())) == 2
    # --policy-every 1: the SAC state after each chunk; the last one is the final policy/.
    assert sorted(p.name for p in (run / "policies").iterdir()) == ["chunk_00001", "chunk_00002"]
    assert checkpoint.saved_shapes(run / "policies" / "chunk_00001") == checkpoint.saved_shapes(
        run / "policy")
    cfg_obj = _cli_config(448, 2)
    # TWO_CHUNKS keeps the resume run's chunk (CLI_RUN's note): one program for both.
    assert cfg_obj.iterations_per_chunk == _cli_config(1200, 6).iterations_per_chunk == 48
    target = _saved_sac_target(cfg_obj)
    first, last, final = (checkpoint.restore_pytree(d, target) for d in (
        run / "policies" / "chunk_00001", run / "policies" / "chunk_00002", run / "policy"))
    jax.tree.map(np.testing.assert_array_equal, last, final)
    assert int(first.num_updates[0]) < int(final.num_updates[0])
    # The training phase leaves pi_pre's anchor set beside it (8 envs x 64 steps in the demo).
    assert "anchor set of pi_pre: 512 state-action pairs" in r.stdout
    assert checkpoint.saved_shapes(run / "pretrained" / "anchors")["obs"][0] == 512
    assert not list(run.rglob("*.tmp"))
    # TensorBoard events beside the CSV, one scalar per metric per chunk.
    events = list((run / "tensorboard").glob("events.out.tfevents.*"))
    assert len(events) == 1 and b"eval/return" in events[0].read_bytes()


def test_compile_cache_is_where_jax_stores_the_programs(tmp_path):
    # --compile-cache's directory is the one JAX's persistent cache writes (the CLI tests run
    # with the session's cache, conftest.py); "none" leaves the cache off.
    code = ("import sys, jax, jax.numpy as jnp\n"
            "from srlar_jax import cli\n"
            "cli.enable_compile_cache(sys.argv[1])\n"
            "print('DIR', jax.config.jax_compilation_cache_dir)\n"
            "jax.config.update('jax_persistent_cache_min_compile_time_secs', 0)\n"
            "jax.jit(lambda x: jnp.sin(x) * 2)(jnp.ones(3)).block_until_ready()\n")
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    cache = tmp_path / "new" / "xla"
    r = subprocess.run([sys.executable, "-c", code, str(cache)], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    assert f"DIR {cache}" in r.stdout and any(cache.iterdir())
    r = subprocess.run([sys.executable, "-c", code, "none"], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "DIR None" in r.stdout


@pytest.mark.slow  # 1-2 minutes on 2 cores: a retraining program of its own
def test_cli_default_is_retraining_from_the_shipped_policy(tmp_path):
    run = tmp_path / "run"
    r = _cli("--env", "hopper", "--size", "demo", "--protocol", "fast", "--total-env-steps", "600", "--num-evals", "2",
             "--episode-length", "30", "--run-dir", str(run))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "phase recover / method srlar" in r.stdout and "pi_pre from" in r.stdout
    assert "anchor set: 16384 pairs, loaded from beside pi_pre" in r.stdout
    assert "returned" in r.stdout and "ratio" in r.stdout
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    for k in ("eval/return", "eval/returned_fraction", "eval/steps_to_return",
              "eval/return_ratio_to_pretrained", "retrain/aux_reward", "sac/kl_to_pretrained"):
        assert k in rows[-1], k


@pytest.mark.slow  # 1 minute on 2 cores: a program of its own
def test_cli_stops_on_non_finite_values_and_keeps_the_last_good_checkpoint(tmp_path):
    # A learning rate of 1e30 blows the networks up within the first chunk.
    run = tmp_path / "run"
    r = _cli("--env", "hopper", "--phase", "train", "--size", "demo", "--protocol", "fast", "--num-envs", "4",
             "--total-env-steps", "400", "--min-replay-size", "64", "--num-evals", "2",
             "--episode-length", "30", "--num-eval-envs", "2", "--batch-size", "32",
             "--sac.learning-rate", "1e30", "--run-dir", str(run))
    assert r.returncode == 3, r.stdout + r.stderr
    err = r.stderr.splitlines()[-1]
    assert err.startswith("error: non-finite") and "networks" in err
    assert "in chunk 1 (by env step" in err
    assert "none (the first chunk failed)" in r.stderr
    assert not list((run / "checkpoints").iterdir())
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert float(rows[0]["nonfinite/networks"]) == 1.0


RESUME_RUN = [*CLI_RUN, "--total-env-steps", "1200", "--num-evals", "6", "--policy-every", "2"]


def _data_rows(path):
    try:
        return list(csv.DictReader(path.open()))
    except (FileNotFoundError, KeyError):
        return []


@pytest.mark.parametrize("riding", [
    pytest.param(False, id=""),
    pytest.param(True, marks=pytest.mark.slow, id="riding-evaluation")])
def test_cli_resume_after_sigkill_equals_an_unbroken_run(tmp_path, riding):
    # riding (--riding-evaluation, off by default; under -m slow): each chunk's row waits for the
    # next chunk's evaluation, kept beside the checkpoint.
    import random
    import time

    run_args = [*RESUME_RUN, *(["--riding-evaluation"] if riding else [])]
    unbroken = tmp_path / "unbroken"
    r = _cli(*run_args, "--run-dir", str(unbroken))
    assert r.returncode == 0, r.stdout + r.stderr

    # The same run, killed with SIGKILL at random moments after its first rows appear (in a
    # chunk, in a checkpoint write, ...) and resumed each time until it completes. (Its
    # programs are the unbroken run's, from the compilation cache. The chunk and its evaluation
    # as one program give the same figures: test_chunk_in_two_programs_equals_the_chunk, and
    # test_parallel runs the CLI with --no-split-evaluation.)
    run, rng = tmp_path / "killed", random.Random(0)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    args = [*run_args, "--run-dir", str(run)]
    kills, log = 0, tmp_path / "launches.log"
    while True:
        with open(log, "a") as out:
            proc = subprocess.Popen([sys.executable, "-m", "srlar_jax.train", *args], env=env,
                                    stdout=out, stderr=subprocess.STDOUT)
        if kills < 3:
            deadline = time.time() + 600
            while len(_data_rows(run / "metrics.csv")) <= kills and proc.poll() is None:
                assert time.time() < deadline
                time.sleep(0.05)
            time.sleep(rng.uniform(0.0, 0.5))
        if proc.poll() is None and kills < 3:
            proc.kill()
            proc.wait()
            kills += 1
            # The run's whole command again, then a bare --resume (the run's own command).
            args = [*run_args, "--resume", str(run)] if kills == 1 else ["--resume", str(run)]
            if riding and kills == 1 and list((run / "checkpoints").glob("pending_*.json")):
                r = _cli("--resume", str(run), "--no-riding-evaluation")
                assert r.returncode == 2 and "--riding-evaluation" in r.stderr, r.stderr
            continue
        assert proc.wait() == 0, log.read_text()[-3000:]
        break
    assert kills == 3
    # Resumes continued from checkpoints (a restart from scratch would also match the unbroken
    # run, and prove nothing).
    assert "resuming from" in log.read_text()

    a, b = _data_rows(unbroken / "metrics.csv"), _data_rows(run / "metrics.csv")
    assert [r["chunk"] for r in b] == [str(c) for c in range(1, 7)]  # none lost or repeated
    for ra, rb in zip(a, b):
        for k in ra:
            if k not in ("wall_time", "chunk_seconds", "evaluation_seconds"):
                assert ra[k] == rb[k], (k, ra[k], rb[k])
    pa, pb = (checkpoint.saved_shapes(d / "policy") for d in (unbroken, run))
    assert pa == pb
    from srlar_jax import rundir
    target = _saved_sac_target(_cli_config(1200, 6))
    sa, sb = (checkpoint.restore_pytree(d / "policy", target) for d in (unbroken, run))
    jax.tree.map(np.testing.assert_array_equal, sa, sb)
    assert rundir.committed_checkpoints(run / "checkpoints")
    # The policy snapshots too: all there, none half-written, each as in the unbroken run.
    for d in (unbroken, run):
        assert sorted(p.name for p in (d / "policies").iterdir()) == [
            "chunk_00002", "chunk_00004", "chunk_00006"], d
    for name in ("chunk_00002", "chunk_00004"):
        sa, sb = (checkpoint.restore_pytree(d / "policies" / name, target) for d in (unbroken, run))
        jax.tree.map(np.testing.assert_array_equal, sa, sb)


@pytest.mark.slow  # 1-2 minutes on 2 cores (in the default run: test_a_run_from_before_...)
def test_cli_resume_refuses_a_changed_config(tmp_path):
    run = tmp_path / "run"
    (run).mkdir()
    r = _cli(*RESUME_RUN, "--resume", str(run))
    assert r.returncode == 2 and "no run there" in r.stderr
    r = _cli(*RESUME_RUN, *TWO_CHUNKS, "--run-dir", str(run))
    assert r.returncode == 0, r.stderr
    r = _cli(*RESUME_RUN, "--resume", str(run))
    assert r.returncode == 2 and "the run is complete" in r.stderr
    (run / "summary.json").unlink()
    r = _cli(*RESUME_RUN, "--batch-size", "16", "--resume", str(run))
    assert r.returncode == 2, r.stderr
    assert "batch_size (32 in the run, 16 now)" in r.stderr and "total_env_steps" in r.stderr
    # A run killed after its first metrics row but before its first checkpoint: the resume
    # starts again from chunk 0 with the header and no rows (it once failed on that).
    shutil.rmtree(run / "checkpoints")
    r = _cli(*RESUME_RUN, *TWO_CHUNKS, "--resume", str(run))
    assert r.returncode == 0, r.stderr
    assert [row["chunk"] for row in _data_rows(run / "metrics.csv")] == ["1", "2"]


def test_a_bare_resume_takes_the_runs_command_less_the_per_call_options(tmp_path):
    from srlar_jax import rundir

    run = tmp_path / "run"
    run.mkdir()
    first = ["--env", "hopper", "--run-dir", str(run), "--time-limit=540", "--overwrite",
             "--retrain.methods", "srlar", "sac", "--time_limit", "60", "--num-seeds", "4",
             "--coordinator", "h:1", "--process-id", "0", "--compile-cache", "/c"]
    (run / "config.json").write_text(json.dumps({"argv": first}))
    kept = ["--env", "hopper", "--retrain.methods", "srlar", "sac", "--num-seeds", "4"]
    assert rundir.resumed_argv(["--resume", str(run)]) == kept + ["--resume", str(run)]
    given = ["--time-limit", "30", f"--resume={run}"]
    assert rundir.resumed_argv(given) == kept + given  # given after: they win
    # An option given again replaces the run's, all its values with it: a resume that repeats
    # the whole command (experiments/paper_phase.sh) records it once.
    given = ["--retrain.methods", "srlar", "--num_seeds=4", "--resume", str(run)]
    assert rundir.resumed_argv(given) == ["--env", "hopper"] + given
    assert rundir.resumed_argv(kept + ["--resume", str(run)]) == kept + ["--resume", str(run)]
    # Runs from before config.json kept the argv: the words of their command line.
    (run / "config.json").write_text(json.dumps({"command": "python -m srlar_jax.train "
                                                 "--env ant --run-dir runs/a --num-seeds 2"}))
    assert rundir.resumed_argv(["--resume", str(run)]) == ["--env", "ant", "--num-seeds", "2",
                                                           "--resume", str(run)]
    # No run there, or no --resume: unchanged (check_resume refuses the former by name).
    assert rundir.resumed_argv(["--resume", str(tmp_path / "none")]) == [
        "--resume", str(tmp_path / "none")]
    assert rundir.resumed_argv(["--env", "ant"]) == ["--env", "ant"]


def test_a_run_from_before_a_config_field_existed_resumes_at_its_default(tmp_path):
    # A field added to Config later (here retrain.encoder_update_every) is missing from older
    # runs' config.json: at its default it is no difference, at another value it is one.
    from srlar_jax import rundir

    cfg = config_lib.preset("hopper", "demo", "recover", protocol="fast")
    saved = dataclasses.asdict(cfg)
    del saved["retrain"]["encoder_update_every"]
    (tmp_path / "config.json").write_text(json.dumps({"config": saved}))
    rundir.check_resume(tmp_path, cfg)
    changed = dataclasses.replace(cfg, retrain=dataclasses.replace(cfg.retrain,
                                                                   encoder_update_every=2))
    with pytest.raises(rundir.RunDirError, match=r"retrain\.encoder_update_every \(1 in the run"):
        rundir.check_resume(tmp_path, changed)


def test_memory_estimate_and_refusal_before_allocation(tmp_path):
    cfg = config_lib.preset("hopper", "demo", protocol="fast")
    est = train.memory_estimate(cfg)
    env = train.envs.make("hopper", "train", model="brax")
    # float32: obs, next_obs, action and 7 scalars (reward, termination, truncation, ood,
    # return_to_go, uncertainty, obs_ood).
    row = 4 * (2 * env.observation_size + env.action_size + 7)
    assert est["replay_buffer"] == cfg.buffer_size * row
    assert est["total"] == est["replay_buffer"] + est["env_states"] > 0
    # 10^11 transitions cannot fit this machine: refused at once, nothing written.
    run = tmp_path / "run"
    r = _cli("--env", "hopper", "--phase", "train", "--size", "demo", "--protocol", "fast", "--buffer-size",
             "100000000000", "--run-dir", str(run))
    assert r.returncode == 2, r.stderr
    assert "needs at least" in r.stderr and "replay buffer" in r.stderr and "--buffer-size" in r.stderr
    assert not run.exists()


@pytest.mark.slow  # a retraining program of its own: minutes on 2 cores
def test_cli_runs_several_methods_in_one_program_and_labels_each_seed(tmp_path):
    run = tmp_path / "run"
    r = _cli("--env", "hopper", "--size", "demo", "--protocol", "fast", "--total-env-steps", "600",
             "--num-evals", "2", "--episode-length", "30", "--retrain.methods", "srlar", "sac",
             "--num-seeds", "4", "--run-dir", str(run))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "methods srlar, sac (2 seeds each, one program)" in r.stdout
    chunk_lines = [ln for ln in r.stdout.splitlines() if ln.startswith("[chunk")]
    assert len(chunk_lines) == 2 and all("eval return srlar " in ln and " / sac " in ln
                                         for ln in chunk_lines)
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert [(r["seed"], r["method"]) for r in rows[:4]] == [
        ("0", "srlar"), ("1", "srlar"), ("2", "sac"), ("3", "sac")]
    applied = {m: [float(r["retrain/aux_reward_applied"]) for r in rows if r["method"] == m]
               for m in ("srlar", "sac")}
    assert applied["sac"] == [0.0] * 4 and max(applied["srlar"]) > 0  # sac's reward: no r_aux
    cfg = json.loads((run / "config.json").read_text())["config"]
    assert cfg["retrain"]["methods"] == ["srlar", "sac"]


@pytest.mark.slow  # a retraining program of its own: minutes on 2 cores
def test_cli_sweeps_eq3s_beta_in_one_program_and_labels_each_block(tmp_path):
    run = tmp_path / "run"
    r = _cli("--env", "hopper", "--size", "demo", "--protocol", "fast", "--total-env-steps", "600",
             "--num-evals", "2", "--episode-length", "30", "--retrain.methods", "srlar", "srlar",
             "kl_only", "--retrain.kl-betas", "0.1", "0", "1e-3", "--num-seeds", "3",
             "--run-dir", str(run))
    assert r.returncode == 0, r.stdout + r.stderr
    assert ("methods srlar beta 0.1, srlar beta 0, kl_only (1 seed each, one program)"
            in r.stdout)
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert [r["method"] for r in rows[:3]] == ["srlar beta 0.1", "srlar beta 0", "kl_only"]
    assert json.loads((run / "config.json").read_text())["config"]["retrain"]["kl_betas"] == [
        0.1, 0.0, 0.001]
