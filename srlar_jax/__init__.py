"""SRL-AR on JAX, Brax and MuJoCo MJX: recovery envs, SAC, the compiled trainer, its commands."""

from __future__ import annotations

import os
import sys
from typing import NoReturn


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
