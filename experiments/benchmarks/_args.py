"""Argument types the experiment scripts share."""

from __future__ import annotations

import argparse
import json


def json_object(text: str) -> dict:
    """An argparse type for one set of XLA options: `text` parsed as JSON, refused (a usage
    error naming the value, exit status 2) unless it is a JSON object."""
    try:
        o = json.loads(text)
    except json.JSONDecodeError as e:
        raise argparse.ArgumentTypeError(f"not JSON ({e}): {text!r}") from None
    if not isinstance(o, dict):
        raise argparse.ArgumentTypeError(
            f"a JSON object of XLA options is needed, e.g. '{{}}' or "
            f"'{{\"xla_gpu_autotune_level\": 0}}'; got {text!r}")
    return o
