"""experiments/benchmarks/trace_chunk.py's reading of a profiler trace, on a synthetic perfetto file whose
kernels, gaps and scopes are known: busy time, events per iteration and time by scope are
counted here by hand from the events written."""

from __future__ import annotations

import gzip
import json
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments" / "benchmarks"))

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


# The optimized HLO text of XLA (jax 0.11.2's `compiled.as_text()`), cut down: one fusion with
# its own op_name, one without (its body's ops name the scope), one whose body names none.
_HLO = """HloModule jit_train_chunk, is_scheduled=true

%fused_computation.12 (param_0.1: f32[8,8]) -> f32[8,8] {
  %param_0.1 = f32[8,8]{1,0} parameter(0)
  %tanh.0 = f32[8,8]{1,0} tanh(%param_0.1), metadata={op_name="jit(train_chunk)/while/body/updates/sac_update/tanh" stack_frame_id=7}
  %add.2 = f32[8,8]{1,0} add(%tanh.0, %param_0.1), metadata={op_name="jit(train_chunk)/while/body/updates/sac_update/add"}
  ROOT %mul.8 = f32[8,8]{1,0} multiply(%add.2, %add.2), metadata={op_name="jit(train_chunk)/while/body/add"}
}

%fused_computation.13 (param_0.2: f32[8]) -> f32[8] {
  %param_0.2 = f32[8]{0} parameter(0)
  ROOT %sin.2 = f32[8]{0} sine(%param_0.2)
}

%region_1.3 (p: (s32[], f32[8,8])) -> (s32[], f32[8,8]) {
  %p = (s32[], f32[8,8]{1,0}) parameter(0)
  %get-tuple-element.5 = f32[8,8]{1,0} get-tuple-element(%p), index=1
  %loop_add_and_fusion.1 = f32[8,8]{1,0} fusion(%get-tuple-element.5), kind=kLoop, calls=%fused_computation.12
  %loop_sine_fusion = f32[8]{0} fusion(%get-tuple-element.5), kind=kLoop, calls=%fused_computation.13
  %sort.80 = f32[8]{0} sort(%loop_sine_fusion), dimensions={0}, metadata={op_name="jit(train_chunk)/while/body/updates/encoder_update/sort"}
  ROOT %tuple.4 = (s32[], f32[8,8]{1,0}) tuple(%get-tuple-element.5, %loop_add_and_fusion.1)
}

ENTRY %main.5 (x.1: f32[8,8]) -> f32[8,8] {
  %x.1 = f32[8,8]{1,0} parameter(0)
  ROOT %while.0 = (s32[], f32[8,8]{1,0}) while(%x.1), condition=%region_2.4, body=%region_1.3, metadata={op_name="jit(train_chunk)/while"}
}
"""


def test_hlo_scopes_reads_op_names_and_fusion_bodies():
    scopes = trace_chunk.hlo_scopes(_HLO)
    # The fusion names no op: two of its body's three ops are sac_update's (the root's "other").
    assert scopes["loop_add_and_fusion.1"] == "sac_update"
    assert scopes["sort.80"] == "encoder_update"
    assert scopes["tanh.0"] == "sac_update"
    # Nothing in or under them names a scope: left out, so their kernels stay "other".
    assert "loop_sine_fusion" not in scopes and "while.0" not in scopes


def test_unnamed_kernels_placed_by_their_hlo_op(tmp_path):
    events = [
        _gpu(0, 8, "loop_add_and_fusion_1", hlo_op="loop_add_and_fusion.1"),  # no op path
        _gpu(8, 2, "sort_80_1", hlo_op="sort.80"),
        _gpu(10, 3, "loop_sine_fusion", hlo_op="loop_sine_fusion"),  # not in the HLO's scopes
        _gpu(13, 4, "gemm_fusion_dot_70",
             "jit(train_chunk)/while/body/collect/jit(pipeline_step)/dot", hlo_op="sort.80"),
        _gpu(17, 5, "loop_fusion_9", graph=True),  # a graph's hlo_op is never looked up
    ]
    _write(tmp_path, events)
    hlo = trace_chunk.hlo_scopes(_HLO)
    hlo["command_buffer_1"] = "sac_update"
    st = trace_chunk.read_trace(str(tmp_path), 1, 100e-6, hlo)["lines"]["streams"]
    scopes = {k: v["ms_per_iteration"] * 1e3 for k, v in st["by_scope"].items()}
    # The event's own op path wins over its hlo_op (gemm_fusion_dot_70: pipeline_step).
    assert scopes == pytest.approx({"sac_update": 8, "encoder_update": 2, "other": 8,
                                    "collect/pipeline_step": 4})
    assert st["hlo_placed_share"] == pytest.approx(10 / 22)
    assert {t["name"]: t["hlo_op"] for t in st["top"]}["sort_80_1"] == "sort.80"
    without = trace_chunk.read_trace(str(tmp_path), 1, 100e-6)["lines"]["streams"]
    assert without["by_scope"]["other"]["ms_per_iteration"] * 1e3 == pytest.approx(18)


def test_hlo_scopes_on_a_program_xla_compiled_here():
    """The parser against the text this jax's XLA writes: every fusion of a program in two
    named scopes is placed in its scope, with and without the fusions' own metadata."""
    import re

    import jax
    import jax.numpy as jnp

    def f(x, w):
        with jax.named_scope("sac_update"):
            y = jnp.tanh(x @ w) * jnp.exp(x.sum())

        def body(c, _):
            with jax.named_scope("collect"):
                return jnp.sin(c) * 2 + c, None
        return jax.lax.scan(body, y, None, length=3)[0]

    text = jax.jit(f).lower(jnp.ones((8, 8)), jnp.ones((8, 8))).compile().as_text()
    fusions = re.findall(r"%([\w.\-]+) = \S+ fusion\(", text)
    assert fusions
    for t in (text, re.sub(r"(fusion\(.*), metadata=\{[^}]*\}", r"\1", text)):
        scopes = trace_chunk.hlo_scopes(t)
        placed = {scopes.get(n) for n in fusions} - {None}
        assert placed == {"sac_update", "collect"}, (placed, fusions)


def test_train_args_give_the_config_that_train_command_runs():
    # --train-args: the traced config is the CLI's own parse of the command, methods and seeds
    # included, and the row is named by its methods.
    cfg, name = trace_chunk.train_command_config(
        "--env hopper --size demo --retrain.methods srlar sac --num-seeds 4 --num-envs 4")
    assert (cfg.env, cfg.num_seeds, cfg.num_envs, cfg.retrain.methods) == ("hopper", 4, 4,
                                                                          ("srlar", "sac"))
    assert name == "srlar+sac"
    cfg, name = trace_chunk.train_command_config("--env ant --size full --retrain.method sero")
    assert name == "sero" and cfg.num_envs == 16 and cfg.grad_updates_per_iteration == 16
