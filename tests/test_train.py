"""The trainer: determinism, seeds as a vmap, no recompiles, the CLI."""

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
from srlar_jax.sac import SACConfig

TINY = config_lib.Config(
    env="hopper", phase="train", num_envs=4, num_seeds=2, total_env_steps=4 * 2 * 24 + 64,
    episode_length=40, unroll_length=2, grad_updates_per_iteration=2, batch_size=32,
    buffer_size=512, min_replay_size=64, num_evals=2, num_eval_envs=2,
    sac=SACConfig(policy_hidden=(16,), critic_hidden=(16,)), model="brax")


@pytest.fixture(scope="module")
def runs():
    """Each seed run alone through init + chunks (one compile), twice, and all seeds through
    the pure `make_train(config)` vmapped over keys (a second compile)."""
    trainer = train.make_trainer(TINY)
    init, chunk = jax.jit(trainer.init), jax.jit(trainer.run_chunk)
    keys = train.seed_keys(TINY)
    before = train.TRACE_COUNTS["run_chunk"]

    def chunked(key):
        rs, ms = init(key), []
        for _ in range(TINY.num_chunks):
            rs, m = chunk(rs)
            ms.append(m)
        return jax.device_get((rs, jax.tree.map(lambda *x: np.stack(x), *ms)))

    singles = [chunked(k) for k in keys]
    again = chunked(keys[0])
    traces = train.TRACE_COUNTS["run_chunk"] - before
    vmapped = jax.device_get(jax.jit(jax.vmap(train.make_train(TINY)))(keys))
    # The CLI's path: all seeds from `start`, the prefill as the chunk program's first call,
    # the chunk's training and its evaluation as two programs.
    v_start, _ = train.compiled_seed_functions(trainer)
    train_chunk, evaluate = train.compiled_chunk_parts(trainer)
    before = dict(train.TRACE_COUNTS)
    rs, ms = v_start(keys), []
    started = jax.device_get(rs)
    rs, prefill_metrics, _ = train_chunk(rs, train.prefill_flag(trainer, True))
    prefilled = jax.device_get(rs)
    for _ in range(TINY.num_chunks):
        rs, m, k_eval = train_chunk(rs, train.prefill_flag(trainer, False))
        m.update(evaluate(rs.sac, k_eval))
        ms.append(m)
    parts = jax.device_get((rs, jax.tree.map(lambda *x: np.stack(x, axis=1), *ms)))
    part_traces = {k: train.TRACE_COUNTS[k] - before.get(k, 0) for k in ("run_chunk", "evaluate")}
    return dict(singles=singles, again=again, vmapped=vmapped, traces=traces, parts=parts,
                part_traces=part_traces, started=started, prefilled=prefilled,
                prefill_metrics=jax.device_get(prefill_metrics),
                inits=[jax.device_get(init(k)) for k in keys])


def test_config_sizes_are_consistent():
    assert TINY.num_chunks == 2 and TINY.iterations_per_chunk == 12
    assert TINY.prefill_iterations * TINY.steps_per_iteration >= TINY.min_replay_size


def test_chunk_is_traced_once(runs):
    # Three runs of 2 chunks each called the jitted chunk 6 times: one trace, no recompiles.
    assert runs["traces"] == 1


def test_same_key_gives_identical_parameters(runs):
    jax.tree.map(np.testing.assert_array_equal, runs["singles"][0], runs["again"])


def test_vmapped_seeds_equal_single_runs(runs):
    rs_v, m_v = runs["vmapped"]
    for i, (rs, m) in enumerate(runs["singles"]):
        mine = jax.tree.map(lambda x: x[i], rs_v.sac.policy_params)
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5),
                     mine, rs.sac.policy_params)
        np.testing.assert_allclose(m_v["eval/return"][i], m["eval/return"], rtol=1e-3, atol=1e-3)
        assert int(m_v["env_steps"][i][-1]) == int(m["env_steps"][-1])
    # Different seeds really differ.
    p0, p1 = (jax.tree.leaves(r[0].sac.policy_params)[0] for r in runs["singles"])
    assert not np.allclose(p0, p1)


def test_chunk_in_two_programs_equals_the_chunk(runs):
    # train_chunk then evaluate_chunk (compiled apart, as the CLI runs them) compute what
    # run_chunk computes: the same final networks and the same metrics, chunk by chunk.
    (rs_p, m_p), (rs_v, m_v) = runs["parts"], runs["vmapped"]
    assert runs["part_traces"] == {"run_chunk": 1, "evaluate": 1}
    assert set(m_p) == set(m_v)
    close = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    jax.tree.map(close, rs_p.sac.policy_params, rs_v.sac.policy_params)
    for k in m_v:
        np.testing.assert_allclose(m_p[k], m_v[k], rtol=1e-3, atol=1e-3, err_msg=k)


def test_prefill_in_the_chunk_program_equals_init(runs):
    # The CLI prefills with the chunk's own program (its prefill flag True) from `start`'s
    # state; `init` prefills in a program of its own. Same buffer, envs, networks and key.
    started, prefilled = runs["started"], runs["prefilled"]
    assert np.all(started.env_steps == 0) and np.all(started.buffer.size == 0)
    n = TINY.prefill_iterations * TINY.steps_per_iteration
    assert np.all(prefilled.env_steps == n) and np.all(prefilled.buffer.size == n)
    assert np.all(runs["prefill_metrics"]["sac/critic_loss"] == 0)  # no update ran
    for i, init in enumerate(runs["inits"]):
        mine = jax.tree.map(lambda x: x[i], prefilled)
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6),
                     mine, init)
    # The prefill leaves the networks as `start` made them.
    jax.tree.map(np.testing.assert_array_equal, started.sac.policy_params,
                 prefilled.sac.policy_params)


def test_metrics_are_finite_and_counted(runs):
    rs, m = runs["singles"][0]
    assert int(m["env_steps"][-1]) == TINY.total_env_steps
    assert int(rs.sac.num_updates) == TINY.num_chunks * TINY.iterations_per_chunk * 2
    for k, v in m.items():
        assert np.all(np.isfinite(v)), k
    assert np.all(m["eval/episode_length"] >= 1)


@pytest.mark.parametrize("field,value", [
    ("batch_size", 100_000), ("num_envs", 0), ("episode_length", 0), ("env", "humanoid"),
    ("min_replay_size", -1), ("total_env_steps", 0)])
def test_invalid_config_names_the_field(field, value):
    with pytest.raises(config_lib.ConfigError, match=f"'{field}'"):
        dataclasses.replace(config_lib.preset("hopper", "demo", protocol="fast"), **{field: value})


@pytest.mark.parametrize("field,value", [("learning_rate", 0.0), ("learning_rate", -1e-3),
                                         ("discount", 1.5), ("tau", 0.0)])
def test_invalid_sac_config_names_the_field(field, value):
    with pytest.raises(config_lib.ConfigError, match=f"'sac.{field}'"):
        config_lib.preset("hopper", "demo", sac=SACConfig(**{field: value}), protocol="fast")


def test_presets_pick_size_from_devices():
    assert config_lib.detect_size() == ("demo" if jax.default_backend() == "cpu" else "full")
    demo = config_lib.preset("ant", "demo", protocol="fast")
    assert demo.num_envs < config_lib.preset("ant", "full", protocol="fast").num_envs


@pytest.mark.parametrize("size", ["full", "demo"])
@pytest.mark.parametrize("phase", ["train", "recover"])
def test_paper_protocol_is_seros_scripts(size, phase):
    # One update of batch 256 per env step, a 10k (demo: 1k) uniform random warm-up without
    # action hold, alpha lr 3e-5, no normaliser, SeRO's model, the actor-only retraining start.
    cfg = config_lib.preset("ant", size, phase)
    assert cfg.grad_updates_per_iteration == cfg.num_envs * cfg.unroll_length
    assert cfg.batch_size == 256 and cfg.prefill_action_repeat == 1
    assert (cfg.sac.learning_rate, cfg.sac.alpha_learning_rate, cfg.sac.discount,
            cfg.sac.tau, cfg.sac.init_alpha) == (3e-4, 3e-5, 0.99, 0.005, 1.0)
    assert not cfg.sac.normalize_observations
    assert (cfg.retrain.load_critic, cfg.retrain.reset_temperature) == (False, True)
    assert cfg.model == "sero"
    if size == "full":
        assert (cfg.total_env_steps, cfg.buffer_size, cfg.min_replay_size) == (10**6, 10**6, 10**4)
        assert cfg.prefill_iterations * cfg.steps_per_iteration == 10**4
        assert cfg.episode_length == 1000
    with pytest.raises(config_lib.ConfigError, match="'protocol'"):
        config_lib.preset("ant", size, phase, protocol="slow")


def test_full_planar_training_phase_takes_one_update_per_4_env_steps():
    """The Hopper's and Walker2d's training-phase row (_TRAIN_FULL) applies to their training
    phase only; the Ant keeps its _FULL row."""
    def updates_per_env_step(cfg):
        return cfg.grad_updates_per_iteration / (cfg.num_envs * cfg.unroll_length)

    train_cfg = config_lib.preset("hopper", "full", "train", protocol="fast")
    assert updates_per_env_step(train_cfg) == 1 / 4
    assert (train_cfg.num_envs, train_cfg.batch_size) == (128, 256)
    recover = config_lib.preset("hopper", "full", "recover", protocol="fast")
    assert (recover.num_envs, recover.batch_size, recover.grad_updates_per_iteration) == \
        (2048, 4096, 8)
    walker = config_lib.preset("walker2d", "full", "train", protocol="fast")
    assert updates_per_env_step(walker) == 1 / 4
    assert config_lib.preset("walker2d", "full", "recover", protocol="fast").num_envs == 2048
    ant = config_lib.preset("ant", "full", "train", protocol="fast")
    assert updates_per_env_step(ant) == 8 / 1024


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
    assert r.returncode == 2 and "known envs: ant, halfcheetah, hopper, walker2d" in r.stderr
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

    assert cli._git_revision(tmp_path) == "unknown"  # not a checkout
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-c", "commit.gpgsign=false"]
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "a.py").write_text("x = 1\n")
    subprocess.run(git + ["init", "-q"], cwd=tmp_path, check=True)
    subprocess.run(git + ["add", "."], cwd=tmp_path, check=True)
    subprocess.run(git + ["commit", "-q", "-m", "c"], cwd=tmp_path, check=True)
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=tmp_path, text=True,
                          capture_output=True, check=True).stdout.strip()
    assert cli._git_revision(pkg) == head
    (tmp_path / "notes.md").write_text("outside the package: untracked\n")
    assert cli._git_revision(pkg) == head
    (pkg / "a.py").write_text("x = 2\n")
    assert cli._git_revision(pkg) == head + "-dirty"


# The CLI tests' training run: hopper at the demo size, 4 envs, 48 iterations a chunk. The
# chunk's program depends on the iterations a chunk, so the runs below keep 48 (6 chunks of
# 1200 env steps, or 2 of 448) and compile it once, into the session's compilation cache.
CLI_RUN = ["--env", "hopper", "--phase", "train", "--size", "demo", "--protocol", "fast", "--num-envs", "4",
           "--min-replay-size", "64", "--episode-length", "30", "--num-eval-envs", "2",
           "--batch-size", "32"]
TWO_CHUNKS = ["--total-env-steps", "448", "--num-evals", "2"]


def _cli_config(total_env_steps, num_evals):
    """The Config the CLI builds from CLI_RUN with these two flags."""
    return config_lib.preset("hopper", "demo", phase="train", num_envs=4, min_replay_size=64,
                             episode_length=30, num_eval_envs=2, batch_size=32,
                             total_env_steps=total_env_steps, num_evals=num_evals, protocol="fast")


def test_cli_tiny_run_writes_its_run_directory(tmp_path):
    run = tmp_path / "run"
    r = _cli(*CLI_RUN, *TWO_CHUNKS, "--run-dir", str(run), "--policy-every", "1")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "size demo (chosen with --size)" in r.stdout
    assert "[chunk 2/2]" in r.stdout and "steps/s" in r.stdout
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["config"]["env"] == "hopper" and cfg["config"]["num_envs"] == 4
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert [int(r["chunk"]) for r in rows] == [1, 2]
    assert "eval/return" in rows[0] and "env_steps" in rows[0]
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


def test_cli_default_is_retraining_from_the_shipped_policy(tmp_path):
    run = tmp_path / "run"
    r = _cli("--env", "hopper", "--size", "demo", "--protocol", "fast", "--total-env-steps", "600", "--num-evals", "2",
             "--episode-length", "30", "--run-dir", str(run))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "phase recover / method srlar" in r.stdout and "pi_pre from" in r.stdout
    assert "anchor set: 16384 pairs saved beside pi_pre" in r.stdout
    assert "returned" in r.stdout and "ratio" in r.stdout
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    for k in ("eval/return", "eval/returned_fraction", "eval/steps_to_return",
              "eval/return_ratio_to_pretrained", "retrain/aux_reward", "sac/kl_to_pretrained"):
        assert k in rows[-1], k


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


def test_cli_resume_after_sigkill_equals_an_unbroken_run(tmp_path):
    import random
    import time

    unbroken = tmp_path / "unbroken"
    r = _cli(*RESUME_RUN, "--run-dir", str(unbroken))
    assert r.returncode == 0, r.stdout + r.stderr

    # The same run, killed with SIGKILL at random moments after its first rows appear (in a
    # chunk, in a checkpoint write, ...) and resumed each time until it completes. (Its
    # programs are the unbroken run's, from the compilation cache. The chunk and its evaluation
    # as one program give the same figures: test_chunk_in_two_programs_equals_the_chunk, and
    # test_parallel runs the CLI with --no-split-evaluation.)
    run, rng = tmp_path / "killed", random.Random(0)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    args = [*RESUME_RUN, "--run-dir", str(run)]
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
            args = [*RESUME_RUN, "--resume", str(run)]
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
            if k not in ("wall_time", "chunk_seconds"):
                assert ra[k] == rb[k], (k, ra[k], rb[k])
    pa, pb = (checkpoint.saved_shapes(d / "policy") for d in (unbroken, run))
    assert pa == pb
    from srlar_jax import cli
    target = _saved_sac_target(_cli_config(1200, 6))
    sa, sb = (checkpoint.restore_pytree(d / "policy", target) for d in (unbroken, run))
    jax.tree.map(np.testing.assert_array_equal, sa, sb)
    assert cli.committed_checkpoints(run / "checkpoints")
    # The policy snapshots too: all there, none half-written, each as in the unbroken run.
    for d in (unbroken, run):
        assert sorted(p.name for p in (d / "policies").iterdir()) == [
            "chunk_00002", "chunk_00004", "chunk_00006"], d
    for name in ("chunk_00002", "chunk_00004"):
        sa, sb = (checkpoint.restore_pytree(d / "policies" / name, target) for d in (unbroken, run))
        jax.tree.map(np.testing.assert_array_equal, sa, sb)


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


def test_a_run_from_before_a_config_field_existed_resumes_at_its_default(tmp_path):
    # A field added to Config later (here retrain.encoder_update_every) is missing from older
    # runs' config.json: at its default it is no difference, at another value it is one.
    from srlar_jax import cli

    cfg = config_lib.preset("hopper", "demo", "recover", protocol="fast")
    saved = dataclasses.asdict(cfg)
    del saved["retrain"]["encoder_update_every"]
    (tmp_path / "config.json").write_text(json.dumps({"config": saved}))
    cli._check_resume(tmp_path, cfg)
    changed = dataclasses.replace(cfg, retrain=dataclasses.replace(cfg.retrain,
                                                                   encoder_update_every=2))
    with pytest.raises(cli.UsageError, match=r"retrain\.encoder_update_every \(1 in the run"):
        cli._check_resume(tmp_path, changed)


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


def test_prefill_holds_each_random_action_for_its_repeat():
    cfg = config_lib.preset("hopper", "demo", "train", num_envs=4, min_replay_size=24,
                            total_env_steps=400, num_evals=2, episode_length=100,
                            batch_size=8, buffer_size=1000, prefill_action_repeat=3,
                            sac=SACConfig(policy_hidden=(8,), critic_hidden=(8,)), protocol="fast")
    trainer = train.make_trainer(cfg)
    rs = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    n = int(rs.buffer.size)
    assert n == 24
    a = np.asarray(rs.buffer.data.action[:n]).reshape(n // 4, 4, -1)  # (step, env, action)
    for t in range(a.shape[0]):
        np.testing.assert_array_equal(a[t], a[3 * (t // 3)])  # held within a block of 3
    assert np.all(np.abs(a[3] - a[0]) > 0)  # and drawn anew for the next block
    assert np.all(np.abs(a) <= 1)
