"""`python -m srlar_jax.train`: the command-line trainer.

    python -m srlar_jax.train --env ant --phase train            # size picked from the devices
    python -m srlar_jax.train --env hopper --size demo --num-seeds 2 --run-dir runs/h
    python -m srlar_jax.train --env ant --help                   # every field, with the preset

The run directory holds `config.json`, `metrics.csv` (a row per chunk and seed),
`checkpoints/` (orbax: the whole run state of the last chunks, buffer and env states included),
`policy/` (the final SAC state of every seed; with `--policy-every N` also `policies/chunk_NNNNN`
every N chunks) and `summary.json`. Each file is written whole or
not at all. `--resume DIR` continues a run that was stopped or killed from its last checkpoint
and ends as the unbroken run would (same parameters and metrics).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime
import json
import math
import os
import pathlib
import shutil
import subprocess
import sys
import textwrap
import threading
import time
import traceback
from typing import Annotated, Literal, Optional

import jax
import numpy as np
import tyro

import srlar_jax
from srlar_jax import checkpoint, config as config_lib, envs, methods, parallel
from srlar_jax import pretrained as pretrained_lib, rundir
from srlar_jax.config import Config, ConfigError


@dataclasses.dataclass(frozen=True)
class Preset:
    """The preset the config's defaults come from."""

    size: Literal["auto"] | config_lib.Size = "auto"
    """Preset size: full (GPU), demo (a CPU run of minutes) or auto (full iff a GPU/TPU is found)."""
    protocol: config_lib.Protocol = "paper"
    """Preset protocol: paper (SeRO's scripts: 1 update of batch 256 per env step, 1M env steps,
    SeRO's model, no normaliser; the demo size shortens it) or fast (many envs, few updates per
    env step, the brax model)."""


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """Where the run goes, how it is saved and resumed, and the machine it runs on."""

    run_dir: Optional[str] = None
    """Where the run is written; default runs/<env>-<phase>-<time>."""
    overwrite: bool = False
    """Replace an existing, non-empty run directory."""
    init_from: Optional[str] = None
    """Warm start: a pretrained directory (a run's pretrained/, with pretrained.json) or
    "shipped" for the policy shipped for --env. Networks and normaliser are loaded, optimiser
    states and the buffer start fresh."""
    keep_checkpoints: int = 2
    """Chunk checkpoints kept in run_dir/checkpoints."""
    checkpoint_every: int = 1
    """Checkpoint the whole run state (replay buffer included: ~1 GB per seed for a full Ant
    run) every this many chunks, after the last one, and when the time limit stops the run."""
    policy_every: int = 0
    """Also keep the SAC state of every seed (networks, optimiser states, temperature: a few MB,
    no buffer) after every this many chunks, as run_dir/policies/chunk_NNNNN, to probe how the
    policy changed during the run (e.g. experiments/probe_kl_balance.py). 0: only the final
    policy/."""
    resume: Optional[str] = None
    """Continue the run in this directory from its last checkpoint. The command's config must
    equal the run's config.json (the differing fields are named otherwise)."""
    coordinator: Optional[str] = None
    """Multi-host: the coordinator's host:port for `jax.distributed.initialize` (with
    --num-processes and --process-id); left out, a SLURM job of several tasks is detected."""
    num_processes: Optional[int] = None
    """Multi-host: the number of processes (hosts) of the job."""
    process_id: Optional[int] = None
    """Multi-host: this process's index; process 0 writes the run directory."""
    compile_cache: str = os.environ.get("JAX_COMPILATION_CACHE_DIR") or "~/.cache/srlar_jax/xla"
    """JAX's persistent compilation cache: a rerun of the same config on the same machine loads
    its compiled programs from here instead of compiling them again. "none" turns it off.
    Defaults to $JAX_COMPILATION_CACHE_DIR where that is set."""
    split_evaluation: bool = True
    """Compile each chunk's evaluation as a program of its own (`train.compiled_chunk_parts`),
    after the training program, so the first training step waits only on the training
    program's compile; --no-split-evaluation compiles the two as one program. Timings:
    docs/design-notes.md."""
    time_limit: Optional[float] = None
    """Stop before a chunk that would end past this many seconds of wall clock (compile
    included, judged by the last chunk's time); the run is then saved with the chunks it
    completed, summary.json says it was stopped, and `--resume` continues it."""
    verbose: bool = False
    """Show the dependencies' start-up messages (mujoco's "Failed to import warp", Brax's
    maintenance warning), which the command drops otherwise."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class Args:
    """Train SAC on a task (--phase train: pi_pre) or retrain pi_pre from upside-down starts
    (--phase recover, the default) with --retrain.method. Most runs set only --env, --phase,
    --retrain.method, --size, --total-env-steps, --num-seeds, --run-dir and --time-limit."""

    config: Annotated[Config, tyro.conf.arg(name="")]
    preset: Annotated[Preset, tyro.conf.arg(name="")] = Preset()
    run: Annotated[RunOptions, tyro.conf.arg(name="")] = RunOptions()

    def __getattr__(self, name):  # args.size, args.run_dir, ...: the groups' fields
        if not name.startswith("__"):
            for group in ("preset", "run"):
                part = object.__getattribute__(self, group)
                if name in {f.name for f in dataclasses.fields(part)}:
                    return getattr(part, name)
        raise AttributeError(name)


class UsageError(ValueError):
    """Bad command-line input; main prints it on one line and exits with status 2."""


def _pre_parse(argv):
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--env", default="ant")
    p.add_argument("--phase", default="recover")
    p.add_argument("--size", default="auto")
    p.add_argument("--protocol", default="paper")
    p.add_argument("--retrain.method", dest="method", default="srlar")
    p.add_argument("--coordinator", default=None)
    p.add_argument("--num-processes", type=int, default=None)
    p.add_argument("--process-id", type=int, default=None)
    known, _ = p.parse_known_args(argv)
    return known


def git_revision(path: pathlib.Path | None = None) -> str:
    """HEAD's short hash for the code in `path` (this package by default), with "-dirty" when
    a tracked file there differs from HEAD: then the hash alone does not name the code that
    ran (an uncommitted change, or a copy of a newer working tree over an older .git, as on
    the device machine). "unknown" outside a git checkout."""
    cwd = path or pathlib.Path(__file__).parent
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, cwd=cwd, timeout=5).stdout.strip()
        if not head:
            return "unknown"
        diff = subprocess.run(["git", "diff", "--quiet", "HEAD", "--", "."], cwd=cwd,
                              capture_output=True, timeout=10)
        return head + ("-dirty" if diff.returncode == 1 else "")
    except Exception:
        return "unknown"


def _fmt_steps(n: float) -> str:
    return f"{n / 1e6:.2f}M" if n >= 1e6 else f"{n / 1e3:.1f}k" if n >= 1e3 else f"{n:.0f}"


_COMPILE_TIMES = "srlar_jax-compile-seconds.json"


def _compile_key(cfg) -> str:
    return (f"{jax.default_backend()}/{cfg.env}/{cfg.model}/{cfg.phase}/"
            f"{cfg.retrain.method if cfg.phase == 'recover' else 'sac'}")


def _compile_notice(cache: str, cfg) -> str:
    """What the compile will cost: the longest compile of a run like this one on this machine."""
    try:
        last = json.loads((pathlib.Path(cache).expanduser() / _COMPILE_TIMES).read_text())
        n = float(last[_compile_key(cfg)])
        guess = f"up to about {n:.0f} s (the longest compile of a run like it here)"
    except (OSError, ValueError, KeyError, TypeError):
        guess = "a minute or two" if jax.default_backend() == "cpu" else "about a minute"
    return (f"the first run of a config on this machine takes {guess}; a rerun of the same "
            "config loads it from the compile cache")


def _record_compile_time(cache: str, cfg, seconds: float) -> None:
    """Keeps the longest compile time of a run like `cfg` for the next notice (a load from the
    cache is shorter and does not replace it)."""
    if cache.lower() == "none" or seconds < 5:
        return
    path = pathlib.Path(cache).expanduser() / _COMPILE_TIMES
    try:
        times = json.loads(path.read_text()) if path.exists() else {}
        key = _compile_key(cfg)
        times[key] = max(round(seconds, 1), float(times.get(key, 0.0)))
        checkpoint.write_json(path, times)
    except (OSError, ValueError, TypeError):
        pass


def _method_means(values, seed_methods, fmt: str) -> str:
    """"srlar 1.0 / sac 2.0": each method's mean of per-seed `values`, in the order of the
    methods' blocks."""
    values, of = np.asarray(values), np.asarray(seed_methods)
    return " / ".join(f"{m} {format(values[of == m].mean(), fmt)}" for m in dict.fromkeys(seed_methods))


def _per_method(cfg) -> str:
    n = cfg.num_seeds // len(cfg.retrain.methods)
    return f"{n} seed" + ("s" if n > 1 else "")


def _fmt_time(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def _prog() -> str:
    """The command as the user typed it, for usage lines."""
    name = pathlib.Path(sys.argv[0]).name if sys.argv and sys.argv[0] else ""
    if name in ("train.py", "__main__.py", "cli.py", "-c", ""):
        return "python -m srlar_jax.train"
    return name


def _join_help_lines() -> None:
    """Lets tyro rewrap the fields' docstrings: it joins a docstring's hand-wrapped lines only
    where a line starts with a letter, and our docstrings' continuation lines start indented,
    so each hand break stayed in --help. Dedenting those lines first fixes that (for this
    process's tyro, and idempotently)."""
    from tyro import _strings

    join = _strings.remove_single_line_breaks
    if getattr(join, "_srlar_dedents", False):
        return

    def dedented_join(text: str) -> str:
        first, _, rest = text.partition("\n")
        return join(first + ("\n" + textwrap.dedent(rest) if rest else ""))

    dedented_join._srlar_dedents = True
    _strings.remove_single_line_breaks = dedented_join


def parse(argv=None, pre=None) -> tuple[Args, str]:
    """(Args, the size note); `pre` is `_pre_parse(argv)` if the caller already has it."""
    _join_help_lines()
    argv = list(sys.argv[1:] if argv is None else argv)
    pre = pre or _pre_parse(argv)
    if pre.env not in envs.known_envs():
        raise UsageError(f"unknown env {pre.env!r}; known envs: {', '.join(envs.known_envs())}")
    if pre.size not in ("auto", *config_lib.SIZES):
        raise UsageError(f"--size must be auto, full or demo, got {pre.size!r}")
    if pre.protocol not in config_lib.PROTOCOLS:
        raise UsageError(f"--protocol must be one of {', '.join(config_lib.PROTOCOLS)}, got "
                         f"{pre.protocol!r}")
    size = config_lib.detect_size() if pre.size == "auto" else pre.size
    try:
        default = Args(config=config_lib.preset(pre.env, size, phase=pre.phase,
                                                protocol=pre.protocol, method=pre.method),
                       preset=Preset(size=pre.size, protocol=pre.protocol))
        args = tyro.cli(Args, default=default, args=argv, prog=_prog())
    except ConfigError as e:
        raise UsageError(str(e)) from None
    reason = (f"auto: JAX backend is {jax.default_backend()}" if pre.size == "auto"
              else "chosen with --size")
    return args, f"{size} ({reason})"


class BackgroundCompile:
    """`fn.lower(*abstract_args).compile()` for each (fn, abstract_args) of `programs`, one
    after another in a daemon thread (XLA compiles without the GIL); `result(i)` waits for
    the i-th and returns (compiled, seconds), or raises what its compile raised. One thread,
    not one per program: beside init's compile and the prefill (then in init's program), a
    third concurrent compile slowed the first training step on a 2-core CPU (02ca1f6's A/B,
    docs/design-notes.md). A daemon thread, so a run refused meanwhile (a bad checkpoint)
    exits at once instead of after the compile.
    `compiler_options`: XLA options of these programs alone (`Lowered.compile`'s argument,
    e.g. {"xla_gpu_enable_command_buffer": "..."}), None for the defaults."""

    def __init__(self, *programs, compiler_options: dict | None = None):
        self._out = [None] * len(programs)
        self._done = [threading.Event() for _ in programs]

        def work():
            for i, (fn, args) in enumerate(programs):
                t = time.time()
                try:
                    self._out[i] = (fn.lower(*args).compile(compiler_options),
                                    time.time() - t)
                except BaseException as e:  # re-raised in the main thread by result()
                    self._out[i] = e
                self._done[i].set()

        self._thread = threading.Thread(target=work, name="compile", daemon=True)
        self._thread.start()

    def result(self, i: int = 0):
        self._done[i].wait()
        if isinstance(self._out[i], BaseException):
            raise self._out[i]
        return self._out[i]


class ChunkStep:
    """One chunk of a run as the training loop calls it, `step(rs) -> (rs, metrics)`, with the
    chunk's compiled program (its prefill argument False); `step.prefill(rs)` is the run's
    prefill, that program's call with the flag True, on `start`'s state. With `split`
    (--split-evaluation) that program returns the evaluation's key beside them, and the
    evaluation runs as a program of its own: `compiling`'s second, compiled beside the first
    chunk and waited for only when the first evaluation is due; `evaluate_compile_seconds`
    then says how long its compile took."""

    def __init__(self, chunk, compiling: BackgroundCompile, split: bool, trainer):
        from srlar_jax import train as train_lib  # as in _main: --help stays fast

        self.chunk, self._compiling, self.split = chunk, compiling, split
        self._prefill = train_lib.prefill_flag(trainer, True)
        self._train = train_lib.prefill_flag(trainer, False)
        self._evaluate, self.evaluate_compile_seconds = None, None
        self.waited = 0.0  # seconds the last call spent waiting for the evaluation's compile
        self.evaluation_seconds = math.nan  # the last call's evaluation program (split only)

    def prefill(self, rs):
        """The run's prefill, waited for: the state it leaves."""
        return jax.block_until_ready(self.chunk(rs, self._prefill)[0])

    def __call__(self, rs):
        self.waited = 0.0
        if not self.split:
            return self.chunk(rs, self._train)
        rs, m, k_eval = self.chunk(rs, self._train)
        # The training part done first: `waited` is then only the compile time left after it
        # (training runs on the device while the compile runs), not the training too.
        jax.block_until_ready(m)
        if self._evaluate is None:
            t = time.time()
            self._evaluate, self.evaluate_compile_seconds = self._compiling.result(1)
            self.waited = time.time() - t
        t = time.time()
        m.update(jax.block_until_ready(self._evaluate(rs.sac, k_eval)))
        self.evaluation_seconds = time.time() - t
        return rs, m


def enable_compile_cache(path: str) -> None:
    """Point JAX's persistent compilation cache at `path` ("none": leave it off). Programs
    that took at least a second to compile are stored; a later process with the same program,
    JAX version and device loads them instead of compiling."""
    if path.lower() == "none":
        return
    cache = pathlib.Path(path).expanduser()
    try:
        cache.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"--compile-cache {path}: cannot create it ({e}); pass another "
                         "directory or 'none'") from None
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def _compiling() -> bool:
    """Whether a `BackgroundCompile` thread is still at work."""
    return any(t.name == "compile" and t.is_alive() for t in threading.enumerate())


def main(argv=None) -> int:
    """Runs the command on `argv` (default sys.argv[1:]) and returns its exit status: 2 for
    bad input or an unusable checkpoint, 3 for non-finite values, each with one line on stderr.
    Without `argv` (the command itself) the process ends here (`srlar_jax.end_command`) when
    it fails or a compile is still running."""
    command = argv is None
    try:
        status = _main(argv)
    except (UsageError, rundir.RunDirError, checkpoint.CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        status = 2
    except KeyboardInterrupt:
        if not command:
            raise
        print("error: interrupted; a run continues from its last checkpoint with --resume "
              "RUN_DIR", file=sys.stderr)
        status = 130
    except SystemExit:  # --help, or tyro's refusal of a flag (printed already)
        raise
    except BaseException:
        if not command:
            raise
        traceback.print_exc()
        status = 1
    if command and (status != 0 or _compiling()):
        srlar_jax.end_command(status)
    return status


def _main(argv=None) -> int:
    pre = _pre_parse(list(sys.argv[1:] if argv is None else argv))
    # Before anything touches a device (parse asks for the backend).
    parallel.initialize(pre.coordinator, pre.num_processes, pre.process_id)
    args, size_note = parse(argv, pre)
    cfg = args.config
    enable_compile_cache(args.compile_cache)
    from srlar_jax import train as train_lib  # after parsing: --help stays fast

    # Everything that can refuse the run does so before the run directory is touched.
    if args.checkpoint_every < 1 or args.keep_checkpoints < 1:
        raise UsageError("--checkpoint-every and --keep-checkpoints must be >= 1")
    if args.policy_every < 0:
        raise UsageError(f"--policy-every must be >= 0 (0 keeps only the final policy/), got "
                         f"{args.policy_every}")
    if cfg.phase == "recover" and args.init_from is not None:
        raise UsageError("--init-from is for the training phase; the recovery phase loads "
                         "pi_pre from --retrain.pretrained")
    source = cfg.retrain.pretrained if cfg.phase == "recover" else args.init_from
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    main_process = jax.process_index() == 0  # writes the run directory
    # The paths first: nothing is loaded yet (the memory estimate below builds the env).
    if args.resume is not None:
        run_dir = pathlib.Path(args.resume)
        if args.run_dir is not None and pathlib.Path(args.run_dir) != run_dir:
            raise UsageError("--resume DIR continues the run in DIR; leave --run-dir out")
        rundir.check_resume(run_dir, cfg)
    else:
        run_dir = pathlib.Path(args.run_dir or f"runs/{cfg.env}-{cfg.phase}-{stamp}")
        if main_process:
            rundir.check_new(run_dir, args.overwrite)
    if source is not None:
        pretrained_lib.check(source, cfg)
    try:
        mesh = parallel.make_mesh(cfg) if cfg.devices > 1 else None
    except parallel.DeviceError as e:
        raise UsageError(str(e)) from None
    need = train_lib.memory_estimate(cfg)
    limit, where = train_lib.device_memory_limit()
    # Every device holds 1 / devices of the buffers and env states (all of them on a CPU,
    # whose host devices share one memory).
    per_device = need["total"] / (cfg.devices if jax.default_backend() != "cpu" else 1)
    if limit is not None and per_device > limit:
        gib = lambda b: f"{b / 2**30:.1f} GiB"
        raise UsageError(
            f"this run needs at least {gib(per_device)} of memory per device (replay buffer "
            f"{gib(need['replay_buffer'])}, env states {gib(need['env_states'])} over "
            f"{cfg.devices} device(s)), more than the {gib(limit)} of {where}: lower "
            "--buffer-size, --num-envs or --num-seeds, or spread the run with --devices")
    initial, pre_meta = (None, {}) if source is None else pretrained_lib.load(source, cfg)
    pretrained_return = pre_meta.get("eval/return") if cfg.phase == "recover" else None
    command = " ".join(["python -m srlar_jax.train"] + list(sys.argv[1:] if argv is None else argv))
    devices = jax.devices()
    revision = git_revision()  # once, at start-up: the code this process loaded
    if args.resume is None:
        if main_process:
            rundir.prepare(run_dir, args.overwrite)
        checkpoint.write_json(run_dir / "config.json", {
            "config": dataclasses.asdict(cfg), "size": size_note, "protocol": args.protocol,
            "command": command,
            "init_from": args.init_from, "git_revision": revision,
            "devices": [str(d) for d in devices], "device_kind": devices[0].device_kind})
    print(f"srlar_jax: {cfg.env} / phase {cfg.phase}"
          + (f" / methods {', '.join(cfg.retrain.methods)} ({_per_method(cfg)} each, one program)"
             if cfg.retrain.methods else
             f" / method {cfg.retrain.method}"
             if cfg.phase == "recover" or methods.is_sero(cfg.retrain.method) else "")
          + f" / model {cfg.model} / protocol {args.protocol} / size {size_note}", flush=True)
    print(f"  {len(devices)} {devices[0].platform} device(s) ({devices[0].device_kind}); "
          f"{cfg.num_seeds} seed(s) x {cfg.num_envs} envs; {_fmt_steps(cfg.total_env_steps)} env "
          f"steps per seed in {cfg.num_chunks} chunks; run dir {run_dir}", flush=True)

    trainer = train_lib.make_trainer(cfg, initial, mesh)
    layout = train_lib.seed_layout(trainer)
    start, chunk = train_lib.compiled_seed_functions(trainer, layout)
    if args.split_evaluation:
        chunk, evaluate = train_lib.compiled_chunk_parts(trainer, layout)
    keys = train_lib.seed_keys(cfg, mesh)
    ckpt_dir = run_dir / "checkpoints"
    done = rundir.committed_checkpoints(ckpt_dir) if args.resume is not None else []
    t0 = time.time()
    abstract = jax.eval_shape(start, keys)
    # The chunk program compiles in a thread (XLA releases the GIL) while `start` (networks,
    # an empty buffer; no physics) compiles and runs. The prefill is that chunk program's
    # first call (`prefill_flag` True), so the physics step and the update compile once, in
    # one program, and nothing else competes with that compile for long. With
    # --split-evaluation the evaluation's program compiles after it, beside the prefill and
    # the first chunk's training, and is waited for only when the first evaluation is due.
    compiling = BackgroundCompile((chunk, (abstract, train_lib.abstract_flag())),
                                   *([(evaluate, (abstract.sac, keys))] if args.split_evaluation else []))
    if done:
        # The whole run state (networks, optimisers, buffer, envs, keys) of the last chunk.
        rs = checkpoint.restore_pytree(done[-1], abstract)
        old_shards = rundir.saved_data_shards(run_dir)
        if old_shards != cfg.data_shards:
            rs = rs.replace(buffer=rundir.reshard_seeds(rs.buffer, cfg.buffer_size, old_shards,
                                                        cfg.data_shards))
            config_json = json.loads((run_dir / "config.json").read_text())
            config_json["config"].update({k: getattr(cfg, k) for k in rundir.LAYOUT_FIELDS})
            if main_process:
                checkpoint.write_json(run_dir / "config.json", config_json)
            print(f"  replay buffer re-laid out from {old_shards} to {cfg.data_shards} "
                  "device shard(s)", flush=True)
        rs = train_lib.place(trainer, rs)
        start_chunk = int(done[-1].name.split("_")[1])
        print(f"  resuming from {done[-1]} (chunk {start_chunk} of {cfg.num_chunks})", flush=True)
    else:
        start_compiled = start.lower(keys).compile()
        parallel.barrier("init compiled")  # every process's first collective at once
        rs = jax.block_until_ready(start_compiled(keys))
        start_chunk = 0
    t_init = time.time() - t0
    print("  compiling: " + _compile_notice(args.compile_cache, cfg), flush=True)
    chunk, t_compile = compiling.result()
    if main_process:
        _record_compile_time(args.compile_cache, cfg, t_compile)
    step = ChunkStep(chunk, compiling, args.split_evaluation, trainer)
    parallel.barrier("chunk compiled")
    prefill_note = ""
    if not done:
        t = time.time()
        rs = step.prefill(rs)
        n_prefill = cfg.prefill_iterations * cfg.steps_per_iteration
        prefill_note = (f", prefill {time.time() - t:.1f}s ({_fmt_steps(n_prefill)} "
                        "random-action env steps per seed)")
    t_first = time.time() - t0
    print(f"  init {t_init:.1f}s, compile {t_compile:.1f}s (beside init){prefill_note}; "
          f"first training step at {t_first:.1f}s", flush=True)

    csv_path = run_dir / "metrics.csv"
    writer, kept_rows = None, []
    if args.resume is not None and main_process:
        kept_rows = rundir.keep_csv_rows(csv_path, start_chunk)
    if main_process:
        ckpt_dir.mkdir(exist_ok=True)
    chunk_times, last = [], {}
    seed_methods = cfg.retrain.seed_methods(cfg.num_seeds)
    by_method = bool(cfg.retrain.methods)
    t_train = time.time()
    stopped_early = False
    resumed_csv = args.resume is not None and csv_path.exists() and csv_path.stat().st_size > 0
    def save_checkpoint(chunks_done: int):
        path = ckpt_dir / f"chunk_{chunks_done:05d}"
        if chunks_done > start_chunk and not path.exists():
            checkpoint.save_pytree(path, rs)
            for old in rundir.committed_checkpoints(ckpt_dir)[:-args.keep_checkpoints]:
                shutil.rmtree(old, ignore_errors=True)

    policies_dir = run_dir / "policies"
    if args.policy_every and main_process:
        policies_dir.mkdir(exist_ok=True)
        committed = set(rundir.committed_checkpoints(policies_dir))
        for p in policies_dir.iterdir():  # a snapshot a kill left half-written (orbax's temp dir)
            if p not in committed:
                shutil.rmtree(p, ignore_errors=True)

    def save_policy_snapshot(chunks_done: int):
        path = policies_dir / f"chunk_{chunks_done:05d}"
        if not path.exists():
            checkpoint.save_pytree(path, rs.sac)

    tb = None
    if main_process:  # TensorBoard events beside the CSV: seed means, x = env steps per seed
        from tensorboardX import SummaryWriter

        # A resume purges the events after its last kept row; with none kept (a kill between
        # a chunk's row and the first checkpoint), all of them.
        resume_step = None
        if args.resume is not None:
            resume_step = int(float(kept_rows[-1]["env_steps"])) if kept_rows else 0
        tb = SummaryWriter(str(run_dir / "tensorboard"), purge_step=resume_step, flush_secs=30)
    with open(csv_path if main_process else os.devnull, "a" if resumed_csv else "w",
              newline="") as f:
        for c in range(start_chunk, cfg.num_chunks):
            if (args.time_limit is not None and chunk_times
                    and time.time() - t0 + chunk_times[-1] > args.time_limit):
                stopped_early = True
                save_checkpoint(c)
                print(f"  time limit of {args.time_limit:.0f}s reached after {c} of "
                      f"{cfg.num_chunks} chunks; saving the run as it stands", flush=True)
                break
            tc = time.time()
            rs, m = step(rs)
            m = dict(parallel.to_host(m))
            if pretrained_return:
                # The paper's scale-free figure: retrained (OOD-zeroed) return over pi_pre's
                # normal-env return.
                m["eval/return_ratio_to_pretrained"] = np.asarray(m["eval/return"]) / pretrained_return
            dt = time.time() - tc
            chunk_times.append(dt - step.waited)  # the rate to expect of later chunks
            wall = time.time() - t0
            steps = int(np.asarray(m["env_steps"])[0])
            rows = [{"chunk": c + 1, "seed": s, **({"method": seed_methods[s]} if by_method else {}),
                     "wall_time": round(wall, 3), "chunk_seconds": round(dt, 3),
                     "evaluation_seconds": round(step.evaluation_seconds, 3),
                     **{k: float(np.asarray(v)[s]) for k, v in m.items()}}
                    for s in range(cfg.num_seeds)]
            if writer is None:
                writer = rundir.row_writer(f, csv_path if resumed_csv else None, rows[0])
            writer.writerows(rows)
            f.flush()
            if main_process:
                os.fsync(f.fileno())
            sps = cfg.env_steps_per_chunk * cfg.num_seeds / chunk_times[-1]
            if tb is not None:
                for k, v in m.items():
                    if k != "env_steps":
                        tb.add_scalar(k, float(np.mean(np.asarray(v))), steps)
                tb.add_scalar("perf/env_steps_per_second", sps, steps)
                tb.flush()
            bad = [k.split("/", 1)[1] for k, v in m.items()
                   if k.startswith("nonfinite/") and np.any(np.asarray(v) > 0)]
            if bad:
                good = rundir.committed_checkpoints(ckpt_dir)
                print(f"error: non-finite {', '.join(bad)} in chunk {c + 1} (by env step "
                      f"{steps}); stopped. Last good checkpoint: "
                      f"{good[-1] if good else 'none (the first chunk failed)'}", file=sys.stderr)
                if tb is not None:
                    tb.close()
                return 3
            # The snapshot before the checkpoint: a run killed between the two redoes the chunk
            # and finds its snapshot written (the same state: a resumed run equals the unbroken).
            if args.policy_every and (c + 1) % args.policy_every == 0:
                save_policy_snapshot(c + 1)
            if (c + 1) % args.checkpoint_every == 0 or c + 1 == cfg.num_chunks:
                save_checkpoint(c + 1)
            eta = np.median(chunk_times[-3:]) * (cfg.num_chunks - c - 1)
            ev = np.asarray(m["eval/return"])
            last = {k: np.asarray(v) for k, v in m.items()}
            line = f"[chunk {c + 1}/{cfg.num_chunks}] env steps {_fmt_steps(steps)} | {_fmt_steps(sps)} env steps/s | "
            if by_method:
                of = lambda k, f: _method_means(m[k], seed_methods, f)  # noqa: E731
                line += f"eval return {of('eval/return', '.1f')} | returned {of('eval/returned_fraction', '.2f')}"
                if pretrained_return:
                    line += f" | ratio {of('eval/return_ratio_to_pretrained', '.2f')}"
            else:
                line += (f"eval return {ev.mean():.1f}"
                         + (f" +- {ev.std():.1f} over seeds" if cfg.num_seeds > 1 else "")
                         + f" | train return {np.mean(m['train/return']):.1f}")
                if cfg.phase == "recover":
                    line += (f" | returned {np.mean(m['eval/returned_fraction']):.2f} after "
                             f"{np.mean(m['eval/steps_to_return']):.0f} steps")
                    if pretrained_return:
                        line += f" | ratio {np.mean(m['eval/return_ratio_to_pretrained']):.2f}"
            print(line + f" | ETA {_fmt_time(eta)}", flush=True)

    if tb is not None:
        tb.close()
    if not last:  # resumed after the last chunk's checkpoint: its metrics are in the CSV
        rows = list(csv.DictReader(open(csv_path, newline="")))
        last = {k: np.asarray([float(r[k]) for r in rows if int(r["chunk"]) == start_chunk])
                for k in rows[-1] if "/" in k or k == "env_steps"}
    for final in ("policy", "pretrained"):  # left half-written by a kill at the very end
        if main_process:
            shutil.rmtree(run_dir / final, ignore_errors=True)
    # On the host once (gathered from every process in a multi-host run).
    final_sac, final_sero = parallel.to_host((rs.sac, rs.sero))
    checkpoint.save_pytree(run_dir / "policy", final_sac)
    best = int(np.argmax(last["eval/return"]))
    sero_meta = ({"sero_variance_max": [float(x) for x in np.asarray(final_sero.variance_max[best])],
                  "sero_variance_from": checkpoint.SERO_VARIANCE_FROM}
                 if final_sero is not None else {})
    pretrained_lib.export(run_dir / "pretrained", final_sac, best, {
        "env": cfg.env, "model": cfg.model, "phase": cfg.phase, "seed_index": best,
        "command": command,
        "device_kind": devices[0].device_kind, "git_revision": revision,
        "env_steps": int(last["env_steps"][best]),
        **{k: float(v[best]) for k, v in last.items() if k.startswith("eval/")},
        "sac": dataclasses.asdict(cfg.sac), "method": seed_methods[best], **sero_meta})
    if cfg.phase == "train" and not methods.is_sero(cfg.retrain.method):
        one = jax.tree.map(lambda x: x[best], checkpoint.pretrained_networks(final_sac))
        n = pretrained_lib.write_anchor_set(run_dir / "pretrained", cfg, one, jax.random.PRNGKey(cfg.seed))
        print(f"  anchor set of pi_pre: {n} state-action pairs with returns in "
              f"{run_dir / 'pretrained' / checkpoint.ANCHORS}", flush=True)
    steady = chunk_times[1:] or chunk_times or [float("nan")]
    summary = {
        "stopped_by_time_limit": stopped_early, "chunks_completed": start_chunk + len(chunk_times),
        "command": command, "size": size_note, "device_kind": devices[0].device_kind,
        "env": cfg.env, "phase": cfg.phase, "num_seeds": cfg.num_seeds, "num_envs": cfg.num_envs,
        "env_steps_per_seed": int(last["env_steps"][0]),
        "init_seconds": t_init, "compile_seconds": t_compile,
        "evaluate_compile_seconds": step.evaluate_compile_seconds,
        "first_training_step_seconds": t_first, "compile_cache": args.compile_cache,
        "train_seconds": time.time() - t_train, "total_seconds": time.time() - t0,
        "steady_env_steps_per_second": cfg.env_steps_per_chunk * cfg.num_seeds / float(np.mean(steady)),
        "final": {k: [float(x) for x in np.atleast_1d(v)] for k, v in last.items()},
        "git_revision": revision,
    }
    checkpoint.write_json(run_dir / "summary.json", summary)
    score = (_method_means(last["eval/return"], seed_methods, ".1f") if by_method
             else f"{np.mean(last['eval/return']):.1f}")
    print(f"done in {_fmt_time(summary['total_seconds'])}: eval return {score}, forward velocity "
          f"{np.mean(last['eval/forward_velocity']):.2f}; wrote {run_dir}", flush=True)
    for line in _closing_lines(cfg, run_dir, size_note, bool(pretrained_return),
                               summary["env_steps_per_seed"] if stopped_early else None):
        print("  " + line, flush=True)
    if size_note.startswith("demo") and cfg.phase == "recover" and jax.process_index() == 0:
        for line in recovered_lines(cfg, pretrained_return):
            print("  " + line, flush=True)
    return 0


def recovered_lines(cfg, pretrained_return: float | None, episodes: int = 2,
                    num_steps: int | None = None) -> list[str]:
    """What a full run reaches, for a CPU demonstration: the retrained policy shipped for the
    run's env and model, evaluated here from the OOD spawn; [] where none is shipped."""
    path = checkpoint.shipped_recovered_dir(cfg.env, cfg.model)
    if not (path / "pretrained.json").exists():
        return []
    from srlar_jax import evaluate

    print(f"  what a full run reaches: evaluating the retrained policy shipped in {path.name} "
          f"from the OOD spawn ({episodes} episodes) ...", flush=True)
    pol = evaluate.load_pretrained_policy(path, cfg.env)
    meta = json.loads((path / "pretrained.json").read_text())
    steps = int(num_steps or pol.episode_length)
    stats = evaluate.summarize(evaluate.rollout(
        evaluate.make_env(pol, "recover", steps), pol.sac, pol.policy_params, pol.normalizer,
        jax.random.PRNGKey(cfg.seed), num_steps=steps, num_episodes=episodes))
    m = evaluate.mean_over_episodes(stats)
    ret = m["return"]
    ratio = f" (ratio {ret / pretrained_return:.2f})" if pretrained_return else ""
    return [
        f"{meta.get('method', '?')} retrained on an {meta.get('device_kind', '?')} for "
        f"{_fmt_steps(meta.get('env_steps', 0))} env steps (the best seed of its run; "
        f"{meta.get('results', 'docs/results.md')}), evaluated here: eval return {ret:.1f}"
        f"{ratio} over {steps} steps, back in the training distribution in {m['num_returned']} of "
        f"{len(stats)} episodes"
        + (f", after {m['steps_to_return']:.0f} steps" if m["num_returned"] else ""),
        f"watch it: python -m srlar_jax.evaluate --pretrained recovered --env {cfg.env} "
        f"--model {cfg.model} --video {cfg.env}-recovered.mp4",
    ]


def _closing_lines(cfg, run_dir, size_note: str, ratio: bool,
                   stopped_at: int | None = None) -> list[str]:
    """Three lines: what the figures mean, what the run was (`stopped_at`: the env steps per
    seed where the time limit stopped it), the next commands."""
    meaning = ("eval return: the task reward of deterministic episodes"
               + (", 0 while out of distribution (the paper's score); returned: the share of "
                  "them that got back to the training distribution" if cfg.phase == "recover"
                  else ""))
    if ratio:
        meaning += "; ratio: eval return / pi_pre's normal-env return"
    what = ((f"{_fmt_steps(stopped_at)} of " if stopped_at is not None else "")
            + f"{_fmt_steps(cfg.total_env_steps)} env steps per seed"
            + (f" (stopped by the time limit; --resume {run_dir} continues it)"
               if stopped_at is not None else "")
            + (" (a CPU demonstration: far too short to recover; a GPU runs the full protocol)"
               if size_note.startswith("demo") and cfg.phase == "recover" else ""))
    nxt = (f"next: python -m srlar_jax.plot {run_dir} | python -m srlar_jax.evaluate --run "
           f"{run_dir} --episodes 16 [--video {run_dir}/episode.mp4]")
    return [meaning, what, nxt]
