"""experiments/trace_chunk.py's reading of a profiler trace, on a synthetic perfetto file whose
kernels, gaps and scopes are known: busy time, events per iteration and time by scope are
counted here by hand from the events written."""

from __future__ import annotations

import gzip
import json
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import trace_chunk


def _write(tmp_path, events):
    meta = [{"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/host:CPU"}},
            {"ph": "M", "pid": 2, "name": "process_name", "args": {"name": "/device:GPU:0"}},
            {"ph": "M", "pid": 2, "tid": 7, "name": "thread_name",
             "args": {"name": "Stream #7(Compute)"}},
            {"ph": "M", "pid": 2, "tid": 8, "name": "thread_name", "args": {"name": "XLA Ops"}}]
    d = tmp_path / "plugins" / "profile" / "run"
    d.mkdir(parents=True)
    with gzip.open(d / "perfetto_trace.json.gz", "wt") as f:
        json.dump({"traceEvents": meta + events}, f)


def _k(ts, dur, name, op="", tid=7):
    return {"ph": "X", "pid": 2, "tid": tid, "ts": ts, "dur": dur, "name": name,
            "args": {"tf_op": op}}


def test_read_trace_sums_busy_time_and_scopes(tmp_path):
    events = [
        _k(0, 10, "loop_fusion_1", "jit(train_chunk)/while/body/collect/jit(pipeline_step)/add"),
        _k(10, 5, "loop_fusion_2", "jit(train_chunk)/while/body/collect/mul"),  # no gap
        _k(25, 20, "gemm_1", "jit(train_chunk)/while/body/updates/sac_update/dot_general"),
        _k(30, 5, "gemm_2", "jit(train_chunk)/while/body/updates/encoder_update/dot"),  # overlaps
        _k(60, 10, "reduce_1", "jit(train_chunk)/while/body/store/reduce"),
        _k(70, 10, "misc", "jit(train_chunk)/while/cond"),
        # The XLA Ops line repeats time; it is summed apart, not with the streams.
        _k(0, 80, "fusion.1", "jit(train_chunk)/while/body/collect/x", tid=8),
        # A host event is not the device's.
        {"ph": "X", "pid": 1, "tid": 1, "ts": 0, "dur": 500, "name": "PjitFunction"},
    ]
    _write(tmp_path, events)
    iterations, wall = 2, 200e-6  # 200 us of wall clock for the call
    out = trace_chunk.read_trace(str(tmp_path), iterations, wall)
    st = out["lines"]["streams"]
    # Intervals [0,15] [25,45] [60,80] (gemm_2 inside gemm_1): 15 + 20 + 20 us busy.
    assert st["busy_ms_per_iteration"] == pytest.approx(55 / 1e3 / iterations)
    assert st["busy_fraction_of_wall"] == pytest.approx(55e-6 / wall)
    assert st["span_ms_per_iteration"] == pytest.approx(80 / 1e3 / iterations)
    assert st["events_per_iteration"] == 6 / iterations
    assert st["summed_ms_per_iteration"] == pytest.approx(60 / 1e3 / iterations)
    scopes = {k: v["ms_per_iteration"] * 1e3 * iterations for k, v in st["by_scope"].items()}
    assert scopes == pytest.approx({"collect/pipeline_step": 10, "collect": 5, "sac_update": 20,
                                    "encoder_update": 5, "store": 10, "other": 10})
    assert st["top"][0]["name"] == "gemm_1" and st["top"][0]["scope"] == "sac_update"
    ops = out["lines"]["XLA Ops"]
    assert ops["summed_ms_per_iteration"] == pytest.approx(80 / 1e3 / iterations)
    assert out["num_device_events"] == 7


def test_scope_of_prefers_the_inner_stages():
    assert trace_chunk.scope_of("updates/sgd/encoder_update/sac_update") == "encoder_update"
    assert trace_chunk.scope_of("while/body/updates/sac_update/dot") == "sac_update"
    assert trace_chunk.scope_of("while/body/updates/add") == "updates"
    assert trace_chunk.scope_of("while/cond/lt") == "other"


def _gpu(ts, dur, name, op_path=None, hlo_op="fusion.1", graph=False):
    """A kernel event in the form an H200 trace of jax 0.11.2 writes (2026-12-20): one launched
    alone names its op path in args["name"]; one inside a command buffer names only the graph."""
    args = {"hlo_module": "jit_train_chunk", "tf_op": "XlaModule:",
            "hlo_op": "command_buffer_1" if graph else hlo_op}
    if graph:
        args.update(cuda_graph_id="44", cuda_graph_node_id="188978561024")
    if op_path is not None:
        args["name"] = op_path
    return {"ph": "X", "pid": 2, "tid": 7, "ts": ts, "dur": dur, "name": name, "args": args}


def test_gpu_kernels_scoped_by_their_op_path_and_graphs_counted_apart(tmp_path):
    events = [
        _gpu(0, 4, "void potrf_cta_lower_batch<float, float, 16>(int, int, int)",
             "jit(train_chunk)/vmap()/while/body/eval_jaxpr/collect/while/body/eval_jaxpr/"
             "vmap(jit(pipeline_step))/while/body/step/forward/jit(_cholesky)/cholesky",
             hlo_op="cholesky.66"),
        _gpu(4, 6, "loop_select_fusion_4",
             "jit(train_chunk)/vmap()/while/body/updates/while/body/sac_update/select_n",
             hlo_op="loop_select_fusion.4"),
        _gpu(10, 30, "loop_add_and_fusion_1", graph=True),   # in a graph: no op path
        _gpu(40, 10, "gemm_fusion_dot_70", graph=True),
    ]
    _write(tmp_path, events)
    st = trace_chunk.read_trace(str(tmp_path), 1, 100e-6)["lines"]["streams"]
    scopes = {k: v["ms_per_iteration"] * 1e3 for k, v in st["by_scope"].items()}
    assert scopes == pytest.approx({"collect/pipeline_step": 4, "sac_update": 6, "other": 40})
    assert st["command_buffer_share"] == pytest.approx(40 / 50)
