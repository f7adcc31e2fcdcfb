"""The README's library snippet runs as written."""
import pathlib
import re

import jax
import numpy as np

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def _library_snippet() -> str:
    text = README.read_text()
    section = text[text.index("## The library"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_library_snippet_runs_as_written():
    ns = {}
    exec(compile(_library_snippet(), str(README), "exec"), ns)
    assert np.all(np.asarray(ns["s"].metrics["ood"]) == 1)  # the recovery spawn is flipped
    assert int(ns["buf_state"].size) == 8
    assert all(np.isfinite(float(v)) for v in jax.tree.leaves(ns["metrics"]))
    assert int(ns["state"].num_updates) == 1
    assert np.asarray(ns["curves"]["eval/return"]).shape == (ns["cfg"].num_chunks,)
    assert np.all(np.isfinite(np.asarray(ns["curves"]["eval/return"])))
