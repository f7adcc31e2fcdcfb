"""The benchmark scripts run end to end on the CPU at tiny sizes and write what they claim
(structure only: CPU timings mean nothing, and benchmarks are not timed tests)."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _run(script, *args, timeout=900):
    return subprocess.run([sys.executable, str(ROOT / "experiments" / script), *args],
                          capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def test_profile_step_times_every_stage_of_each_variant(tmp_path):
    out = tmp_path / "profile.json"
    p = _run("profile_step.py", "--env", "hopper", "--size", "demo", "--variants", "kl_only",
             "srlar", "--iterations", "4", "--repeats", "1", "--loop", "2", "--out", str(out))
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(out.read_text())
    assert set(res["variants"]) == {"kl_only", "srlar"}
    for v in res["variants"].values():
        assert all(v["ms"][s] > 0 for s in ("collect", "store", "sample", "update"))
        assert abs(sum(v["share_of_stage_sum"].values()) - 1) < 1e-3
    e = res["encoder_and_aux"]
    srlar, kl = res["variants"]["srlar"]["ms"], res["variants"]["kl_only"]["ms"]
    assert abs(e["update_ms"] - (srlar["update"] - kl["update"])) < 1e-2
    assert "| srlar |" in res["table"]


def test_encoder_step_bench_agrees_with_the_pair_loss(tmp_path):
    out = tmp_path / "enc.json"
    p = _run("bench_encoder_step.py", "--batch", "64", "--repeats", "2", "--out", str(out))
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["max_abs_difference"] < 1e-4 and res["now_ms"] > 0 and res["before_ms"] > 0
