import os
import shutil
import tempfile

# MuJoCo picks its OpenGL backend when first imported: headless EGL (mesa on a CPU) for the
# rendering tests, whichever test file imports mujoco first.
os.environ.setdefault("MUJOCO_GL", "egl")

# Compiling is most of this suite's time on a CPU: its configs are tiny, its programs (MJX
# physics inside SAC loops) are not. One persistent compilation cache for the whole session,
# set before jax is imported so that the tests' subprocesses (the CLI, whose --compile-cache
# defaults to $JAX_COMPILATION_CACHE_DIR, the experiment scripts, the notebooks' kernels)
# share it: a program that several tests or processes build anew is compiled once. (LLVM at
# -O0 was tried too and left out: it compiled an MJX rollout 20% faster but ran it 40x slower.)
_OWN_CACHE = None
if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    _OWN_CACHE = tempfile.mkdtemp(prefix="srlar-tests-xla-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _OWN_CACHE
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")


def pytest_sessionfinish(session, exitstatus):
    if _OWN_CACHE is not None:
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)
