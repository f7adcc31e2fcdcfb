"""The host loop of a training run: compile, start or resume, run the chunks, write the run
directory (`python -m srlar_jax.train` parses its command line and calls `run`)."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import pathlib
import shutil
import sys
import threading
import time

import jax
import numpy as np

from srlar_jax import checkpoint, methods, parallel
from srlar_jax import pretrained as pretrained_lib, rundir


def fmt_steps(n: float) -> str:
    return f"{n / 1e6:.2f}M" if n >= 1e6 else f"{n / 1e3:.1f}k" if n >= 1e3 else f"{n:.0f}"


_COMPILE_TIMES = "srlar_jax-compile-seconds.json"


def _compile_key(cfg) -> str:
    return (f"{jax.default_backend()}/{cfg.env}/{cfg.model}/{cfg.phase}/"
            f"{cfg.retrain.method if cfg.phase == 'recover' else 'sac'}")


def compile_notice(cache: str, cfg) -> str:
    """What the compile will cost: the longest compile of a run like this one on this machine."""
    try:
        last = json.loads((pathlib.Path(cache).expanduser() / _COMPILE_TIMES).read_text())
        n = float(last[_compile_key(cfg)])
        guess = f"up to about {n:.0f} s (the longest compile of a run like it here)"
    except (OSError, ValueError, KeyError, TypeError):
        guess = "a minute or two" if jax.default_backend() == "cpu" else "about a minute"
    return (f"the first run of a config on this machine takes {guess}; a rerun of the same "
            "config loads it from the compile cache")


def record_compile_time(cache: str, cfg, seconds: float) -> None:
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


def method_means(values, seed_methods, fmt: str) -> str:
    """"srlar 1.0 / sac 2.0": each method's (block label's) mean of per-seed `values`, in the
    order of the methods' blocks."""
    values, of = np.asarray(values), np.asarray(seed_methods)
    return " / ".join(f"{m} {format(values[of == m].mean(), fmt)}" for m in dict.fromkeys(seed_methods))


def per_method(cfg) -> str:
    n = cfg.num_seeds // len(cfg.retrain.methods)
    return f"{n} seed" + ("s" if n > 1 else "")


def pending_name(ckpt: pathlib.Path) -> str:
    """The file beside checkpoint `ckpt` that keeps its chunk's metrics row until the next
    chunk's evaluation (--riding-evaluation)."""
    return f"pending_{ckpt.name.split('_')[1]}.json"


def fmt_time(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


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
    then says how long its compile took. With `riding` (--riding-evaluation) the chunk's
    program returns the incoming policy's evaluation beside its training metrics, and
    `evaluate_last` evaluates a last policy with `compiling`'s second and third programs."""

    def __init__(self, chunk, compiling: BackgroundCompile, split: bool, trainer,
                 riding: bool = False):
        from srlar_jax import train as train_lib  # as in run: the CLI's --help stays fast

        self.chunk, self._compiling, self.split, self.riding = chunk, compiling, split, riding
        self._last = None  # riding: (evaluate, key_of), compiled 2nd and 3rd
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
        if self.riding:  # (state, training metrics, the incoming policy's evaluation)
            return self.chunk(rs, self._train)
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

    def evaluate_last(self, rs):
        """Riding: the evaluation of `rs`'s policy, which no chunk follows, with the key a next
        chunk would have used (`train.riding_key`)."""
        self.waited = 0.0
        if self._last is None:
            t = time.time()
            (evaluate, self.evaluate_compile_seconds), (key_of, _) = (
                self._compiling.result(1), self._compiling.result(2))
            self._last, self.waited = (evaluate, key_of), time.time() - t
        evaluate, key_of = self._last
        t = time.time()
        m = jax.block_until_ready(evaluate(rs.sac, key_of(rs)))
        self.evaluation_seconds = time.time() - t
        return m


def compiling() -> bool:
    """Whether a `BackgroundCompile` thread is still at work."""
    return any(t.name == "compile" and t.is_alive() for t in threading.enumerate())


def run(cfg, options, run_dir: pathlib.Path, initial: dict | None, mesh,
        pretrained_return: float | None, command: str, revision: str, size_note: str) -> int:
    """The run of `cfg` into `run_dir` (new, or resumed with `options.resume`): compile, start
    or restore, the chunks with their progress lines, checkpoints and metrics, then the final
    policy, pi_pre export and summary. `options`: the CLI's RunOptions. Returns the exit status
    (3 for non-finite values)."""
    from srlar_jax import train as train_lib  # here: the CLI's --help stays fast

    resumed = options.resume is not None
    main_process = jax.process_index() == 0  # writes the run directory
    devices = jax.devices()
    trainer = train_lib.make_trainer(cfg, initial, mesh)
    layout = train_lib.seed_layout(trainer)
    start, chunk = train_lib.compiled_seed_functions(trainer, layout)
    riding = options.riding_evaluation
    split = options.split_evaluation and not riding
    if split or riding:
        chunk, evaluate = train_lib.compiled_chunk_parts(trainer, layout)
    if riding:  # the chunk evaluates its incoming policy; the last one's needs its own
        chunk, key_of = train_lib.compiled_chunk_riding(trainer, layout)
    keys = train_lib.seed_keys(cfg, mesh)
    ckpt_dir = run_dir / "checkpoints"
    done = rundir.committed_checkpoints(ckpt_dir) if resumed else []
    pending = None  # riding: the last chunk's row without its evaluation (the next chunk's)
    if done and (ckpt_dir / pending_name(done[-1])).exists():
        if not riding:
            raise rundir.RunDirError(
                f"--resume {run_dir}: the run evaluates each chunk during the next one "
                "(--riding-evaluation); resume it with that flag")
        pending = json.loads((ckpt_dir / pending_name(done[-1])).read_text())
        pending["metrics"] = {k: np.asarray(v) for k, v in pending["metrics"].items()}
    t0 = time.time()
    abstract = jax.eval_shape(start, keys)
    # The chunk program compiles in a thread (XLA releases the GIL) while `start` (networks,
    # an empty buffer; no physics) compiles and runs. The prefill is that chunk program's
    # first call (`prefill_flag` True), so the physics step and the update compile once, in
    # one program, and nothing else competes with that compile for long. With
    # --split-evaluation the evaluation's program compiles after it, beside the prefill and
    # the first chunk's training, and is waited for only when the first evaluation is due.
    compiling = BackgroundCompile((chunk, (abstract, train_lib.abstract_flag())),
                                   *([(evaluate, (abstract.sac, keys))] if split or riding else []),
                                   *([(key_of, (abstract,))] if riding else []))
    if done:
        # The whole run state (networks, optimisers, buffer, envs, keys) of the last chunk.
        rs = checkpoint.restore_pytree(done[-1], abstract)
        rs = train_lib.with_seed_methods(cfg, rs)  # the config's, whatever code saved them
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
    print("  compiling: " + compile_notice(options.compile_cache, cfg), flush=True)
    chunk, t_compile = compiling.result()
    if main_process:
        record_compile_time(options.compile_cache, cfg, t_compile)
    step = ChunkStep(chunk, compiling, split, trainer, riding)
    parallel.barrier("chunk compiled")
    prefill_note = ""
    if not done:
        t = time.time()
        rs = step.prefill(rs)
        n_prefill = cfg.prefill_iterations * cfg.steps_per_iteration
        prefill_note = (f", prefill {time.time() - t:.1f}s ({fmt_steps(n_prefill)} "
                        "random-action env steps per seed)")
    t_first = time.time() - t0
    print(f"  init {t_init:.1f}s, compile {t_compile:.1f}s (beside init){prefill_note}; "
          f"first training step at {t_first:.1f}s", flush=True)

    csv_path = run_dir / "metrics.csv"
    writer, kept_rows = None, []
    if resumed and main_process:
        kept_rows = rundir.keep_csv_rows(csv_path, start_chunk - (pending is not None))
    if main_process:
        ckpt_dir.mkdir(exist_ok=True)
    chunk_times, last = [], {}
    seed_methods = cfg.retrain.seed_methods(cfg.num_seeds)
    seed_labels = cfg.retrain.seed_labels(cfg.num_seeds)  # the method, or "srlar beta 0.01"
    by_method = bool(cfg.retrain.methods)
    t_train = time.time()
    stopped_early = False
    resumed_csv = resumed and csv_path.exists() and csv_path.stat().st_size > 0
    def save_checkpoint(chunks_done: int):
        path = ckpt_dir / f"chunk_{chunks_done:05d}"
        if chunks_done > start_chunk and not path.exists():
            if pending is not None and main_process:  # before the checkpoint that needs it
                checkpoint.write_json(ckpt_dir / pending_name(path), {
                    **pending, "metrics": {k: np.asarray(v).tolist()
                                           for k, v in pending["metrics"].items()}})
            checkpoint.save_pytree(path, rs)
            for old in rundir.committed_checkpoints(ckpt_dir)[:-options.keep_checkpoints]:
                shutil.rmtree(old, ignore_errors=True)
                (ckpt_dir / pending_name(old)).unlink(missing_ok=True)

    policies_dir = run_dir / "policies"
    if options.policy_every and main_process:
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
        if resumed:
            resume_step = int(float(kept_rows[-1]["env_steps"])) if kept_rows else 0
        tb = SummaryWriter(str(run_dir / "tensorboard"), purge_step=resume_step, flush_secs=30)
    def nonfinite(m) -> list[str]:
        return [k.split("/", 1)[1] for k, v in m.items()
                if k.startswith("nonfinite/") and np.any(np.asarray(v) > 0)]

    def stop_nonfinite(bad, chunk_no: int, steps: int) -> int:
        good = rundir.committed_checkpoints(ckpt_dir)
        print(f"error: non-finite {', '.join(bad)} in chunk {chunk_no} (by env step "
              f"{steps}); stopped. Last good checkpoint: "
              f"{good[-1] if good else 'none (the first chunk failed)'}", file=sys.stderr)
        if tb is not None:
            tb.close()
        return 3

    def with_ratio(m: dict) -> dict:
        if pretrained_return:
            # The paper's scale-free figure: retrained (OOD-zeroed) return over pi_pre's
            # normal-env return.
            m["eval/return_ratio_to_pretrained"] = np.asarray(m["eval/return"]) / pretrained_return
        return m

    with open(csv_path if main_process else os.devnull, "a" if resumed_csv else "w",
              newline="") as f:
        def emit(chunk_no: int, m: dict, wall: float, dt: float, rate_seconds: float):
            """Writes chunk `chunk_no`'s rows (metrics.csv, TensorBoard); (3, "") where a value is
            not finite, else (None, its progress line)."""
            nonlocal writer, last
            m = with_ratio(m)
            steps = int(np.asarray(m["env_steps"])[0])
            rows = [{"chunk": chunk_no, "seed": s, **({"method": seed_labels[s]} if by_method else {}),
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
            sps = cfg.env_steps_per_chunk * cfg.num_seeds / rate_seconds
            if tb is not None:
                for k, v in m.items():
                    if k != "env_steps":
                        tb.add_scalar(k, float(np.mean(np.asarray(v))), steps)
                tb.add_scalar("perf/env_steps_per_second", sps, steps)
                tb.flush()
            bad = nonfinite(m)
            if bad:
                return stop_nonfinite(bad, chunk_no, steps), ""
            eta = np.median(chunk_times[-3:]) * (cfg.num_chunks - chunk_no)
            ev = np.asarray(m["eval/return"])
            last = {k: np.asarray(v) for k, v in m.items()}
            line = f"[chunk {chunk_no}/{cfg.num_chunks}] env steps {fmt_steps(steps)} | {fmt_steps(sps)} env steps/s | "
            if by_method:
                of = lambda k, f: method_means(m[k], seed_labels, f)  # noqa: E731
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
            return None, line + f" | ETA {fmt_time(eta)}"

        for c in range(start_chunk, cfg.num_chunks):
            if (options.time_limit is not None and chunk_times
                    and time.time() - t0 + chunk_times[-1] > options.time_limit):
                stopped_early = True
                save_checkpoint(c)
                print(f"  time limit of {options.time_limit:.0f}s reached after {c} of "
                      f"{cfg.num_chunks} chunks; saving the run as it stands", flush=True)
                break
            tc = time.time()
            if riding:  # this chunk's training metrics; the last chunk's evaluation
                rs, m, ev = step(rs)
                m, ev = dict(parallel.to_host(m)), dict(parallel.to_host(ev))
            else:
                rs, m = step(rs)
                m = dict(parallel.to_host(m))
            dt = time.time() - tc
            chunk_times.append(dt - step.waited)  # the rate to expect of later chunks
            wall = time.time() - t0
            lines = []  # printed once the checkpoint is in: a killed run's last line is resumable
            if riding:
                if pending is not None:
                    status, line = emit(pending["chunk"], {**pending["metrics"], **ev},
                                        pending["wall"], pending["dt"], pending["rate"])
                    if status:
                        return status
                    lines.append(line)
                bad = nonfinite(m)
                if bad:
                    return stop_nonfinite(bad, c + 1, int(np.asarray(m["env_steps"])[0]))
                pending = {"chunk": c + 1, "metrics": m, "wall": wall, "dt": dt,
                           "rate": chunk_times[-1]}
            else:
                status, line = emit(c + 1, m, wall, dt, chunk_times[-1])
                if status:
                    return status
                lines.append(line)
            # The snapshot before the checkpoint: a run killed between the two redoes the chunk
            # and finds its snapshot written (the same state: a resumed run equals the unbroken).
            if options.policy_every and (c + 1) % options.policy_every == 0:
                save_policy_snapshot(c + 1)
            if (c + 1) % options.checkpoint_every == 0 or c + 1 == cfg.num_chunks:
                save_checkpoint(c + 1)
            for line in lines:
                print(line, flush=True)
        if riding and pending is not None:
            # The last policy, which no chunk follows: its own evaluation. Where the time limit
            # stopped the run, only for the summary and the export (the resumed run's next chunk
            # evaluates it for the row, as an unbroken run does).
            m = {**pending["metrics"], **dict(parallel.to_host(step.evaluate_last(rs)))}
            if stopped_early:
                last = {k: np.asarray(v) for k, v in with_ratio(m).items()}
            else:
                status, line = emit(pending["chunk"], m, pending["wall"], pending["dt"],
                                    pending["rate"])
                if status:
                    return status
                print(line, flush=True)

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
        "first_training_step_seconds": t_first, "compile_cache": options.compile_cache,
        "train_seconds": time.time() - t_train, "total_seconds": time.time() - t0,
        "steady_env_steps_per_second": cfg.env_steps_per_chunk * cfg.num_seeds / float(np.mean(steady)),
        "final": {k: [float(x) for x in np.atleast_1d(v)] for k, v in last.items()},
        "git_revision": revision,
    }
    checkpoint.write_json(run_dir / "summary.json", summary)
    score = (method_means(last["eval/return"], seed_labels, ".1f") if by_method
             else f"{np.mean(last['eval/return']):.1f}")
    print(f"done in {fmt_time(summary['total_seconds'])}: eval return {score}, forward velocity "
          f"{np.mean(last['eval/forward_velocity']):.2f}; wrote {run_dir}", flush=True)
    for line in closing_lines(cfg, run_dir, size_note, bool(pretrained_return),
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
        f"{fmt_steps(meta.get('env_steps', 0))} env steps (the best seed of its run; "
        f"{meta.get('results', 'docs/results.md')}), evaluated here: eval return {ret:.1f}"
        f"{ratio} over {steps} steps, back in the training distribution in {m['num_returned']} of "
        f"{len(stats)} episodes"
        + (f", after {m['steps_to_return']:.0f} steps" if m["num_returned"] else ""),
        f"watch it: python -m srlar_jax.evaluate --pretrained recovered --env {cfg.env} "
        f"--model {cfg.model} --video {cfg.env}-recovered.mp4",
    ]


def closing_lines(cfg, run_dir, size_note: str, ratio: bool,
                   stopped_at: int | None = None) -> list[str]:
    """Three lines: what the figures mean, what the run was (`stopped_at`: the env steps per
    seed where the time limit stopped it), the next commands."""
    meaning = ("eval return: the task reward of deterministic episodes"
               + (", 0 while out of distribution (the paper's score); returned: the share of "
                  "them that got back to the training distribution" if cfg.phase == "recover"
                  else ""))
    if ratio:
        meaning += "; ratio: eval return / pi_pre's normal-env return"
    what = ((f"{fmt_steps(stopped_at)} of " if stopped_at is not None else "")
            + f"{fmt_steps(cfg.total_env_steps)} env steps per seed"
            + (f" (stopped by the time limit; --resume {run_dir} continues it)"
               if stopped_at is not None else "")
            + (" (a CPU demonstration: far too short to recover; a GPU runs the full protocol)"
               if size_note.startswith("demo") and cfg.phase == "recover" else ""))
    nxt = (f"next: python -m srlar_jax.plot {run_dir} | python -m srlar_jax.evaluate --run "
           f"{run_dir} --episodes 16 [--video {run_dir}/episode.mp4]")
    return [meaning, what, nxt]
