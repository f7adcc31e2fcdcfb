"""How the commands end: with their exit status, which background threads cannot turn into an
abort."""

import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.filterwarnings(r"ignore:os\.fork\(\) was called:RuntimeWarning")


# The command ended while cli._BackgroundCompile's thread waited in jaxlib for an XLA compile:
# CPython ends such a daemon thread when it takes the GIL during the interpreter's shutdown,
# through a C++ frame that cannot unwind ("FATAL: exception not rethrown", status 134).
_ENDS_WHILE_COMPILING = """
import sys, threading, time
import jax, jax.numpy as jnp
from srlar_jax import checkpoint, cli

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
    cli._BackgroundCompile((Program(), (jax.ShapeDtypeStruct((64, 64), jnp.float32),)))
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
