"""What the commands print and how they end: one line on stderr for an error, no start-up noise
unless --verbose, refusals before anything loads (a missing path, a missing optional
dependency), exit statuses that background threads cannot turn into an abort; and result files
with the umask's mode."""

import importlib.util
import os
import pathlib
import stat
import subprocess
import sys

import numpy as np
import pytest

import srlar_jax
from srlar_jax import checkpoint

ROOT = pathlib.Path(__file__).resolve().parents[1]
PRETRAINED = ROOT / "srlar_jax" / "assets" / "pretrained"
WARP_MISSING = importlib.util.find_spec("warp") is None

pytestmark = pytest.mark.filterwarnings(r"ignore:os\.fork\(\) was called:RuntimeWarning")


def _run(*args, env=None, timeout=600):
    """`python -m <args>` from the repository root, its output as text."""
    return subprocess.run([sys.executable, "-m", *map(str, args)], capture_output=True,
                          text=True, cwd=ROOT, timeout=timeout,
                          env={**os.environ, "MUJOCO_GL": "egl", **(env or {})})


def _one_error_line(r, status, *names):
    """`r` ended with `status`, wrote nothing to stdout and one line to stderr naming `names`."""
    assert r.returncode == status, (r.returncode, r.stdout, r.stderr)
    assert r.stdout == "", r.stdout
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    for n in names:
        assert str(n) in lines[0], (n, lines[0])
    return lines[0]


def test_a_resume_of_no_run_is_refused_in_one_line_before_pi_pre_loads(tmp_path):
    # The recovery phase (the default) loaded the shipped pi_pre before it looked at --resume.
    missing = tmp_path / "nonexistent"
    _one_error_line(_run("srlar_jax.train", "--env", "hopper", "--size", "demo", "--resume",
                         missing), 2, missing, "no run there")
    _one_error_line(_run("srlar_jax.train", "--env", "hopper", "--size", "demo",
                         "--retrain.pretrained", missing), 2, missing, "no such directory")


def test_an_error_after_the_env_is_built_prints_one_line_and_verbose_shows_the_noise():
    # A pi_pre of another env: refused once the env is built and the checkpoint is looked at,
    # after mujoco.mjx's import (its warp prints) and Brax's model load (its warning).
    args = ("srlar_jax.train", "--env", "hopper", "--size", "demo", "--retrain.pretrained",
            PRETRAINED / "brax" / "walker2d", "--model", "brax")
    _one_error_line(_run(*args), 2, "walker2d", "not 'hopper'")
    r = _run(*args, "--verbose")
    assert r.returncode == 2, r.stderr
    assert "Brax System, piplines and environments are not actively being maintained" in r.stderr
    if WARP_MISSING:
        assert "Failed to import warp" in r.stdout


def test_evaluate_and_plot_errors_are_one_line(tmp_path):
    missing = tmp_path / "no-run"
    _one_error_line(_run("srlar_jax.evaluate", "--run", missing), 2, missing)
    r = _run("srlar_jax.evaluate", "--run", missing, "--verbose")
    assert r.returncode == 2 and r.stderr.splitlines()[-1].startswith("error: ")
    if WARP_MISSING:
        assert "Failed to import warp" in r.stdout
    _one_error_line(_run("srlar_jax.plot", missing), 2, missing)


def test_video_without_imageio_is_refused_before_any_work(tmp_path):
    # A directory first on the path whose `imageio` cannot be imported, as without the extra.
    hidden = tmp_path / "site"
    (hidden / "imageio").mkdir(parents=True)
    (hidden / "imageio" / "__init__.py").write_text(
        "raise ModuleNotFoundError(\"No module named 'imageio'\", name='imageio')\n")
    path = os.pathsep.join([str(hidden), str(ROOT), os.environ.get("PYTHONPATH", "")])
    video = tmp_path / "hopper.mp4"
    line = _one_error_line(
        _run("srlar_jax.evaluate", "--pretrained", "shipped", "--env", "hopper", "--video", video,
             env={"PYTHONPATH": path}), 2,
        "--video", "No module named 'imageio'", "pip install 'srlar_jax[video]'", ".[video]")
    assert "srlar_jax.evaluate:" not in line and not video.exists()


@pytest.mark.parametrize("module", ["imageio", "imageio_ffmpeg"])
def test_check_video_dependencies_names_the_install_command(monkeypatch, module):
    from srlar_jax import evaluate

    evaluate.check_video_dependencies()  # installed here
    monkeypatch.setitem(sys.modules, module, None)
    if module == "imageio":
        monkeypatch.delitem(sys.modules, "imageio.v2", raising=False)
    with pytest.raises(evaluate.EvaluateError, match=r"pip install 'srlar_jax\[video\]'"):
        evaluate.check_video_dependencies()


# The command ended while runner.BackgroundCompile's thread waited in jaxlib for an XLA compile:
# CPython ends such a daemon thread when it takes the GIL during the interpreter's shutdown,
# through a C++ frame that cannot unwind ("FATAL: exception not rethrown", status 134).
_ENDS_WHILE_COMPILING = """
import sys, threading, time
import srlar_jax
srlar_jax.quiet_dependencies()  # as the command does: one line on stderr, nothing on stdout
import jax, jax.numpy as jnp
from srlar_jax import checkpoint, cli, runner

jax.config.update("jax_enable_compilation_cache", False)
in_compile = threading.Event()

def chain(x):  # unrolled: tens of seconds of XLA compile on a CPU, a fraction to trace
    for i in range(300):
        x = jnp.sin(x @ x.T + i)
    return x

class Program:
    def lower(self, *args):
        lowered = jax.jit(chain).lower(*args)
        class Lowered:
            def compile(self, options=None):
                in_compile.set()
                return lowered.compile(options)
        return Lowered()

def ends(argv):
    runner.BackgroundCompile((Program(), (jax.ShapeDtypeStruct((64, 64), jnp.float32),)))
    in_compile.wait()
    time.sleep(1.0)  # inside the compile
    if sys.argv[1] == "refused":
        raise checkpoint.CheckpointError("cannot restore checkpoint RUN/chunk_00003: corrupt")
    return 0

cli._main = ends
raise SystemExit(cli.main())
"""


@pytest.mark.parametrize("how,status", [("refused", 2), ("finished", 0)])
def test_the_command_exits_with_its_status_while_a_compile_runs(how, status):
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    for _ in range(2):
        r = subprocess.run([sys.executable, "-c", _ENDS_WHILE_COMPILING, how], cwd=ROOT,
                           capture_output=True, text=True, timeout=300, env=env)
        assert r.returncode == status, r.stderr[-2000:]
        assert r.stdout == ""
        assert r.stderr.splitlines() == (
            ["error: cannot restore checkpoint RUN/chunk_00003: corrupt"] if status else []), \
            r.stderr[-2000:]


@pytest.fixture
def umask():
    """Sets the process's umask for the test and puts the old one back."""
    old = os.umask(0o022)
    yield os.umask
    os.umask(old)


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_written_files_get_the_umask_mode(tmp_path, umask):
    from srlar_jax import evaluate, plot

    for mask in (0o022, 0o027, 0o002):
        umask(mask)
        d = tmp_path / f"u{mask:03o}"
        d.mkdir()
        checkpoint.write_json(d / "summary.json", {"a": 1})
        # As a resume rewrites metrics.csv (the rows it keeps).
        checkpoint.write_text(d / "metrics.csv",
                              "chunk,seed,env_steps,eval/return\n1,0,10,1.0\n2,0,20,2.0\n")
        plot.plot_run(d, d / "curves.png", dpi=20)
        evaluate.write_video(d / "v.mp4", np.zeros((2, 16, 16, 3), np.uint8), fps=10)
        for name in ("summary.json", "metrics.csv", "curves.png", "v.mp4"):
            assert _mode(d / name) == 0o666 & ~mask, (name, oct(_mode(d / name)), oct(mask))
        assert sorted(p.name for p in d.iterdir()) == [
            "curves.png", "metrics.csv", "summary.json", "v.mp4"]  # no temporary file left


def test_temp_file_beside_is_new_and_hidden(tmp_path):
    fd, name = srlar_jax.temp_file_beside(tmp_path / "config.json")
    os.close(fd)
    fd2, name2 = srlar_jax.temp_file_beside(tmp_path / "config.json")
    os.close(fd2)
    assert name != name2
    for n in (name, name2):
        p = pathlib.Path(n)
        assert p.parent == tmp_path and p.name.startswith(".config.json.") and p.stat().st_size == 0


def test_library_import_keeps_the_dependencies_output():
    # Only the commands drop the noise; `import srlar_jax` in a program of one's own does not.
    code = ("import sys, warnings, srlar_jax\n"
            "assert not any(type(f).__name__ == '_QuietImport' for f in sys.meta_path)\n"
            "import mujoco.mjx\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    if WARP_MISSING:
        assert "Failed to import warp" in r.stdout


def test_entry_points_run_the_commands_quietly(tmp_path):
    from importlib.metadata import entry_points

    scripts = {e.name: e.value for e in entry_points(group="console_scripts")
               if e.name in srlar_jax.SCRIPTS}
    assert scripts == {"srlar-train": "srlar_jax.cli:main",
                       "srlar-evaluate": "srlar_jax.evaluate:main",
                       "srlar-plot": "srlar_jax.plot:main"}
    bin_dir = pathlib.Path(sys.executable).parent
    r = subprocess.run([str(bin_dir / "srlar-train"), "--help"], capture_output=True, text=True,
                       cwd=ROOT, timeout=300)
    assert r.returncode == 0 and r.stdout.startswith("usage: srlar-train "), r.stdout[:200]
    assert "Failed to import" not in r.stderr and not r.stdout.startswith("Failed")
    r = subprocess.run([str(bin_dir / "srlar-plot"), str(tmp_path / "none")], capture_output=True,
                       text=True, cwd=ROOT, timeout=300)
    _one_error_line(r, 2, "does not exist")


def test_the_compile_notice_quotes_the_longest_compile_of_a_run_like_it(tmp_path):
    from srlar_jax import config as config_lib, runner

    cfg = config_lib.preset("hopper", "demo", "train", protocol="fast")
    assert "a minute or two" in runner.compile_notice(str(tmp_path), cfg)  # nothing recorded yet
    runner.record_compile_time(str(tmp_path), cfg, 31.4)
    runner.record_compile_time(str(tmp_path), cfg, 7.6)  # a load from the cache: shorter
    runner.record_compile_time(str(tmp_path), cfg, 2.0)
    assert "up to about 31 s" in runner.compile_notice(str(tmp_path), cfg)
    other = config_lib.preset("ant", "demo", "recover", protocol="fast")
    assert "a minute or two" in runner.compile_notice(str(tmp_path), other)
    runner.record_compile_time("none", cfg, 99.0)  # the cache turned off: nothing written
    assert "up to about 31 s" in runner.compile_notice(str(tmp_path), cfg)


def test_the_closing_lines_say_where_a_time_limit_stopped_the_run():
    from srlar_jax import config as config_lib, runner

    cfg = config_lib.preset("ant", "full", "recover")
    done = runner.closing_lines(cfg, "runs/x", "full", True)
    stopped = runner.closing_lines(cfg, "runs/x", "full", True, stopped_at=554_544)
    assert done[1] == "1.00M env steps per seed"
    assert stopped[1] == ("554.5k of 1.00M env steps per seed (stopped by the time limit; "
                          "--resume runs/x continues it)")
    assert done[0] == stopped[0] and done[2] == stopped[2]


def test_the_first_chunk_waits_only_for_the_compile_left_after_its_training(monkeypatch):
    # The chunk's training runs on the device (here: a leaf that is ready 0.3 s after
    # dispatch) while the evaluation's program compiles (ready 0.5 s after it). ChunkStep.waited
    # is the 0.2 s the compile outlasts the training, so the rate the CLI derives from
    # chunk time - waited counts the training, and the evaluation is timed on its own.
    import time

    from srlar_jax import runner

    class Pending:
        def __init__(self, ready_at):
            self.ready_at = ready_at

        def block_until_ready(self):
            time.sleep(max(0.0, self.ready_at - time.time()))
            return self

    class Compiling:
        def __init__(self, ready_at):
            self.ready_at = ready_at

        def result(self, i):
            time.sleep(max(0.0, self.ready_at - time.time()))
            return (lambda sac, key: {"eval/return": Pending(time.time() + 0.1)}), 0.5

    class RS:
        sac = None

    t0 = time.time()
    step = runner.ChunkStep.__new__(runner.ChunkStep)
    step.chunk = lambda rs, flag: (rs, {"train/return": Pending(t0 + 0.3)}, None)
    step._compiling, step.split, step._train = Compiling(t0 + 0.5), True, False
    step._evaluate, step.evaluate_compile_seconds, step.waited = None, None, 0.0
    step.riding = False
    _, m = step(RS())
    assert set(m) == {"train/return", "eval/return"}
    assert 0.1 < step.waited < 0.42  # not the 0.5 s from dispatch
    assert 0.05 < step.evaluation_seconds < 0.4


def test_a_resumed_runs_rows_keep_the_columns_of_its_csv(tmp_path):
    import csv

    from srlar_jax import rundir

    path = tmp_path / "metrics.csv"
    path.write_text("chunk,seed,chunk_seconds,env_steps\n1,0,2.5,100\n")
    with open(path, "a", newline="") as f:
        w = rundir.row_writer(f, path, {"chunk": 2, "seed": 0, "chunk_seconds": 2.0,
                                      "evaluation_seconds": 0.5, "env_steps": 200})
        w.writerow({"chunk": 2, "seed": 0, "chunk_seconds": 2.0, "evaluation_seconds": 0.5,
                    "env_steps": 200})
    rows = list(csv.DictReader(path.open()))
    assert rows[1] == {"chunk": "2", "seed": "0", "chunk_seconds": "2.0", "env_steps": "200"}
    fresh = tmp_path / "new.csv"
    with open(fresh, "w", newline="") as f:
        rundir.row_writer(f, None, {"chunk": 1, "seed": 0}).writerow({"chunk": 1, "seed": 0})
    assert fresh.read_text().splitlines() == ["chunk,seed", "1,0"]


def test_help_rewraps_the_fields_docstrings():
    # The docstrings' own (indented) line breaks are not kept: each field's help reaches tyro
    # as one paragraph, which it wraps to the terminal.
    import tyro._docstrings as docstrings

    from srlar_jax import cli, config as config_lib

    cli._join_help_lines()
    cli._join_help_lines()  # idempotent
    for cls, name, start in ((config_lib.Config, "model", "The task's model"),
                             (config_lib.Config, "seed", "Base PRNG seed"),
                             (config_lib.RetrainConfig, "methods", "Several of srlar")):
        doc = docstrings.get_field_docstring(cls, name, ())
        assert doc.startswith(start) and "\n" not in doc, (name, doc)
