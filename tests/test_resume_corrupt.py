"""`--resume` of a run whose last checkpoint is corrupt: refused with exit status 2 and one line
on stderr, every time (it once aborted with status 134 most times, or printed a dozen
"Event loop is closed" tracebacks after the error). And the run's own files get the umask's
mode."""

import os
import pathlib
import re
import shutil
import stat
import subprocess
import sys
import threading

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
# Three chunks of 200 env steps: the run is killed once its first checkpoint is written.
RUN = ["--env", "probe", "--phase", "train", "--size", "demo", "--model", "point",
       "--protocol", "fast", "--num-envs", "4", "--min-replay-size", "64",
       "--episode-length", "30", "--num-eval-envs", "2", "--batch-size", "32",
       "--total-env-steps", "600", "--num-evals", "3"]
TRIES = 3


def _train(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "srlar_jax.train", *map(str, args)],
                            cwd=ROOT, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
                            **kw)


@pytest.fixture(scope="module")
def killed_run(tmp_path_factory):
    """(run directory, umask) of a tiny run killed after its first chunk's checkpoint: no
    summary.json, so --resume continues it."""
    run = tmp_path_factory.mktemp("killed") / "run"
    umask = os.umask(0o027)
    try:
        proc = _train(*RUN, "--run-dir", run, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    finally:
        os.umask(umask)
    watchdog = threading.Timer(1500, proc.kill)
    watchdog.start()
    out = []
    for line in proc.stdout:  # "[chunk 1/3] ..." is printed once chunk 1's checkpoint is in
        out.append(line)
        if line.startswith("[chunk 1/3]"):
            break
    proc.kill()
    proc.wait()
    watchdog.cancel()
    assert (run / "checkpoints" / "chunk_00001").is_dir(), "".join(out)[-3000:]
    assert not (run / "summary.json").exists()
    return run, 0o027


def _last_checkpoint(run: pathlib.Path) -> pathlib.Path:
    return sorted((run / "checkpoints").glob("chunk_[0-9][0-9][0-9][0-9][0-9]"))[-1]


def _corrupt(ckpt: pathlib.Path, how: str) -> None:
    data = max((p for p in ckpt.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    size = data.stat().st_size
    if how == "truncate":
        data.write_bytes(data.read_bytes()[: size // 3])
    elif how == "zero-fill":
        data.write_bytes(bytes(size))
    elif how == "delete-data":
        data.unlink()
    elif how == "delete-metadata":
        (ckpt / "_METADATA").unlink()
    else:
        raise ValueError(how)


def _snapshot(run: pathlib.Path) -> dict:
    return {str(p.relative_to(run)): p.read_bytes() for p in sorted(run.rglob("*"))
            if p.is_file()}


@pytest.mark.parametrize("how", ["truncate", "zero-fill", "delete-data", "delete-metadata"])
def test_resume_from_a_corrupt_checkpoint_exits_2_with_one_line(killed_run, tmp_path, how):
    run = tmp_path / "run"
    shutil.copytree(killed_run[0], run)
    ckpt = _last_checkpoint(run)
    _corrupt(ckpt, how)
    before = _snapshot(run)
    # The tries run side by side: more contention, where the tracebacks and the abort came.
    procs = [_train(*RUN, "--resume", run, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
             for _ in range(TRIES)]
    for proc in procs:
        out, err = proc.communicate(timeout=900)
        assert proc.returncode == 2, (proc.returncode, err[-3000:])
        lines = err.splitlines()
        assert len(lines) == 1, err[-3000:]
        assert re.match(rf"error: cannot (read|restore) checkpoint {re.escape(str(ckpt))}: ",
                        lines[0]), lines[0]
        assert "resuming from" not in out
    assert _snapshot(run) == before  # a refused resume changes nothing


def test_the_run_files_get_the_umask_mode(killed_run):
    run, umask = killed_run
    for name in ("config.json", "metrics.csv"):
        mode = stat.S_IMODE((run / name).stat().st_mode)
        assert mode == 0o666 & ~umask, (name, oct(mode))
