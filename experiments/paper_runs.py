"""The paper's runs as a queue that each device call advances, picking up where the last stopped.

    # a device call (10 minutes): as much of the queue as fits in --budget seconds
    python3 experiments/paper_runs.py --tasks ant --methods srlar sero sac aux_only kl_only \
        --budget 540 -- --num-seeds 5 --total-env-steps 5000000 --num-evals 10
    # the next call: the same command (on a machine still warm; runs/ must still be there)

Jobs, in order, per task: one retraining run per method, each from the task's shipped pi_pre
(`srlar_jax/assets/pretrained/<model>/<task>`, and `<task>-sero`, SeRO's dropout-trained one,
for sero). With `--one-program` the methods other than sero are one job
(`retrain-<task>-srlar-sac...`, `--retrain.methods`), its --num-seeds multiplied by their
count. With `--pi-pre train` the pi_pre are trained first instead, all seeds in one program
(the CLI keeps its best seed): `train-<task>` (the training phase) for the other methods and
`train-<task>-sero` (`--phase train --retrain.method sero`; left out when sero is not asked
for) for sero.

For each job, in `--root`/`<job>`: a `summary.json` without `stopped_by_time_limit` means done
(skipped); a `config.json` means started: continued with `--resume`; otherwise it starts. Each
gets `--time-limit` = what is left of `--budget`, and no job starts with less than
--min-seconds left. The flags after `--` go to every job (they must stay the same from call to
call: `--resume` refuses a changed config). After each job its directory, checkpoints left
out, is packed into `$OUT/<job>.tar.gz` (when OUT is set), and `--root`/status.json records
every job's state; the script prints that table and exits 0 when the whole queue is done,
3 when jobs remain.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tarfile
import time

from _results import METHODS
from srlar_jax import rundir
from srlar_jax.config import SIZES
from srlar_jax.methods import SRLAR_PROGRAM

ONE_PROGRAM = SRLAR_PROGRAM
"""The methods `--one-program` runs together: those `--retrain.methods` can hold."""


def jobs(tasks, methods, pi_pre: str, one_program: bool = False) -> list[dict]:
    out = []
    for task in tasks:
        if pi_pre == "train":
            out.append({"name": f"train-{task}", "args": ["--env", task, "--phase", "train"]})
            if "sero" in methods:
                out.append({"name": f"train-{task}-sero", "args": [
                    "--env", task, "--phase", "train", "--retrain.method", "sero"]})
        together = [m for m in methods if m in ONE_PROGRAM] if one_program else []
        if len(together) > 1:
            out.append({"name": f"retrain-{task}-{'-'.join(together)}",
                        "pre": None if pi_pre == "shipped" else f"train-{task}",
                        "methods": together,
                        "args": ["--env", task, "--phase", "recover", "--retrain.methods", *together]})
        for m in methods:
            if len(together) > 1 and m in together:
                continue
            pre = (None if pi_pre == "shipped" else
                   f"train-{task}-sero" if m == "sero" else f"train-{task}")
            out.append({"name": f"retrain-{task}-{m}", "pre": pre,
                        "args": ["--env", task, "--phase", "recover", "--retrain.method", m]})
    return out


def seeds_for(job: dict, extra: list[str]) -> list[str]:
    """`extra` with its --num-seeds (1 if absent) multiplied by the job's methods: each method
    of a one-program job gets --num-seeds seeds."""
    if "methods" not in job:
        return extra
    extra = list(extra)
    k = len(job["methods"])
    for i, arg in enumerate(extra):
        if arg == "--num-seeds":
            extra[i + 1] = str(int(extra[i + 1]) * k)
            return extra
        if arg.startswith("--num-seeds="):
            extra[i] = f"--num-seeds={int(arg.split('=', 1)[1]) * k}"
            return extra
    return extra + ["--num-seeds", str(k)]


def state(run: pathlib.Path) -> str:
    if rundir.is_complete(run):
        return "done"
    return "started" if (run / "config.json").exists() else "new"


def pack(run: pathlib.Path, out: pathlib.Path) -> None:
    tmp = out / f".{run.name}.tar.gz.part"
    with tarfile.open(tmp, "w:gz") as tar:
        tar.add(run, arcname=run.name, filter=lambda t: None if "/checkpoints" in t.name else t)
    tmp.replace(out / f"{run.name}.tar.gz")  # never a half-written tarball under its name


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", default=["ant"],
                   choices=("ant", "halfcheetah", "walker2d", "hopper"))
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    p.add_argument("--pi-pre", choices=("shipped", "train"), default="shipped",
                   help="pi_pre of every method: the shipped policies, or training runs made first")
    p.add_argument("--one-program", action="store_true",
                   help="run the methods other than sero as one job, one program "
                        "(--retrain.methods), each method with --num-seeds seeds")
    p.add_argument("--size", default="full", choices=SIZES)
    p.add_argument("--budget", type=float, default=540, help="seconds this call may use")
    p.add_argument("--min-seconds", type=float, default=120,
                   help="do not start or continue a job with less time than this left")
    p.add_argument("--root", type=pathlib.Path, default=pathlib.Path("runs/paper"))
    p.add_argument("--checkpoint-every", type=int, default=1000,
                   help="chunks between checkpoints (the run is also saved at the time limit)")
    a = p.parse_args(argv)
    t0 = time.time()
    a.root.mkdir(parents=True, exist_ok=True)
    out = pathlib.Path(os.environ["OUT"]) if os.environ.get("OUT") else None
    queue = jobs(a.tasks, a.methods, a.pi_pre, a.one_program)
    status, failed = {}, False
    for job in queue:
        run = a.root / job["name"]
        st = state(run)
        left = a.budget - (time.time() - t0)
        if st == "done":
            status[job["name"]] = "done"
            continue
        pre = job.get("pre")
        if pre is not None and state(a.root / pre) != "done":
            status[job["name"]] = f"waiting for {pre}"
            continue
        if left < a.min_seconds:
            status[job["name"]] = f"{st}: not continued ({max(left, 0):.0f}s left)"
            continue
        cmd = [sys.executable, "-m", "srlar_jax.train", *job["args"], "--size", a.size,
               "--time-limit", f"{max(left, 1):.0f}", "--checkpoint-every", str(a.checkpoint_every),
               "--keep-checkpoints", "1", *seeds_for(job, extra)]
        if pre is not None:
            cmd += ["--retrain.pretrained", str(a.root / pre / "pretrained")]
        cmd += ["--resume", str(run)] if st == "started" else ["--run-dir", str(run)]
        print(f"== {job['name']} ({'continued' if st == 'started' else 'started'}; "
              f"{left:.0f}s left): {' '.join(cmd[1:])}", flush=True)
        with open(a.root / f"{job['name']}.log", "a") as log:
            rc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT).returncode
        st = state(run)
        status[job["name"]] = st if rc == 0 else f"{st}: exit {rc} (see {job['name']}.log)"
        if run.exists():
            (run / "paper_runs.log").write_text((a.root / f"{job['name']}.log").read_text())
            if out is not None:
                out.mkdir(parents=True, exist_ok=True)
                pack(run, out)
        if rc != 0:  # a failing job stops the queue: later calls would repeat the failure
            failed = True
            break
    for job in queue:
        status.setdefault(job["name"], "not reached")
    (a.root / "status.json").write_text(json.dumps(status, indent=2))
    print("\n| job | state |\n|---|---|")
    for k, v in status.items():
        print(f"| {k} | {v} |")
    print(f"\n{time.time() - t0:.0f}s of a {a.budget:.0f}s budget", flush=True)
    if failed:
        return 1
    return 0 if all(v == "done" for v in status.values()) else 3


if __name__ == "__main__":
    raise SystemExit(main())
