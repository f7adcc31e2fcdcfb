"""Data parallelism over a device mesh, on 4 host CPU devices (in subprocesses: the device count
is fixed when JAX starts, and the rest of the suite runs on one device)."""

import json
import os
import subprocess
import sys
import textwrap

import pytest

from srlar_jax import config as config_lib

FOUR = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4",
        "PYTHONUNBUFFERED": "1"}
TINY = ["--env", "probe", "--phase", "train", "--size", "demo", "--protocol", "fast", "--num-envs", "8",
        "--total-env-steps", "600", "--min-replay-size", "64", "--num-evals", "3",
        "--episode-length", "30", "--num-eval-envs", "4", "--batch-size", "32",
        "--buffer-size", "4000"]


def _python(code: str, timeout=900):
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                          text=True, timeout=timeout, env=FOUR)


def _cli(*args, timeout=900):
    return subprocess.run([sys.executable, "-m", "srlar_jax.train", *args], capture_output=True,
                          text=True, timeout=timeout, env=FOUR)


def test_config_refuses_a_device_count_that_does_not_divide_the_batches():
    with pytest.raises(config_lib.ConfigError, match="'num_envs'.*3 devices"):
        config_lib.preset("hopper", "demo", num_envs=16, devices=3, num_eval_envs=3,
                          batch_size=255, buffer_size=19998, protocol="fast")
    with pytest.raises(config_lib.ConfigError, match="'batch_size'"):
        config_lib.preset("hopper", "demo", devices=4, batch_size=250, protocol="fast")
    with pytest.raises(config_lib.ConfigError, match="'seed_devices'"):
        config_lib.preset("hopper", "demo", devices=4, seed_devices=3, protocol="fast")
    with pytest.raises(config_lib.ConfigError, match="'seed_devices'.*num_seeds"):
        config_lib.preset("hopper", "demo", devices=4, seed_devices=2, num_seeds=3, protocol="fast")
    assert config_lib.preset("hopper", "demo", devices=4, seed_devices=2, num_seeds=2, protocol="fast").data_shards == 2


def test_sharded_gradient_step_equals_one_device_and_replicas_stay_identical():
    r = _python("""
        import json
        import jax, jax.numpy as jnp, numpy as np
        from jax.sharding import NamedSharding, PartitionSpec as P
        from srlar_jax import config as C, parallel, sac as sac_lib, train
        from srlar_jax.replay import Transition

        assert jax.device_count() == 4
        out = {}
        # 1. One SAC update on a batch split over 4 devices == the same batch on one.
        sac = sac_lib.make_sac(5, 2, sac_lib.SACConfig(policy_hidden=(16,), critic_hidden=(16,)))
        k = jax.random.split(jax.random.PRNGKey(0), 8)
        b = 64
        batch = Transition(jax.random.normal(k[0], (b, 5)), jax.random.uniform(k[1], (b, 2), minval=-1),
                           jax.random.normal(k[2], (b,)), jax.random.normal(k[3], (b, 5)),
                           (jax.random.uniform(k[4], (b,)) < 0.1).astype(jnp.float32),
                           jnp.zeros(b), jnp.zeros(b), jnp.zeros(b), jnp.zeros(b), jnp.zeros(b))
        state = sac.init(k[5])
        state = state.replace(normalizer=state.normalizer.update(batch.obs))
        one, _ = jax.jit(sac.update)(state, batch, k[6])
        mesh = jax.sharding.Mesh(np.asarray(jax.devices()), ("data",))
        rows, rep = NamedSharding(mesh, P("data")), NamedSharding(mesh, P())
        sharded_batch = jax.device_put(batch, rows)
        assert len(sharded_batch.obs.sharding.device_set) == 4
        four, _ = jax.jit(sac.update, in_shardings=(rep, rows, rep), out_shardings=rep)(
            jax.device_put(state, rep), sharded_batch, k[6])
        diff = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))), (one.policy_params, one.q_params),
                            (four.policy_params, four.q_params))
        out["grad_max_abs_diff"] = max(jax.tree.leaves(diff))
        out["param_change"] = max(jax.tree.leaves(jax.tree.map(
            lambda a, b: float(jnp.max(jnp.abs(a - b))), state.q_params, one.q_params)))

        # 2. A trainer over a (seeds 2) x (data 2) mesh: two chunks, one trace, replicas equal.
        cfg = C.preset("probe", "demo", "train", num_envs=8, total_env_steps=600, batch_size=32,
                       buffer_size=4000, min_replay_size=64, num_evals=3, num_eval_envs=4,
                       num_seeds=2, episode_length=30, devices=4, seed_devices=2, protocol="fast")
        trainer = train.make_trainer(cfg, mesh=parallel.make_mesh(cfg))
        start, chunk = train.compiled_seed_functions(trainer)
        rs, _ = chunk(start(train.seed_keys(cfg)), train.prefill_flag(trainer, True))
        for _ in range(2):
            rs, m = chunk(rs, train.prefill_flag(trainer, False))
        out["traces"] = train.TRACE_COUNTS["run_chunk"]
        out["obs_spec"] = list(rs.env_state.obs.sharding.spec)
        out["buffer_spec"] = list(rs.buffer.data.obs.sharding.spec)
        out["finite"] = bool(np.all(np.isfinite(np.asarray(m["eval/return"]))))
        # Every replicated leaf: the shards that hold the same seeds hold the same values.
        unequal = 0
        for leaf in jax.tree.leaves((rs.sac.policy_params, rs.sac.q_params, rs.sac.log_alpha,
                                     rs.sac.normalizer)):
            by_index = {}
            for s in leaf.addressable_shards:
                by_index.setdefault(str(s.index), []).append(np.asarray(s.data))
            for group in by_index.values():
                assert len(group) == 2  # two data replicas per seed block
                unequal += int(not all(np.array_equal(group[0], g) for g in group[1:]))
        out["unequal_replicas"] = unequal
        out["seeds_differ"] = bool(np.any(np.asarray(jax.tree.leaves(rs.sac.policy_params)[0][0])
                                          != np.asarray(jax.tree.leaves(rs.sac.policy_params)[0][1])))
        print("RESULT", json.dumps(out))
    """)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    out = json.loads(r.stdout.split("RESULT", 1)[1])
    assert out["param_change"] > 1e-4  # the update did something
    assert out["grad_max_abs_diff"] < 1e-5
    assert out["traces"] == 1
    assert out["obs_spec"] == ["seeds", "data"]
    assert out["buffer_spec"] == ["seeds", "data"]
    assert out["finite"] and out["seeds_differ"]
    assert out["unequal_replicas"] == 0


@pytest.mark.slow  # 3-4 minutes on 2 cores
def test_cli_runs_on_4_devices_and_resumes_on_2(tmp_path):
    run = tmp_path / "run"
    r = _cli(*TINY, "--devices", "8", "--num-eval-envs", "8", "--run-dir", str(run))
    assert r.returncode == 2 and "devices=8 but JAX sees 4" in r.stderr and not run.exists()
    # Stopped by the time limit after its first chunk, on 4 devices...
    # (The chunk and its evaluation as one program here; the resume below compiles them apart,
    # the default: both of the CLI's ways through the mesh.)
    r = _cli(*TINY, "--devices", "4", "--no-split-evaluation", "--time-limit", "1",
             "--run-dir", str(run))
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["stopped_by_time_limit"] and summary["chunks_completed"] == 1
    # ...then finished on 2: the buffer is re-laid out, config.json records the new layout.
    # With the chunk's evaluation compiled apart (the default): its programs laid out over the
    # mesh too.
    r = _cli(*TINY, "--devices", "2", "--resume", str(run))
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "re-laid out from 4 to 2" in r.stdout
    summary = json.loads((run / "summary.json").read_text())
    assert not summary["stopped_by_time_limit"] and summary["chunks_completed"] == 3
    assert summary["evaluate_compile_seconds"] > 0
    assert json.loads((run / "config.json").read_text())["config"]["devices"] == 2
    rows = (run / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 3  # header + one row per chunk (one seed)


# The CLI with process 1 held back 35 s after `jax.distributed.initialize`: longer than the
# 30 s Gloo gives a collective's first set-up, so it passes only if the processes wait for each
# other before their first collective (`parallel.barrier`). Without that wait the run fails
# as it once did in CI, where two processes compiling on two cores drifted that far apart.
_LAGGING_CLI = (
    "import sys, time, jax\n"
    "from srlar_jax import cli, train as train_lib\n"
    "make = train_lib.make_trainer\n"
    "def lagging(*a, **k):\n"
    "    time.sleep(35 if jax.process_index() == 1 else 0)\n"
    "    return make(*a, **k)\n"
    "train_lib.make_trainer = lagging\n"
    "raise SystemExit(cli.main(sys.argv[1:]))\n")


@pytest.mark.slow  # 3 minutes on 2 cores
def test_cli_runs_as_two_processes_of_two_devices(tmp_path):
    """Multi-host on one machine: 2 processes x 2 host devices (gloo collectives), one
    coordinator, one process well behind the other; process 0 writes the run directory."""
    import socket

    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    run = tmp_path / "run"
    two = {**FOUR, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    procs = [subprocess.Popen(
        [sys.executable, "-c", _LAGGING_CLI, *TINY, "--devices", "4", "--coordinator",
         f"localhost:{port}", "--num-processes", "2", "--process-id", str(i), "--run-dir", str(run)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=two) for i in range(2)]
    outs = [p.communicate(timeout=900)[0] for p in procs]
    for p, out in zip(procs, outs):
        assert p.returncode == 0, out[-3000:]
    assert all("4 cpu device(s)" in out and "[chunk 3/3]" in out for out in outs)
    rows = (run / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 3  # written once, by process 0
    assert (run / "policy").is_dir() and (run / "pretrained" / "anchors").is_dir()
    assert json.loads((run / "summary.json").read_text())["chunks_completed"] == 3
