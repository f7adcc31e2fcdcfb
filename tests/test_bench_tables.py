"""experiments/benchmarks/bench_throughput.py's report (what --table prints) on a synthetic result, and its
program-memory figure on a program whose sizes are known.

Expected ratios are computed here from the values written, never taken from the script.
"""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments" / "benchmarks"))

import bench_throughput as bench

PHYSICS, BRAX = 500_000.0, 125_000.0
OURS = [("sac", 1, 1, 120_000.0, 3 * 2**30), ("sac", 5, 1, 400_000.0, None),
        ("srlar", 1, 8, 100_000.0, 2**30)]


def fake_result() -> dict:
    ours = []
    for method, n, k, sps, mem in OURS:
        r = {"num_seeds": n, "method": method, "encoder_update_every": k,
             "steady_env_steps_per_second": sps, "time_to_first_step": 50.0,
             "total_seconds": 60.0, "final_eval_return": 10.0}
        if mem is not None:  # files of before session 36 have no program memory
            r["program_memory_bytes"] = mem
        ours.append(r)
    ours.append({"num_seeds": 2, "method": "srlar", "encoder_update_every": 1,
                 "error": "RuntimeError: out of memory"})
    return {
        "args": {"sac_steps": 1000, "sac_num_envs": 64, "sac_batch": 32, "grad_updates": 2,
                 "srlar_seeds": [1, 2]},
        "env_steps": [{"task": "ant", "num_envs": 64, "ours": {"steps_per_second": PHYSICS},
                       "brax": {"steps_per_second": 2 * PHYSICS}, "ratio_ours_to_brax": 0.5},
                      {"task": "ant", "num_envs": 128, "ours": {"steps_per_second": 9e9},
                       "brax": {"steps_per_second": 9e9}, "ratio_ours_to_brax": 1.0}],
        "brax_sac": {"steady_env_steps_per_second": BRAX, "time_to_first_step_estimate": 70.0,
                     "time_to_first_callback": 30.0, "total_seconds": 90.0,
                     "final_eval_return": 20.0, "steady_training_sps_brax": 2 * BRAX},
        "our_sac": ours,
    }


def trainer_rows(markdown: str) -> list[list[str]]:
    table = markdown.split("updates\n\n")[1]
    lines = [ln for ln in table.splitlines() if ln.startswith("|")]
    return [[c.strip() for c in ln.strip("|").split("|")] for ln in lines]


def test_report_ratios_to_brax_and_to_the_physics_limit():
    rows = trainer_rows(bench.report(fake_result()))
    header, body = rows[0], rows[2:]
    assert all(len(r) == len(header) for r in rows), "a row is not as wide as the header"
    col = {name: i for i, name in enumerate(header)}
    brax = body[0]
    assert brax[col["ratio to Brax SAC"]] == "1.00"
    assert brax[col["ratio to physics limit (per seed)"]] == f"{BRAX / PHYSICS:.2f}"
    for row, (method, n, k, sps, mem) in zip(body[1:], OURS):
        assert f"{n} seed(s)" in row[0] and (method == "sac") == ("SAC" in row[0])
        assert row[col["env steps/s"]] == f"{sps:,.0f}"
        assert row[col["ratio to Brax SAC"]] == f"{sps / BRAX:.2f}"
        # the physics limit is one env batch's: several seeds are compared per seed
        assert row[col["ratio to physics limit (per seed)"]] == f"{sps / n / PHYSICS:.2f}"
        assert row[col["program memory"]] == ("n/a" if mem is None
                                              else f"{mem / 2**30:.2f} GiB")
    assert "failed: RuntimeError: out of memory" in body[-1][1]


def test_report_without_the_physics_limit_or_brax():
    result = fake_result()
    result["env_steps"][0]["num_envs"] = 32  # no raw-stepping row at the trainers' num_envs
    del result["brax_sac"]
    rows = trainer_rows(bench.report(result))
    col = rows[0].index("ratio to physics limit (per seed)")
    assert [r[col] for r in rows[2:-1]] == ["n/a"] * len(OURS)
    assert [r[rows[0].index("ratio to Brax SAC")] for r in rows[2:-1]] == ["n/a"] * len(OURS)
    assert "not measured in this run" in bench.report(result)


def test_table_flag_prints_a_result_file(tmp_path):
    path = tmp_path / "bench.json"
    path.write_text(json.dumps(fake_result()))
    out = subprocess.run([sys.executable, str(ROOT / "experiments" / "benchmarks" / "bench_throughput.py"),
                          "--table", str(path)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == bench.report(fake_result()).strip()
    refused = subprocess.run([sys.executable, str(ROOT / "experiments" / "benchmarks" / "bench_throughput.py")],
                             capture_output=True, text=True, timeout=300)
    assert refused.returncode == 2 and "--out is required" in refused.stderr


@pytest.mark.parametrize("donate", [False, True])
def test_program_memory_counts_arguments_outputs_and_aliasing(donate):
    x = jnp.ones(1000, jnp.float32)  # 4000 bytes in, 4000 out
    compiled = jax.jit(lambda v: v * 2, donate_argnums=(0,) if donate else ()).lower(x).compile()
    got = bench.program_memory_bytes(compiled)
    if got is None:
        pytest.skip("this backend gives no memory analysis")
    # donated: the output reuses the argument's buffer
    assert 4000 * (1 if donate else 2) <= got < 4000 * (1 if donate else 2) + 2000
