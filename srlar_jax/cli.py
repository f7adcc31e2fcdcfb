"""`python -m srlar_jax.train`: the command-line trainer.

    python -m srlar_jax.train --env ant --phase train            # size picked from the devices
    python -m srlar_jax.train --env hopper --size demo --num-seeds 2 --run-dir runs/h
    python -m srlar_jax.train --env ant --help                   # every field, with the preset

The run directory holds `config.json`, `metrics.csv` (a row per chunk and seed),
`checkpoints/` (orbax: the whole run state of the last chunks, buffer and env states included),
`policy/` (the final SAC state of every seed; with `--policy-every N` also `policies/chunk_NNNNN`
every N chunks) and `summary.json`. Each file is written whole or
not at all. `--resume DIR` continues a run that was stopped or killed from its last checkpoint,
with the run's own command, and ends as the unbroken run would (same parameters and metrics).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import pathlib
import shlex
import subprocess
import sys
import textwrap
import traceback
from typing import Annotated, Literal, Optional

import jax
import tyro

import srlar_jax
from srlar_jax import checkpoint, config as config_lib, envs, methods, parallel
from srlar_jax import pretrained as pretrained_lib, rundir, runner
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
    policy changed during the run (e.g. experiments/archive/probe_kl_balance.py). 0: only the final
    policy/."""
    resume: Optional[str] = None
    """Continue the run in this directory from its last checkpoint, with the run's own command
    (config.json) less the options of one call or machine (--run-dir, --overwrite,
    --time-limit, --compile-cache, the multi-host ones); flags given beside it come after it and
    must leave the config as it was (the differing fields are named otherwise)."""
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
    riding_evaluation: bool = False
    """Evaluate each chunk's policy during the next chunk, its envs stepped in the same physics
    calls as the training envs (`train.compiled_chunk_riding`); a chunk's metrics row is then
    written after the next chunk, the last one's after its own evaluation. Not yet timed on a
    GPU: docs/design-notes.md."""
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
    if command and (status != 0 or runner.compiling()):
        srlar_jax.end_command(status)
    return status


def _main(argv=None) -> int:
    # A bare `--resume DIR` continues with the run's own command (rundir.resumed_argv).
    argv = rundir.resumed_argv(list(sys.argv[1:] if argv is None else argv))
    pre = _pre_parse(argv)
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
    command = " ".join(["python -m srlar_jax.train"] + [shlex.quote(a) for a in argv])
    devices = jax.devices()
    revision = git_revision()  # once, at start-up: the code this process loaded
    if args.resume is None:
        if main_process:
            rundir.prepare(run_dir, args.overwrite)
        checkpoint.write_json(run_dir / "config.json", {
            "config": dataclasses.asdict(cfg), "size": size_note, "protocol": args.protocol,
            "command": command, "argv": argv,
            "init_from": args.init_from, "git_revision": revision,
            "devices": [str(d) for d in devices], "device_kind": devices[0].device_kind})
    blocks = ", ".join(dict.fromkeys(cfg.retrain.seed_labels(cfg.num_seeds)))
    print(f"srlar_jax: {cfg.env} / phase {cfg.phase}"
          + (f" / methods {blocks} ({runner.per_method(cfg)} each, one program)"
             if cfg.retrain.methods else
             f" / method {cfg.retrain.method}"
             if cfg.phase == "recover" or methods.is_sero(cfg.retrain.method) else "")
          + f" / model {cfg.model} / protocol {args.protocol} / size {size_note}", flush=True)
    print(f"  {len(devices)} {devices[0].platform} device(s) ({devices[0].device_kind}); "
          f"{cfg.num_seeds} seed(s) x {cfg.num_envs} envs; "
          f"{runner.fmt_steps(cfg.total_env_steps)} env steps per seed in {cfg.num_chunks} "
          f"chunks; run dir {run_dir}", flush=True)

    return runner.run(cfg, args.run, run_dir, initial, mesh, pretrained_return, command,
                      revision, size_note)


