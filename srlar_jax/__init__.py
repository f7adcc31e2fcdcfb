"""SRL-AR on JAX, Brax and MuJoCo MJX: recovery envs, SAC, the compiled trainer, its commands.

Importing the package changes nothing, except in a process started as one of its commands
(`python -m srlar_jax.train`, `.evaluate`, `.plot`): there the dependencies' start-up noise
is dropped before the command's module imports them, unless the command has `--verbose`.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import io
import os
import secrets
import sys
import warnings
from typing import NoReturn

COMMANDS = ("srlar_jax.train", "srlar_jax.evaluate", "srlar_jax.plot")
# The same commands as pyproject.toml's [project.scripts].
SCRIPTS = ("srlar-train", "srlar-evaluate", "srlar-plot")

# mujoco.mjx.warp prints "Failed to import warp: ..." and "Failed to import mujoco_warp: ..."
# to stdout when it is imported (by mujoco.mjx) without NVIDIA's warp, which MJX's JAX
# backend does not use.
_NOISY_IMPORTS = ("mujoco.mjx.warp",)
# brax.io.mjcf.load_model warns on every model it loads (shown again whenever the warning
# filters change).
_NOISY_WARNINGS = (r"Brax System, piplines and environments are not actively being maintained",)


def command_argv() -> list[str] | None:
    """The arguments after `-m srlar_jax.<command>` if this process was started as one of the
    package's commands, else None."""
    argv = list(getattr(sys, "orig_argv", ()))
    for i, a in enumerate(argv[:-1]):
        if a == "-m":
            return argv[i + 2:] if argv[i + 1] in COMMANDS else None
    if sys.argv and os.path.basename(sys.argv[0]) in SCRIPTS:  # an entry point of pyproject.toml
        return list(sys.argv[1:])
    return None


class _QuietLoader(importlib.abc.Loader):
    """A module loader whose `exec_module` drops what the module prints to stdout."""

    def __init__(self, loader):
        self._loader = loader

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module):
        with contextlib.redirect_stdout(io.StringIO()):
            self._loader.exec_module(module)

    def __getattr__(self, name):
        return getattr(self._loader, name)


class _QuietImport(importlib.abc.MetaPathFinder):
    """Finds the modules of `names` as the other finders do, with a `_QuietLoader`."""

    def __init__(self, names):
        self.names = frozenset(names)

    def find_spec(self, name, path, target=None):
        if name not in self.names:
            return None
        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(name, path, target)
            if spec is not None:
                if spec.loader is not None:
                    spec.loader = _QuietLoader(spec.loader)
                return spec
        return None


def quiet_dependencies() -> None:
    """Drops the dependencies' start-up noise in this process: the prints of
    `mujoco.mjx.warp`'s import and Brax's maintenance warning."""
    for message in _NOISY_WARNINGS:
        warnings.filterwarnings("ignore", message=message, category=UserWarning)
    if not any(isinstance(f, _QuietImport) for f in sys.meta_path):
        sys.meta_path.insert(0, _QuietImport(_NOISY_IMPORTS))


def end_command(status: int) -> NoReturn:
    """Ends this process with `status` once stdout and stderr are flushed, skipping the
    interpreter's shutdown: a thread still in native code (a background XLA compile waiting in
    jaxlib, tensorstore's I/O callbacks) that takes the GIL during that shutdown is ended by
    CPython through a C++ frame that cannot unwind, and the process aborts with status 134."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(status)


_TEMP_FLAGS = (os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
               | getattr(os, "O_CLOEXEC", 0))


def temp_file_beside(path, suffix: str = ".tmp") -> tuple[int, str]:
    """(fd, name) of a new, empty file in `path`'s directory for a write that is renamed into
    place, with the mode the umask gives a new file (tempfile.mkstemp's is 0600)."""
    path = os.fspath(path)
    head, tail = os.path.split(path)
    for _ in range(100):
        name = os.path.join(head, f".{tail}.{secrets.token_hex(4)}{suffix}")
        try:
            return os.open(name, _TEMP_FLAGS, 0o666), name
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name beside {path}")


_argv = command_argv()
if _argv is not None and "--verbose" not in _argv:
    quiet_dependencies()
del _argv
