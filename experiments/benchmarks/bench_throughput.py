"""Throughput benchmark: our MJX models and SAC trainer against Brax's, in one process.

Run on one GPU (everything runs on `jax.devices()[0]`):

    python3 experiments/benchmarks/bench_throughput.py --out $OUT/bench.json
    python3 experiments/benchmarks/bench_throughput.py --out $OUT/bench.json --env-sizes 1024 4096 16384 \
        --sac-steps 3000000 [--seeds 1 2] [--skip-brax-sac]

and, as a smoke test on a CPU (a few minutes), with tiny sizes:

    python experiments/benchmarks/bench_throughput.py --out /tmp/bench.json --env-sizes 8 16 \
        --other-env-sizes 8 --min-seconds 0.5 --scan-steps 20 --sac-steps 4000 \
        --sac-num-envs 16 --sac-batch 64 --min-replay-size 256 --max-replay-size 20000 \
        --hidden 32 32 --episode-length 50 --num-eval-envs 4 --seeds 1 2

Each section can be skipped (--skip-env-steps, --skip-brax-sac, --skip-our-sac), e.g. to split
a run that would not fit one time limit.

It measures three things and writes them all (with versions, device and settings) to --out,
rewritten after each section so that a run cut short keeps what it finished:

1. Raw env-step throughput, the physics limit. For each task and batch size, a vmapped batch
   (64 reset envs, tiled) is stepped with uniform random actions inside a jitted `lax.scan` of
   --scan-steps steps; every timed call starts again from the same reset batch (no auto-reset,
   no policy), and calls repeat until --min-seconds have been measured after a warm-up call.
   Compile times are reported beside the rates (one compile per task, model and size).
   Done for our model (`srlar_jax.envs.make(task, "train")`) and for Brax's bundled model
   (`brax.envs.get_environment(task, backend="mjx")`, raw, no wrappers); the ratio is
   ours / Brax's.
2. SAC training throughput on our training-phase Ant at the same settings: Brax's own trainer
   (`brax.training.agents.sac.train.train`) against ours (`srlar_jax.train`), for --sac-steps
   env steps each: time to the first training step, steady env steps/s and the final eval
   return. Ours starts as the CLI does, its chunk program compiling in a thread beside init
   (`compile_beside_init`; result files without it compiled after init), then running the
   prefill as its first call (`prefill_seconds`; result files without it, from before
   experiments/results/2026-12-20-cpu-prefill-in-chunk, ran the prefill in init's program). Our trainer can also be timed with several vmapped
   seeds (--seeds 1 2).
3. Peak device memory (`memory_stats()`, where the backend reports it; None on a CPU). The peak
   is process-wide and only grows, so the snapshot after each section bounds everything run
   up to that point. Per trainer row, the memory its chunk program holds while it runs
   (XLA's memory analysis of the compiled program).

The trainer table also gives each row's steady env steps/s per seed over the physics limit of
section 1 (our Ant's raw stepping at the same num_envs), where that was measured.
`--table JSON` prints the tables of a result file again (e.g. after the table changed).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import gc
import json
import platform
import sys
import time
import traceback

import jax
import jax.numpy as jnp
import numpy as np

from _args import json_object

TASKS = ("ant", "halfcheetah", "hopper", "walker2d")
# Brax's registry names of the same tasks.
BRAX_NAMES = {"ant": "ant", "halfcheetah": "halfcheetah", "hopper": "hopper",
              "walker2d": "walker2d"}


def log(msg: str) -> None:
    print(msg, flush=True)


# ---------------------------------------------------------------------------------------------
# Compatibility and device helpers.


def install_jax_shims() -> list[str]:
    """Restores `jax.device_put_replicated` (removed from recent JAX; Brax's SAC calls it).

    Its semantics: every leaf gets a new leading axis of size len(devices), slice i living on
    devices[i]; i.e. a stack of copies sharded along axis 0, which is what `jax.pmap` takes
    and what Brax's `_unpmap` (`x.addressable_shards[0].data.squeeze(0)`) reads back.

    The mesh axis must be named like the axis of Brax's pmaps: under the new `jax.pmap` the
    mesh axis name is part of an array's type, and Brax's evaluator feeds its output state back
    into itself, so with any other name the policy params (first from here, later from the
    pmapped training epochs) alternate between two types and every eval recompiles.
    """
    installed = []
    if not hasattr(jax, "device_put_replicated"):
        from brax.training.agents.sac import train as sac_train
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        axis = getattr(sac_train, "_PMAP_AXIS_NAME", "i")

        def device_put_replicated(x, devices):
            devices = list(devices)
            sharding = NamedSharding(Mesh(np.array(devices), (axis,)), PartitionSpec(axis))
            stack = lambda a: jnp.stack([jnp.asarray(a)] * len(devices))
            return jax.tree.map(lambda a: jax.device_put(stack(a), sharding), x)

        jax.device_put_replicated = device_put_replicated
        installed.append(f"jax.device_put_replicated (mesh axis {axis!r})")
    return installed


def package_versions() -> dict:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for name in ("jax", "jaxlib", "brax", "mujoco", "mujoco-mjx", "flax", "optax"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def memory_snapshot() -> dict | None:
    """Device 0's memory figures in bytes, or None where the backend reports none (CPU)."""
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # some backends raise instead of returning None
        return None
    if not stats:
        return None
    keys = ("peak_bytes_in_use", "bytes_in_use", "bytes_limit", "largest_alloc_size")
    return {k: int(stats[k]) for k in keys if k in stats}


def release_memory() -> None:
    """Drops compiled programs and dead buffers between benchmarks."""
    gc.collect()
    jax.clear_caches()
    gc.collect()


def _gib(n) -> str:
    return "n/a" if n is None else f"{n / 2**30:.2f} GiB"


def program_memory_bytes(compiled) -> int | None:
    """Device memory a compiled program needs while it runs: its arguments (the run state,
    replay buffer included), outputs and scratch, less the outputs that reuse argument
    buffers; None where the backend gives no memory analysis."""
    try:
        m = compiled.memory_analysis()
        return int(m.argument_size_in_bytes + m.output_size_in_bytes
                   + m.temp_size_in_bytes - m.alias_size_in_bytes)
    except Exception:  # backends without it raise or return None
        return None


# ---------------------------------------------------------------------------------------------
# 1. Raw env-step throughput.


def reset_batch(env, base: int = 64, seed: int = 0):
    """A function n -> n reset states: `base` envs are reset once (one compile per model) and
    tiled to any n, so the sizes of one model share a single reset compile."""
    t0 = time.perf_counter()
    base_state = jax.block_until_ready(
        jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(seed), base)))
    seconds = time.perf_counter() - t0

    def make(n: int):
        idx = jnp.arange(n) % base
        return jax.block_until_ready(jax.tree.map(lambda x: x[idx], base_state))

    return make, seconds


def time_env_steps(env, state0, scan_steps: int, min_seconds: float, seed: int = 0) -> dict:
    """Steps/s of `env` (a brax Env, unbatched) from the batched reset state `state0`."""
    num_envs = state0.obs.shape[0]
    v_step, action_size = jax.vmap(env.step), env.action_size

    def rollout(state, key):
        def body(s, k):
            a = jax.random.uniform(k, (num_envs, action_size), minval=-1.0, maxval=1.0)
            return v_step(s, a), ()
        state, _ = jax.lax.scan(body, state, jax.random.split(key, scan_steps))
        return state.obs, state.reward  # a small output: enough to block on

    key = jax.random.PRNGKey(seed)
    t1 = time.perf_counter()
    compiled = jax.jit(rollout).lower(state0, key).compile()
    t2 = time.perf_counter()
    jax.block_until_ready(compiled(state0, jax.random.fold_in(key, 0)))  # warm-up
    t3 = time.perf_counter()
    calls, start = 0, time.perf_counter()
    while True:
        out = compiled(state0, jax.random.fold_in(key, calls + 1))
        jax.block_until_ready(out)
        calls += 1
        elapsed = time.perf_counter() - start
        if elapsed >= min_seconds:
            break
    steps = calls * scan_steps * num_envs
    finite = bool(np.all(np.isfinite(np.asarray(out[0]))))
    return {"steps_per_second": steps / elapsed, "measured_seconds": elapsed,
            "measured_env_steps": steps, "calls": calls, "scan_steps": scan_steps,
            "compile_seconds": t2 - t1, "warmup_seconds": t3 - t2, "final_obs_finite": finite}


def bench_env_steps(args) -> list[dict]:
    from brax import envs as brax_envs
    from srlar_jax import envs as our_envs

    builders = {"ours": lambda task: our_envs.make(task, "train", model="brax"),
                "brax": lambda task: brax_envs.get_environment(BRAX_NAMES[task], backend="mjx")}
    rows = []
    for task in args.tasks:
        sizes = args.env_sizes if task == "ant" else args.other_env_sizes
        task_rows = [{"task": task, "num_envs": n} for n in sizes]
        for name, build in builders.items():
            try:
                env = build(task)
                make_state, reset_s = reset_batch(env)
            except Exception as e:  # record and go on: one failure must not end the run
                err = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()}
                log(f"  {task} {name}: FAILED {err['error']}")
                for row in task_rows:
                    row[name] = err
                continue
            for row in task_rows:
                n = row["num_envs"]
                try:
                    r = {"reset_seconds_shared": reset_s,
                         **time_env_steps(env, make_state(n), args.scan_steps, args.min_seconds)}
                except Exception as e:
                    r = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()}
                    log(f"  {task} x{n} {name}: FAILED {r['error']}")
                else:
                    log(f"  {task:12s} x{n:<6d} {name:4s}: {r['steps_per_second'] / 1e6:8.3f}M "
                        f"steps/s (compile {r['compile_seconds']:.1f}s, "
                        f"{r['calls']} calls in {r['measured_seconds']:.1f}s)")
                row[name] = r
            del env, make_state
            release_memory()
        for row in task_rows:
            o, b = row["ours"].get("steps_per_second"), row["brax"].get("steps_per_second")
            row["ratio_ours_to_brax"] = o / b if o and b else None
        rows.extend(task_rows)
    return rows


# ---------------------------------------------------------------------------------------------
# 2a. Brax's SAC trainer on our env.


def brax_training_env(task: str):
    """Our training-phase env, adapted to Brax's training wrappers.

    Brax's `train` wraps the env in VmapWrapper -> EpisodeWrapper -> AutoResetWrapper. Two
    things of ours clash with EpisodeWrapper, which owns `info["steps"]` / `info["truncation"]`
    and computes `steps = <state after the inner step>.info["steps"] + action_repeat`:

    - our `step` already increments `info["steps"]`, so the count would rise by 2 per step and
      episodes would be cut at half the time limit; the adapter hands back the *incoming* step
      count, so that EpisodeWrapper's increment is the only one;
    - our `step` also sets `done` at our own time limit, and EpisodeWrapper then records
      `truncation = 1 - done` = 0 for those steps (they would look like terminations to SAC);
      we build our env with a time limit that is never reached, so our `done` is termination
      only and EpisodeWrapper alone applies --episode-length and sets `truncation`.

    Everything else (reward = task reward, termination on leaving the training distribution,
    observations, physics) is exactly our env's.
    """
    from brax.envs.base import Wrapper
    from srlar_jax import envs as our_envs

    class StepCountFromBrax(Wrapper):
        def step(self, state, action):
            nstate = self.env.step(state, action)
            return nstate.replace(info={**nstate.info, "steps": state.info["steps"]})

    return StepCountFromBrax(our_envs.make(task, "train", episode_length=2**30, model="brax"))


def check_brax_adapter(task: str = "ant", episode_length: int = 3, n_steps: int = 7) -> dict:
    """Steps the adapted env through Brax's `wrap` and checks the episode bookkeeping: the step
    count rises by one per step and, unless the env terminated, the time limit sets done and
    truncation at exactly `episode_length` steps, then the env auto-resets."""
    from brax.envs.wrappers import training as brax_training

    env = brax_training.wrap(brax_training_env(task), episode_length=episode_length)

    def run(key):
        state = env.reset(jax.random.split(key, 2))
        def body(s, _):
            s = env.step(s, jnp.zeros((2, env.action_size)))
            return s, (s.info["steps"], s.done, s.info["truncation"])
        return jax.lax.scan(body, state, None, length=n_steps)[1]

    steps, done, trunc = map(np.asarray, jax.jit(run)(jax.random.PRNGKey(0)))
    # Zero actions from a standing Ant: no termination within a few steps.
    expected_steps = np.array([(t % episode_length) + 1 for t in range(n_steps)], np.float32)
    expected_trunc = (expected_steps == episode_length).astype(np.float32)
    ok = (np.all(steps == expected_steps[:, None]) and np.all(done == expected_trunc[:, None])
          and np.all(trunc == expected_trunc[:, None]))
    result = {"ok": bool(ok), "steps": steps[:, 0].tolist(), "done": done[:, 0].tolist(),
              "truncation": trunc[:, 0].tolist(), "expected_steps": expected_steps.tolist()}
    if not ok:
        raise AssertionError(f"Brax wrapper bookkeeping on our env is wrong: {result}")
    return result


def bench_brax_sac(args) -> dict:
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as sac_train

    env = brax_training_env("ant")
    records = []
    t_start = time.perf_counter()

    def progress(step, metrics):
        records.append({
            "wall_seconds": time.perf_counter() - t_start, "env_steps": int(step),
            **{k: float(np.asarray(v)) for k, v in metrics.items()
               if np.ndim(v) == 0 and np.issubdtype(np.asarray(v).dtype, np.number)}})
        r = records[-1]
        log(f"  brax sac: step {r['env_steps']:>9d} at {r['wall_seconds']:7.1f}s, eval return "
            f"{r.get('eval/episode_reward', float('nan')):8.1f}"
            + (f", training sps {r['training/sps']:.0f}" if "training/sps" in r else ""))

    settings = dict(
        num_timesteps=args.sac_steps, episode_length=args.episode_length,
        num_envs=args.sac_num_envs, num_eval_envs=args.num_eval_envs,
        learning_rate=args.learning_rate, discounting=args.discount, seed=0,
        batch_size=args.sac_batch, num_evals=args.num_evals, normalize_observations=True,
        reward_scaling=args.reward_scaling, tau=0.005, min_replay_size=args.min_replay_size,
        max_replay_size=args.max_replay_size, grad_updates_per_step=args.grad_updates,
        deterministic_eval=True, max_devices_per_host=1)
    network_factory = functools.partial(sac_networks.make_sac_networks,
                                        hidden_layer_sizes=tuple(args.hidden))
    sac_train.train(environment=env, network_factory=network_factory, progress_fn=progress,
                    **settings)
    total = time.perf_counter() - t_start
    return {"settings": {**settings, "hidden_layer_sizes": list(args.hidden),
                         "alpha_learning_rate": 3e-4, "init_alpha": 1.0,
                         "env": "srlar_jax ant/train via brax_training_env (see docstring)"},
            "total_seconds": total, "progress": records, **summarize_brax(records)}


def summarize_brax(records: list[dict]) -> dict:
    """Brax calls progress_fn after its initial eval (step 0), then after each training epoch
    (which is followed by an eval). Steady throughput: env steps over wall time between the
    callbacks after the first epoch (evals included, as in ours); Brax's own `training/sps`
    (evals excluded) of those epochs is reported beside it."""
    out = {"time_to_first_callback": records[0]["wall_seconds"] if records else None,
           "final_eval_return": records[-1].get("eval/episode_reward") if records else None,
           "steady_env_steps_per_second": None, "steady_training_sps_brax": None,
           "time_to_first_step_estimate": None}
    if len(records) >= 3:
        a, b = records[1], records[-1]
        out["steady_env_steps_per_second"] = ((b["env_steps"] - a["env_steps"])
                                              / (b["wall_seconds"] - a["wall_seconds"]))
        sps = [r["training/sps"] for r in records[2:] if "training/sps" in r]
        if sps:
            steady = float(np.mean(sps))
            out["steady_training_sps_brax"] = steady
            # The first epoch ends at callback 1 after its eval; its steps at the steady rate
            # take steps/steady, the rest of that stretch is prefill + compile (+ the initial
            # eval before callback 0): an estimate of when the first training step ran.
            first = records[1]
            out["time_to_first_step_estimate"] = (
                first["wall_seconds"] - first.get("eval/epoch_eval_time", 0.0)
                - first["env_steps"] / steady)
    return out


# ---------------------------------------------------------------------------------------------
# 2b. Our SAC trainer.


def our_config(args, num_seeds: int, method: str = "sac", encoder_update_every: int = 1):
    """Our trainer at the benchmark's settings: the training phase (method "sac") or SRL-AR
    retraining (method "srlar": phase recover from the shipped pi_pre, same SAC settings)."""
    from srlar_jax import config as config_lib
    from srlar_jax.sac import SACConfig

    # Brax's num_evals counts its initial eval at step 0; it then splits training into
    # num_evals - 1 epochs, each followed by an eval. Our chunks are that: num_evals - 1 chunks.
    phase = "train" if method == "sac" else "recover"
    base = config_lib.preset("ant", "full", phase=phase, protocol="fast")
    return config_lib.preset(
        "ant", "full", phase=phase, num_envs=args.sac_num_envs, num_seeds=num_seeds,
        retrain=dataclasses.replace(base.retrain, method=method,
                                    encoder_update_every=encoder_update_every),
        batch_size=args.sac_batch, grad_updates_per_iteration=args.grad_updates,
        total_env_steps=args.sac_steps, min_replay_size=args.min_replay_size,
        buffer_size=args.max_replay_size, num_evals=max(args.num_evals - 1, 1),
        num_eval_envs=args.num_eval_envs, episode_length=args.episode_length,
        sac=SACConfig(reward_scaling=args.reward_scaling, discount=args.discount,
                      learning_rate=args.learning_rate, alpha_learning_rate=args.alpha_lr,
                      policy_hidden=tuple(args.hidden), critic_hidden=tuple(args.hidden)), protocol="fast")


def bench_our_sac(args, num_seeds: int, method: str = "sac", encoder_update_every: int = 1,
                  xla_options: dict | None = None, split: bool = False) -> dict:
    """Our trainer at the benchmark's settings, started as the CLI starts a run; its programs
    compiled with `xla_options` (XLA options of ours alone: Brax's trainer keeps the
    defaults), None for the defaults; `split`: the evaluation a program of its own, as the
    CLI's --split-evaluation makes it."""
    from srlar_jax import pretrained, runner, train as train_lib

    cfg = our_config(args, num_seeds, method, encoder_update_every)
    t0 = time.perf_counter()
    initial = (pretrained.load(cfg.retrain.pretrained, cfg)[0]
               if cfg.phase == "recover" else None)
    trainer = train_lib.make_trainer(cfg, initial)
    start, chunk = train_lib.compiled_seed_functions(trainer)
    if split:
        chunk, evaluate = train_lib.compiled_chunk_parts(trainer)
    keys = train_lib.seed_keys(cfg)
    t1 = time.perf_counter()
    # Started as the CLI starts a run: the chunk program compiles in a thread beside start's
    # compile and run (networks, an empty buffer), then its first call is the prefill; with
    # --split-evaluation the evaluation's program compiles after it, beside the first chunk.
    abstract = jax.eval_shape(start, keys)
    compiling = runner.BackgroundCompile(
        (chunk, (abstract, train_lib.abstract_flag())),
        *([(evaluate, (abstract.sac, keys))] if split else []),
        compiler_options=xla_options or None)
    start = start.lower(keys).compile(xla_options or None)
    rs = jax.block_until_ready(start(keys))
    t2 = time.perf_counter()
    chunk, t_compile = compiling.result()
    step, chunks = runner.ChunkStep(chunk, compiling, split, trainer), []
    t_ready = time.perf_counter()
    rs = step.prefill(rs)
    t3 = time.perf_counter()
    program_bytes = program_memory_bytes(chunk)
    log(f"  ours ({num_seeds} seed(s)): build {t1 - t0:.1f}s, init {t2 - t1:.1f}s, "
        f"compile {t_compile:.1f}s (beside init), prefill {t3 - t_ready:.1f}s; first training "
        f"step at {t3 - t0:.1f}s")
    for c in range(cfg.num_chunks):
        tc = time.perf_counter()
        rs, m = step(rs)
        m = jax.device_get(m)
        dt = time.perf_counter() - tc
        rec = {"chunk": c + 1, "seconds": dt, "wall_seconds": time.perf_counter() - t0,
               "env_steps": int(np.asarray(m["env_steps"])[0]),
               "eval_return": [float(x) for x in np.asarray(m["eval/return"])],
               "train_return": [float(x) for x in np.asarray(m["train/return"])]}
        chunks.append(rec)
        log(f"  ours ({num_seeds} seed(s)): chunk {c + 1}/{cfg.num_chunks} step "
            f"{rec['env_steps']:>9d} in {dt:6.1f}s, eval return {np.mean(rec['eval_return']):8.1f}")
    total = time.perf_counter() - t0
    steady = None
    if len(chunks) >= 2:  # chunks after the first; env_steps is per seed
        steps = chunks[-1]["env_steps"] - chunks[0]["env_steps"]
        steady = steps * num_seeds / sum(r["seconds"] for r in chunks[1:])
    else:
        steps0 = chunks[0]["env_steps"] - cfg.prefill_iterations * cfg.steps_per_iteration
        steady = steps0 * num_seeds / chunks[0]["seconds"]
    del rs
    return {"num_seeds": num_seeds, "method": method,
            "encoder_update_every": encoder_update_every, "xla_options": xla_options or {},
            "config": dataclasses.asdict(cfg),
            "build_seconds": t1 - t0, "init_seconds": t2 - t1, "compile_seconds": t_compile,
            "prefill_seconds": t3 - t_ready,
            "split_evaluation": split, "evaluate_compile_seconds": step.evaluate_compile_seconds,
            "compile_beside_init": True, "time_to_first_step": t3 - t0,
            "program_memory_bytes": program_bytes, "total_seconds": total,
            "steady_env_steps_per_second": steady,
            "steady_env_steps_per_second_per_seed": steady / num_seeds,
            "final_eval_return": float(np.mean(chunks[-1]["eval_return"])),
            "final_eval_return_per_seed": chunks[-1]["eval_return"], "chunks": chunks}


# ---------------------------------------------------------------------------------------------
# Reporting.


def _fmt(x, spec=".1f", none="n/a"):
    return none if x is None else format(x, spec)


def env_table(rows: list[dict]) -> str:
    lines = ["| task | num_envs | ours steps/s | Brax steps/s | ours / Brax |",
             "|---|---:|---:|---:|---:|"]
    for r in rows:
        o, b = r["ours"].get("steps_per_second"), r["brax"].get("steps_per_second")
        lines.append(f"| {r['task']} | {r['num_envs']} | {_fmt(o, ',.0f', 'failed')} | "
                     f"{_fmt(b, ',.0f', 'failed')} | {_fmt(r['ratio_ours_to_brax'], '.2f')} |")
    return "\n".join(lines)


def physics_limit(env_rows: list[dict] | None, num_envs: int) -> float | None:
    """Raw env steps/s of our Ant model at `num_envs` (section 1), if that was measured."""
    for r in env_rows or []:
        if r["task"] == "ant" and r["num_envs"] == num_envs:
            return r["ours"].get("steps_per_second")
    return None


def sac_table(brax: dict | None, ours: list[dict], physics: float | None = None) -> str:
    """The trainers' rows. `physics`: raw env steps/s of our Ant at the trainers' num_envs
    (`physics_limit`); each row's env steps/s per seed is divided by it."""
    columns = ["method", "env steps/s", "ratio to Brax SAC", "ratio to physics limit (per seed)",
               "time to first step (s)", "total (s)", "program memory", "final eval return"]
    lines = ["| " + " | ".join(columns) + " |", "|---|" + "---:|" * (len(columns) - 1)]
    empty = " |" * (len(columns) - 2)  # a failed row: name, error, then empty cells
    base = brax.get("steady_env_steps_per_second") if brax else None

    def of_physics(sps):
        return sps / physics if sps and physics else None

    if brax is not None:
        if "error" in brax:
            lines.append(f"| Brax SAC (our Ant) | failed: {brax['error'][:60]} |{empty}")
        else:
            lines.append(
                f"| Brax SAC (our Ant) | {_fmt(base, ',.0f')} | 1.00 | "
                f"{_fmt(of_physics(base), '.2f')} | "
                f"{_fmt(brax['time_to_first_step_estimate'])} (est.; first callback "
                f"{_fmt(brax['time_to_first_callback'])}) | {_fmt(brax['total_seconds'])} | "
                f"n/a | {_fmt(brax['final_eval_return'])} |")
    notes = ["env steps/s: steady rate after the first training segment, evals included; "
             "with several seeds, the sum over seeds.",
             "physics limit: raw stepping of our Ant at the same num_envs (random actions, "
             + ("section 1)." if physics else "not measured in this run)."),
             "program memory: what one chunk program holds while it runs (arguments with the "
             "replay buffer, outputs, scratch), from XLA's memory analysis."]
    if brax is not None and "error" not in brax:
        notes.append(f"Brax's own training/sps over those epochs (evals excluded): "
                     f"{_fmt(brax['steady_training_sps_brax'], ',.0f')}; Brax's time to first "
                     "step is estimated from its callbacks (see summarize_brax).")
    for r in ours:
        what = ("srlar_jax SAC" if r.get("method", "sac") == "sac"
                else f"srlar_jax {r['method']} retraining")
        if r.get("encoder_update_every", 1) != 1:
            what += f" (encoder every {r['encoder_update_every']} updates)"
        if r.get("split_evaluation"):
            what += " (evaluation split off)"
        if r.get("xla_options"):
            what += " (XLA " + ", ".join(f"{k}={v}" for k, v in r["xla_options"].items()) + ")"
        if "error" in r:
            lines.append(f"| {what}, {r['num_seeds']} seed(s) | failed: "
                         f"{r['error'][:60]} |{empty}")
            continue
        sps = r["steady_env_steps_per_second"]
        ratio = sps / base if base else None
        memory = r.get("program_memory_bytes")  # absent from older result files
        lines.append(f"| {what}, {r['num_seeds']} seed(s) | {_fmt(sps, ',.0f')} | "
                     f"{_fmt(ratio, '.2f')} | {_fmt(of_physics(sps / r['num_seeds']), '.2f')} | "
                     f"{_fmt(r['time_to_first_step'])} | {_fmt(r['total_seconds'])} | "
                     f"{'n/a' if memory is None else _gib(memory)} | "
                     f"{_fmt(r['final_eval_return'])} |")
    return "\n".join(lines) + "\n\n" + "\n".join(f"- {n}" for n in notes)


def report(result: dict) -> str:
    """The Markdown tables of a result (as main builds it, or as --out wrote it)."""
    a, tables = result["args"], []
    if "env_steps" in result:
        tables.append("### Raw env-step throughput (random actions)\n\n"
                      + env_table(result["env_steps"]))
    brax, ours = result.get("brax_sac"), result.get("our_sac", [])
    if brax is not None or ours:
        what = "SAC and SRL-AR retraining" if a["srlar_seeds"] else "SAC on our training-phase"
        tables.append(f"### {what} Ant, {a['sac_steps']:,} env steps, {a['sac_num_envs']} envs, "
                      f"batch {a['sac_batch']} x {a['grad_updates']} updates\n\n"
                      + sac_table(brax, ours, physics_limit(result.get("env_steps"),
                                                            a["sac_num_envs"])))
    return "\n\n".join(tables)


# ---------------------------------------------------------------------------------------------
# Main.


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", help="JSON file the results are written to (required unless "
                                 "--table).")
    p.add_argument("--table", metavar="JSON",
                   help="Print the Markdown tables of a result file this script wrote, and exit.")
    g = p.add_argument_group("raw env-step throughput")
    g.add_argument("--env-sizes", "--envs-sizes", type=int, nargs="+",
                   default=[1024, 4096, 16384], help="num_envs values timed for ant.")
    g.add_argument("--other-env-sizes", type=int, nargs="+", default=[4096],
                   help="num_envs values timed for halfcheetah, hopper and walker2d.")
    g.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS,
                   help="Tasks of the raw env-step benchmark.")
    g.add_argument("--scan-steps", type=int, default=200,
                   help="Env steps per jitted lax.scan call (from the same reset batch).")
    g.add_argument("--min-seconds", type=float, default=2.0,
                   help="Measured time per (task, num_envs, model), after a warm-up call.")
    g.add_argument("--skip-env-steps", action="store_true", help="Skip this benchmark.")
    g = p.add_argument_group("SAC training (our training-phase Ant)")
    g.add_argument("--sac-steps", type=int, default=3_000_000,
                   help="Env steps per trainer (and per seed), random prefill included.")
    g.add_argument("--sac-num-envs", type=int, default=2048, help="Parallel envs.")
    g.add_argument("--sac-batch", type=int, default=4096, help="Transitions per gradient step.")
    g.add_argument("--grad-updates", type=int, default=8,
                   help="Gradient steps per env step of all envs (Brax's grad_updates_per_step).")
    g.add_argument("--episode-length", type=int, default=1000, help="Time limit (steps).")
    g.add_argument("--reward-scaling", type=float, default=10.0, help="SAC reward scaling.")
    g.add_argument("--discount", type=float, default=0.97, help="SAC discount.")
    g.add_argument("--learning-rate", type=float, default=6e-4,
                   help="Actor and critic Adam learning rate (both trainers).")
    g.add_argument("--alpha-lr", type=float, default=6e-4,
                   help="Our trainer's temperature learning rate (Brax's is fixed at 3e-4).")
    g.add_argument("--hidden", type=int, nargs="+", default=[256, 256],
                   help="Hidden widths of the actor and critic MLPs (both trainers).")
    g.add_argument("--min-replay-size", type=int, default=8192,
                   help="Transitions collected before training.")
    g.add_argument("--max-replay-size", type=int, default=4_000_000, help="Replay capacity.")
    g.add_argument("--num-evals", type=int, default=4,
                   help="Brax's num_evals (its initial eval at step 0 included); our trainer "
                        "runs num_evals - 1 chunks, each ending in an eval, so both have the "
                        "same training segments.")
    g.add_argument("--num-eval-envs", type=int, default=128, help="Episodes per evaluation.")
    g.add_argument("--seeds", type=int, nargs="+", default=[1],
                   help="Numbers of vmapped seeds our trainer is timed with.")
    g.add_argument("--srlar-seeds", type=int, nargs="*", default=[],
                   help="Numbers of vmapped seeds our SRL-AR retraining (phase recover from the "
                        "shipped Ant pi_pre, same settings) is timed with; none by default.")
    g.add_argument("--srlar-encoder-update-every", type=int, nargs="+", default=[1],
                   help="retrain.encoder_update_every of the SRL-AR runs: each value is timed "
                        "at each of --srlar-seeds (1: the encoder steps on every SAC update; "
                        "--grad-updates: once an iteration).")
    g.add_argument("--our-xla-options", type=json_object, nargs="+", default=[{}],
                   metavar="JSON",
                   help="XLA options of our programs alone, as JSON objects: each of our runs "
                        "is timed once with each (Brax's trainer keeps the defaults), e.g. "
                        "'{}' '{\"xla_gpu_enable_command_buffer\": \"FUSION,CUBLAS,WHILE\"}'.")
    g.add_argument("--evaluation-programs", nargs="+", default=["split"],
                   choices=["joined", "split"],
                   help="How our runs compile a chunk's evaluation, each of our runs timed once "
                        "with each: split, a program of its own compiled beside the first "
                        "chunk (the CLI's default); joined, in the chunk's program (the CLI's "
                        "--no-split-evaluation).")
    g.add_argument("--skip-brax-sac", action="store_true", help="Do not run Brax's trainer.")
    g.add_argument("--skip-our-sac", action="store_true", help="Do not run our trainer.")
    args = p.parse_args(argv)
    if not (args.out or args.table):
        p.error("--out is required (or --table JSON to print a result file's tables)")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.table:
        with open(args.table) as f:
            print(report(json.load(f)))
        return 0
    shims = install_jax_shims()
    dev = jax.devices()[0]
    result = {
        "command": " ".join([sys.executable, *sys.argv]),
        "versions": package_versions(),
        "device": {"platform": dev.platform, "device_kind": dev.device_kind, "str": str(dev),
                   "device_count": jax.device_count()},
        "jax_shims": shims, "args": vars(args), "memory": {"start": memory_snapshot()},
    }

    def save():  # after every section, so a run cut short still leaves its results
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2, default=str)

    log(f"bench_throughput: {dev.platform} {dev.device_kind}; jax {jax.__version__}, "
        f"brax {result['versions']['brax']}; shims {shims or 'none'}")
    t_all = time.perf_counter()

    if not args.skip_env_steps:
        log("== raw env-step throughput (random actions, no resets)")
        t = time.perf_counter()
        result["env_steps"] = bench_env_steps(args)
        result["env_steps_seconds"] = time.perf_counter() - t
        result["memory"]["after_env_steps"] = memory_snapshot()
        save()

    brax_res, ours_res = None, []
    if not args.skip_brax_sac:
        log("== Brax's SAC trainer on our training-phase Ant")
        try:
            result["brax_adapter_check"] = check_brax_adapter()
            brax_res = bench_brax_sac(args)
        except Exception as e:
            brax_res = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()}
            log(f"  FAILED: {brax_res['traceback']}")
        result["brax_sac"] = brax_res
        release_memory()
        result["memory"]["after_brax_sac"] = memory_snapshot()
        save()
    runs = ([("sac", n, 1) for n in args.seeds] if not args.skip_our_sac else []) + [
        ("srlar", n, k) for n in args.srlar_seeds for k in args.srlar_encoder_update_every]
    runs = [(x, xla, ev == "split", *run) for x, xla in enumerate(args.our_xla_options)
            for ev in args.evaluation_programs for run in runs]
    for x, xla, split, method, n, k in runs:
        log(f"== our {'SAC trainer' if method == 'sac' else 'SRL-AR retraining'}, "
            f"{n} seed(s)" + (f", encoder stepping every {k} updates" if k != 1 else "")
            + (", evaluation split off" if split else "")
            + (f", XLA options {xla}" if xla else ""))
        try:
            r = bench_our_sac(args, n, method, k, xla, split)
        except Exception as e:
            r = {"num_seeds": n, "method": method, "encoder_update_every": k,
                 "xla_options": xla, "split_evaluation": split,
                 "error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()}
            log(f"  FAILED: {r['traceback']}")
        ours_res.append(r)
        release_memory()
        result["memory"][f"after_our_{method}_{n}_seeds" + (f"_enc{k}" if k != 1 else "")
                         + ("_split" if split else "") + (f"_xla{x}" if xla else "")] = \
            memory_snapshot()
        result["our_sac"] = ours_res
        save()

    result["total_seconds"] = time.perf_counter() - t_all
    peak = (memory_snapshot() or {}).get("peak_bytes_in_use")
    result["peak_memory_bytes"] = peak

    result["markdown"] = report(result)

    save()
    print(json.dumps(result, indent=2, default=str))
    log("\n" + result["markdown"])
    log(f"\ndevice {dev.device_kind}; peak device memory {_gib(peak)}; total "
        f"{result['total_seconds']:.0f}s; wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
