"""Where a training iteration's time goes on the device: a profiler trace of one training
chunk, its kernels summed by the stage whose named scope launched them.

    python3 experiments/benchmarks/trace_chunk.py --out $OUT/trace.json           # one GPU, bench settings
    python experiments/benchmarks/trace_chunk.py --num-envs 8 --batch 64 --hidden 32 32 --iterations 3 \
        --min-replay-size 64 --max-replay-size 4096 --variants sac --out /tmp/trace.json  # CPU
    python3 experiments/benchmarks/trace_chunk.py --train-args '--env ant --retrain.methods srlar sac \
        --num-seeds 10' --out $OUT/trace.json      # the program that train command would run
    python3 experiments/benchmarks/trace_chunk.py --iterations 40 --train-args \
        '--env ant --retrain.method srlar' '--env ant --retrain.methods srlar aux_only kl_only sac \
        --num-seeds 20' --out $OUT/replicas.json   # 1 and 20 replicas: aggregate updates/s

For each variant (--variants: the training phase's SAC, and SRL-AR retraining from the shipped
Ant pi_pre with the encoder on every update) and each set of XLA options (--xla-options, JSON
objects; `{}` is XLA's defaults), it builds our trainer at `bench_throughput.py`'s settings
(Ant, 2048 envs, batch 4096, 8 updates an iteration, one seed), compiles its training chunk
(`train.compiled_chunk_parts`, no evaluation) of --iterations iterations, runs it once to warm
up, times --repeats runs, then runs it once more under `jax.profiler.trace` and reads the trace.
With --train-args it traces instead the training chunk that `python -m srlar_jax.train ARGS`
would build (its env, protocol, methods and seeds), at --iterations iterations, for each ARGS
given, in their order; each row has its aggregate gradient updates/s (replicas x updates), and
the log its ratio to the first row's:

- device busy time: the union of the intervals in which a kernel (or copy) runs on the GPU,
  against the wall time of the traced call: a busy fraction well below 1 means the GPU waits
  between kernels (launch overhead), near 1 that the kernels themselves take the time;
- kernels per iteration, and each kernel's mean length;
- the kernels' time by stage: the named scopes of `train/` (collect, with the physics
  `pipeline_step` apart, store, sample, and in the updates sac_update) and `retrain.py`
  (encoder_update, encoder_forward, aux_reward), read from each kernel's XLA op name. On a GPU
  only kernels launched one by one carry that name (the event's `name` argument). XLA's
  defaults put most kernels into command buffers (CUDA graphs), whose events name only the
  graph (`hlo_op` command_buffer_N): their time counts as "other", and the share of kernel time
  in graphs is reported beside the scopes. For a full split by stage, trace once more with
  command buffers off: `--xla-options '{}' '{"xla_gpu_enable_command_buffer": ""}'` (the
  same program, its kernels launched one by one: its wall time is not the defaults'). With
  WHILE or CONDITIONAL command buffers the profiler misses kernels inside the graphs (H200,
  2026-12-20: 1338 events an iteration against 2175 at the defaults), so there only the wall
  time compares;
- the 25 kernels that take the most time, each with its `hlo_op`.

Kernels whose event names no op path (with command buffers off on an H200, 43% of SAC's kernel
time, 2026-12-20) are placed through the compiled program's optimized HLO: an instruction's
op_name metadata, or for a fusion the commonest scope of the ops inside it (`hlo_scopes`).
--keep-trace also writes that HLO text (`hlo-<variant>-xla<i>.txt.gz`).

On a CPU the trace holds no device stream, so only the wall times mean something there.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import glob
import gzip
import json
import os
import pathlib
import re
import shlex
import shutil
import statistics
import sys
import tempfile
import time

import jax
import numpy as np

from _args import json_object

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import bench_throughput as bench  # noqa: E402

# Innermost first: a kernel belongs to the first of these its op name holds.
SCOPES = ("encoder_update", "encoder_forward", "aux_reward", "sac_update", "pipeline_step",
          "collect", "store", "sample", "updates")


def _event_text(ev: dict) -> str:
    """Every string of a trace event (its name and args), where the XLA op name may be."""
    parts = [ev.get("name", "")]
    parts += [v for v in (ev.get("args") or {}).values() if isinstance(v, str)]
    return " ".join(parts)


def in_command_buffer(ev: dict) -> bool:
    """Whether a GPU kernel ran inside a command buffer (a CUDA graph): such events name the
    graph, not the op, so their scope cannot be read."""
    args = ev.get("args") or {}
    return "cuda_graph_id" in args or str(args.get("hlo_op", "")).startswith("command_buffer")


def scope_of(text: str) -> str:
    for s in SCOPES:
        if s in text:
            return "collect/" + s if s == "pipeline_step" else s
    return "other"


_HLO_COMPUTATION = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s*\(.*\)\s*->.*\{\s*$")
_HLO_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=")
_HLO_CALLS = re.compile(r"\bcalls=%?([\w.\-]+)")
_HLO_OP_NAME = re.compile(r'op_name="([^"]*)"')


def hlo_scopes(hlo_text: str) -> dict[str, str]:
    """The stage of each instruction of an optimized HLO module (`compiled.as_text()`), by
    instruction name (a GPU kernel's `hlo_op`): the scope its own op_name metadata names, else
    the commonest scope among the instructions of the computation it calls (a fusion's body),
    recursively. Instructions with neither are left out. A kernel event that names no op path
    (H200, 2026-12-20: 43% of SAC's kernel time with command buffers off) is placed by it."""
    comps: dict[str, list[tuple[str, str, str | None]]] = {}
    body = None
    for line in hlo_text.splitlines():
        m = _HLO_COMPUTATION.match(line)
        if m:
            body = comps.setdefault(m.group(1), [])
            continue
        if body is None:
            continue
        if line.strip() == "}":
            body = None
            continue
        m = _HLO_INSTRUCTION.match(line)
        if m:
            op, calls = _HLO_OP_NAME.search(line), _HLO_CALLS.search(line)
            # Each instruction's own scope, read once: both passes below need it.
            body.append((m.group(1), scope_of(op.group(1)) if op else "other",
                         calls.group(1) if calls else None))

    votes: dict[str, collections.Counter] = {}

    def inner(comp: str) -> collections.Counter:
        if comp not in votes:
            votes[comp] = collections.Counter()  # a guard against cycles
            c = collections.Counter()
            for _, s, calls in comps.get(comp, []):
                if s != "other":
                    c[s] += 1
                elif calls:
                    c.update(inner(calls))
            votes[comp] = c
        return votes[comp]

    out = {}
    for instrs in comps.values():
        for name, s, calls in instrs:
            if s == "other" and calls and inner(calls):
                s = inner(calls).most_common(1)[0][0]
            if s != "other":
                out[name] = s
    return out


def _union_length(intervals) -> float:
    total, end = 0.0, -float("inf")
    for a, b in sorted(intervals):
        if b <= end:
            continue
        total += b - max(a, end)
        end = b
    return total


def perfetto_file(trace_dir: str) -> str | None:
    """The perfetto trace `jax.profiler.trace(trace_dir, create_perfetto_trace=True)` wrote."""
    found = glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True)
    return found[0] if found else None


def read_trace(trace_dir: str, iterations: int, wall_seconds: float,
               hlo: dict[str, str] | None = None) -> dict:
    """The device's kernels of the one traced call (perfetto JSON), summed; `hlo` (from
    `hlo_scopes`) places kernels whose event names no op path."""
    path = perfetto_file(trace_dir)
    if path is None:
        return {"error": f"no perfetto_trace.json.gz under {trace_dir}"}
    with gzip.open(path) as f:
        data = json.load(f)
    events = data["traceEvents"] if isinstance(data, dict) else data
    names, threads = {}, {}
    for ev in events:
        if ev.get("ph") == "M" and ev.get("name") == "process_name":
            names[ev["pid"]] = ev["args"]["name"]
        if ev.get("ph") == "M" and ev.get("name") == "thread_name":
            threads[(ev["pid"], ev.get("tid"))] = ev["args"]["name"]
    device_pids = {p for p, n in names.items() if "GPU" in n or "/device:" in n}
    kernels = [ev for ev in events if ev.get("ph") == "X" and ev.get("pid") in device_pids
               and "dur" in ev]
    out = {"processes": {str(k): v for k, v in names.items()},
           "device_threads": dict(collections.Counter(
               threads.get((e["pid"], e.get("tid")), str(e.get("tid"))) for e in kernels)),
           "num_device_events": len(kernels), "sample_events": kernels[:12]}
    # The device process holds its streams' kernels and copies ("Stream #N...") and, on lines
    # of their own, the same time again grouped as XLA ops and modules: each line is summed
    # apart, the streams' lines together.
    lines = collections.defaultdict(list)
    for e in kernels:
        t = threads.get((e["pid"], e.get("tid")), "")
        lines["streams" if "Stream" in t or not t else t].append(e)
    out["lines"] = {line: summarize(evs, iterations, wall_seconds, hlo)
                    for line, evs in lines.items()}
    return out


def summarize(evs: list[dict], iterations: int, wall_seconds: float,
              hlo: dict[str, str] | None = None) -> dict:
    """The events of one trace line (or the streams together), per iteration, by scope. An
    event whose own text names no scope is placed by its `hlo_op` in `hlo`, if given."""
    busy_us = _union_length((e["ts"], e["ts"] + e["dur"]) for e in evs)
    span_us = max(e["ts"] + e["dur"] for e in evs) - min(e["ts"] for e in evs)
    by_scope, count_scope = collections.Counter(), collections.Counter()
    by_name = collections.defaultdict(lambda: [0.0, 0, "", ""])
    from_hlo_us = graph_us = 0.0
    for e in evs:
        s = scope_of(_event_text(e))
        hlo_op = str((e.get("args") or {}).get("hlo_op", ""))
        graph = in_command_buffer(e)
        graph_us += e["dur"] if graph else 0.0
        # A command buffer's hlo_op names the graph, not the kernel: never placed.
        if s == "other" and hlo and hlo_op in hlo and not graph:
            s = hlo[hlo_op]
            from_hlo_us += e["dur"]
        by_scope[s] += e["dur"]
        count_scope[s] += 1
        row = by_name[e["name"]]
        row[0] += e["dur"]
        row[1] += 1
        row[2] = s
        row[3] = hlo_op
    event_us = sum(by_scope.values())
    return {
        "wall_ms_per_iteration": 1e3 * wall_seconds / iterations,
        "span_ms_per_iteration": span_us / 1e3 / iterations,
        "busy_ms_per_iteration": busy_us / 1e3 / iterations,
        "busy_fraction_of_wall": busy_us / 1e6 / wall_seconds,
        "events_per_iteration": len(evs) / iterations,
        "summed_ms_per_iteration": event_us / 1e3 / iterations,
        "mean_event_us": event_us / len(evs),
        # Kernel time whose scope reads as "other" because it ran inside a CUDA graph.
        "command_buffer_share": graph_us / event_us if event_us else 0.0,
        # Kernel time placed through the HLO module's metadata (`hlo_scopes`), not the event.
        "hlo_placed_share": from_hlo_us / event_us if event_us else 0.0,
        "by_scope": {s: {"ms_per_iteration": us / 1e3 / iterations,
                         "share": us / event_us,
                         "events_per_iteration": count_scope[s] / iterations}
                     for s, us in by_scope.most_common()},
        "top": [{"name": n, "ms_per_iteration": v[0] / 1e3 / iterations,
                 "calls_per_iteration": v[1] / iterations, "scope": v[2], "hlo_op": v[3]}
                for n, v in sorted(by_name.items(), key=lambda kv: -kv[1][0])[:25]],
    }


def train_command_config(train_args: str):
    """The config `python -m srlar_jax.train TRAIN_ARGS` would run, and a name for it."""
    from srlar_jax import cli

    cfg = cli.parse(shlex.split(train_args))[0].config
    return cfg, "+".join(cfg.retrain.methods or (cfg.retrain.method,))


def trace_variant(args, method: str, xla: dict, xla_index: int = 0,
                  train_args: str | None = None) -> dict:
    from srlar_jax import cli, pretrained, train as train_lib

    if train_args:
        cfg, method = train_command_config(train_args)
        method = f"{method}_x{cfg.num_seeds}"
    else:
        bargs = bench.parse_args([
            "--out", "unused", "--sac-num-envs", str(args.num_envs), "--sac-batch",
            str(args.batch), "--grad-updates", str(args.grad_updates), "--min-replay-size",
            str(args.min_replay_size), "--max-replay-size", str(args.max_replay_size),
            "--num-evals", "2", "--hidden", *map(str, args.hidden)])
        cfg = bench.our_config(bargs, 1, method, 1)
    spi = cfg.steps_per_iteration
    cfg = dataclasses.replace(cfg, num_evals=1,
                              total_env_steps=(cfg.prefill_iterations + args.iterations) * spi)
    assert cfg.iterations_per_chunk == args.iterations, cfg.iterations_per_chunk
    initial = (pretrained.load(cfg.retrain.pretrained, cfg)[0]
               if cfg.phase == "recover" else None)
    trainer = train_lib.make_trainer(cfg, initial)
    start, _ = train_lib.compiled_seed_functions(trainer)
    chunk, _ = train_lib.compiled_chunk_parts(trainer)
    keys = train_lib.seed_keys(cfg)
    t0 = time.perf_counter()
    start = start.lower(keys).compile(xla or None)
    rs = jax.block_until_ready(start(keys))
    t1 = time.perf_counter()
    chunk = chunk.lower(rs, train_lib.abstract_flag()).compile(xla or None)
    t2 = time.perf_counter()
    rs = jax.block_until_ready(chunk(rs, train_lib.prefill_flag(trainer, True))[0])
    t3 = time.perf_counter()
    hlo_text = chunk.as_text()
    hlo = hlo_scopes(hlo_text)
    bench.log(f"  {method} {xla or 'defaults'}: init {t1 - t0:.1f}s, train chunk compile "
              f"{t2 - t1:.1f}s, prefill {t3 - t2:.1f}s")
    train = train_lib.prefill_flag(trainer, False)
    rs, m, _ = jax.block_until_ready(chunk(rs, train))  # warm-up
    times = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        rs, m, _ = jax.block_until_ready(chunk(rs, train))
        times.append(time.perf_counter() - t)
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            t = time.perf_counter()
            rs, m, _ = jax.block_until_ready(chunk(rs, train))
            traced = time.perf_counter() - t
        trace = read_trace(d, args.iterations, traced, hlo)
        found = perfetto_file(d)
        if args.keep_trace and found and os.path.getsize(found) < 15 * 2**20:
            # trace-<variant>-xla<i>: i indexes --xla-options as given; hlo-... the program's
            # optimized HLO, whose instruction names the trace's hlo_op arguments give.
            os.makedirs(args.keep_trace, exist_ok=True)
            shutil.copy(found, os.path.join(args.keep_trace,
                                            f"trace-{method}-xla{xla_index}.json.gz"))
            with gzip.open(os.path.join(args.keep_trace, f"hlo-{method}-xla{xla_index}.txt.gz"),
                           "wt") as f:
                f.write(hlo_text)
    med = statistics.median(times)
    updates_per_second = cfg.num_seeds * cfg.grad_updates_per_iteration * args.iterations / med
    finite = bool(np.all(np.isfinite(np.asarray(m["sac/critic_loss"]))))
    st = trace.get("lines", {}).get("streams", {})
    bench.log(f"  {method} {xla or 'defaults'}: {1e3 * med / args.iterations:.2f} ms an "
              f"iteration untraced ({cfg.steps_per_iteration * args.iterations / med:,.0f} env "
              f"steps/s a seed, {cfg.num_seeds} seed(s), {updates_per_second:,.0f} updates/s in "
              f"all), traced {1e3 * traced / args.iterations:.2f}; device busy "
              f"{st.get('busy_ms_per_iteration', float('nan')):.2f} ms, "
              f"{st.get('events_per_iteration', float('nan')):.0f} kernels an iteration; "
              f"lines {trace.get('device_threads')}")
    for line, v in trace.get("lines", {}).items():
        bench.log(f"    [{line}] busy {v['busy_ms_per_iteration']:.3f} ms, summed "
                  f"{v['summed_ms_per_iteration']:.3f} ms, {v['events_per_iteration']:.0f} events"
                  f"; {v['command_buffer_share']:.0%} of the kernel time inside command buffers"
                  f", {v['hlo_placed_share']:.0%} placed through the HLO's metadata"
                  + (" (no op names: read as 'other'; trace with --xla-options "
                     "'{\"xla_gpu_enable_command_buffer\": \"\"}' for their scopes)"
                     if v["command_buffer_share"] > 0.05 else ""))
        for sc, w in v["by_scope"].items():
            bench.log(f"      {sc:24s} {w['ms_per_iteration']:7.3f} ms {w['share']:6.1%} "
                      f"{w['events_per_iteration']:7.1f} events")
    return {"method": method, "xla_options": xla, "num_envs": cfg.num_envs,
            "num_seeds": cfg.num_seeds, "train_args": train_args,
            "batch_size": cfg.batch_size, "grad_updates_per_iteration":
            cfg.grad_updates_per_iteration, "iterations": args.iterations,
            "init_seconds": t1 - t0, "compile_seconds": t2 - t1, "prefill_seconds": t3 - t2,
            "chunk_seconds": times, "median_ms_per_iteration": 1e3 * med / args.iterations,
            "env_steps_per_second": cfg.steps_per_iteration * args.iterations / med,
            "updates_per_second": updates_per_second,
            "traced_seconds": traced, "critic_loss_finite": finite,
            "hlo_instructions_scoped": len(hlo), "trace": trace}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="JSON file the results are written to.")
    p.add_argument("--variants", nargs="+", default=["sac", "srlar"], choices=["sac", "srlar"])
    p.add_argument("--xla-options", type=json_object, nargs="+", default=[{}], metavar="JSON",
                   help="Sets of XLA options our programs are compiled with, one run each.")
    p.add_argument("--num-envs", type=int, default=2048)
    p.add_argument("--batch", type=int, default=4096)
    p.add_argument("--grad-updates", type=int, default=8)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--min-replay-size", type=int, default=8192)
    p.add_argument("--max-replay-size", type=int, default=4_000_000)
    p.add_argument("--iterations", type=int, default=20, help="Iterations of the traced chunk.")
    p.add_argument("--repeats", type=int, default=3, help="Untraced timed chunks.")
    p.add_argument("--train-args", metavar="ARGS", nargs="+",
                   help="Trace the chunk of `python -m srlar_jax.train ARGS` (one string each) "
                        "instead of the bench settings (--variants, sizes and replay sizes unused).")
    p.add_argument("--keep-trace", metavar="DIR",
                   help="Copy each perfetto trace (under 15 MiB) into this folder.")
    args = p.parse_args(argv)
    dev = jax.devices()[0]
    result = {"command": " ".join([sys.executable, *sys.argv]), "device_kind": dev.device_kind,
              "platform": dev.platform, "versions": bench.package_versions(),
              "args": vars(args), "rows": []}
    runs = ([("train_args", a) for a in args.train_args] if args.train_args
            else [(v, None) for v in args.variants])
    for i, xla in enumerate(args.xla_options):
        for method, train_args in runs:
            try:
                result["rows"].append(trace_variant(args, method, xla, i, train_args))
                first = next(r for r in result["rows"] if "updates_per_second" in r)
                bench.log(f"  {result['rows'][-1]['method']}: "
                          f"{result['rows'][-1]['updates_per_second'] / first['updates_per_second']:.2f}x "
                          f"the aggregate updates/s of {first['method']}")
            except Exception as e:  # keep the other rows
                import traceback
                result["rows"].append({"method": method, "xla_options": xla,
                                       "error": f"{type(e).__name__}: {e}",
                                       "traceback": traceback.format_exc()})
                bench.log(result["rows"][-1]["traceback"])
            bench.release_memory()
            tmp = args.out + ".tmp"
            with open(tmp, "w") as f:
                json.dump(result, f, indent=1, default=str)
            os.replace(tmp, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
