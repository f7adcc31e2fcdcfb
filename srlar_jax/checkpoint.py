"""Checkpoints (orbax) and small atomic file writes.

- `save_pytree(path, tree)`: orbax writes into a temporary directory and renames it into
  place, so a checkpoint is either complete or absent.
- `restore_pytree(path, target)`: refuses a checkpoint whose tree or array shapes do not fit
  `target`, naming each differing leaf with both shapes.
- `write_json(path, obj)`: temp file + `os.replace`, never a half-written file.

A read that fails (a corrupt or truncated checkpoint) raises `CheckpointError` once every read
it started has finished, so nothing of it runs on after the error.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import pathlib
import warnings
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from srlar_jax import methods, temp_file_beside

try:
    from orbax.checkpoint._src import asyncio_utils as _orbax_asyncio
except ImportError:  # another orbax layout: its own loop handling, undrained
    _orbax_asyncio = None


class CheckpointError(ValueError):
    """A checkpoint that is missing, unreadable or does not fit the config."""


def write_text(path, text: str) -> None:
    """Writes `text` to `path` whole or not at all (a temporary file, synced, then renamed).
    In a multi-host job only process 0 writes."""
    if jax.process_index() != 0:
        return
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = temp_file_beside(path)
    try:
        with os.fdopen(fd, "w", newline="") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise


def write_json(path, obj) -> None:
    """Writes `obj` as indented JSON to `path`, whole or not at all (`write_text`)."""
    write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


def _run_until_drained(coro):
    """orbax's `_run_sync_via_new_loop` (the coroutine in a fresh event loop), except that when
    the coroutine fails, the loop first runs the tasks it left behind to their end. orbax reads
    the arrays of a checkpoint as tasks under one `asyncio.gather`, which raises at the first
    failed read while the others are still in tensorstore; closing the loop under them makes
    each one's completion print "RuntimeError: Event loop is closed" from tensorstore's
    threads."""
    loop = asyncio.new_event_loop()
    try:
        asyncio.set_event_loop(loop)
        try:
            return loop.run_until_complete(coro)
        except BaseException:
            left = asyncio.all_tasks(loop)
            if left:
                loop.run_until_complete(asyncio.gather(*left, return_exceptions=True))
            raise
    finally:
        asyncio.set_event_loop(None)
        loop.close()


@contextlib.contextmanager
def _drained_orbax():
    """Within it, orbax runs its coroutines with `_run_until_drained`."""
    original = getattr(_orbax_asyncio, "_run_sync_via_new_loop", None)
    if original is None or original is _run_until_drained:
        yield
        return
    _orbax_asyncio._run_sync_via_new_loop = _run_until_drained
    try:
        yield
    finally:
        _orbax_asyncio._run_sync_via_new_loop = original


# orbax cannot store an array with no elements (MJX keeps some, e.g. `act` of a model without
# activation states): such a leaf is stored as this one-element stand-in and restored as zeros
# of the target's shape.
_EMPTY_STAND_IN = (1,)


def _is_empty(x) -> bool:
    return int(np.prod(np.shape(x))) == 0


def to_host(tree: Any) -> Any:
    """NumPy copies of a tree of (possibly multi-host) arrays, on every process."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return multihost_utils.process_allgather(x, tiled=True)
        return np.asarray(x)  # already whole on this process

    return jax.tree.map(one, tree)


def save_pytree(path, tree: Any) -> None:
    """Writes `tree` to `path` (which must not exist). In a multi-host job every process
    calls it (multi-host arrays are gathered) and process 0 writes."""
    path = pathlib.Path(path).absolute()
    host = to_host(tree)
    if jax.process_index() != 0:
        return
    if path.exists():
        raise CheckpointError(f"checkpoint {path} already exists; refusing to overwrite it")
    tree = jax.tree.map(lambda x: np.zeros(_EMPTY_STAND_IN, np.asarray(x).dtype)
                        if _is_empty(x) else x, host)
    only_here = ocp.options.MultiprocessingOptions(primary_host=0, active_processes={0})
    with _drained_orbax(), ocp.StandardCheckpointer(**({"multiprocessing_options": only_here}
                                     if jax.process_count() > 1 else {})) as ckptr:
        ckptr.save(path, tree)
        ckptr.wait_until_finished()


def key_path_str(kp) -> str:
    """A key path as "a/0/b", the same for a dataclass field, a dict key and a list index
    (orbax's metadata tree stores dataclasses and tuples as dicts and lists)."""
    parts = []
    for k in kp:
        for attr in ("name", "key", "idx"):
            if hasattr(k, attr):
                parts.append(str(getattr(k, attr)))
                break
        else:
            parts.append(str(k))
    return "/".join(parts)


class _DropRecords(logging.Filter):
    """Drops the log records whose message starts with `prefix`."""

    def __init__(self, prefix: str):
        super().__init__()
        self.prefix = prefix

    def filter(self, record):
        return not str(record.msg).startswith(self.prefix)


def _saved_shapes(ckptr, path) -> dict[str, tuple]:
    # orbax logs a warning of its own where it finds no array metadata; the error below says it.
    drop = _DropRecords("Failed to get item metadata")
    absl_logger = logging.getLogger("absl")
    absl_logger.addFilter(drop)
    try:
        meta = ckptr.metadata(path)
    except Exception as e:  # orbax raises several types for unreadable dirs
        raise CheckpointError(f"cannot read checkpoint {path}: {e}") from e
    finally:
        absl_logger.removeFilter(drop)
    if getattr(meta, "item_metadata", False) is None:
        raise CheckpointError(f"cannot read checkpoint {path}: it has no metadata of its "
                              "arrays (orbax's _METADATA file is missing or unreadable)")
    meta_tree = getattr(meta, "item_metadata", meta)
    meta_tree = getattr(meta_tree, "tree", meta_tree)
    return {key_path_str(kp): tuple(m.shape) for kp, m in
            jax.tree_util.tree_flatten_with_path(meta_tree)[0]}


def saved_shapes(path) -> dict[str, tuple]:
    """{"a/b": shape} of every array in the checkpoint at `path`."""
    path = pathlib.Path(path).absolute()
    if not path.exists():
        raise CheckpointError(f"no checkpoint at {path}")
    with _drained_orbax(), ocp.StandardCheckpointer() as ckptr:
        return _saved_shapes(ckptr, path)


def restore_pytree(path, target: Any) -> Any:
    """Restores `path` into the structure and shapes of `target` (arrays or ShapeDtypeStructs)."""
    path = pathlib.Path(path).absolute()
    if not path.exists():
        raise CheckpointError(f"no checkpoint at {path}")
    with _drained_orbax(), ocp.StandardCheckpointer() as ckptr:
        saved = _saved_shapes(ckptr, path)
        wanted = {key_path_str(kp): _EMPTY_STAND_IN if _is_empty(x) else tuple(np.shape(x))
                  for kp, x in jax.tree_util.tree_flatten_with_path(target)[0]}
        problems = []
        for k in sorted(set(saved) | set(wanted)):
            if k not in saved:
                problems.append(f"{k}: missing from checkpoint (config expects {wanted[k]})")
            elif k not in wanted:
                problems.append(f"{k}: in checkpoint {saved[k]} but not in the config")
            elif saved[k] != wanted[k]:
                problems.append(f"{k}: checkpoint has shape {saved[k]}, config expects {wanted[k]}")
        if problems:
            shown = "; ".join(problems[:6]) + (f"; and {len(problems) - 6} more" if len(problems) > 6 else "")
            raise CheckpointError(f"checkpoint {path} does not fit the config: {shown}")
        dtype = lambda x: x.dtype if isinstance(x, jax.ShapeDtypeStruct) else np.asarray(x).dtype
        abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(
            _EMPTY_STAND_IN if _is_empty(x) else np.shape(x), dtype(x)), target)
        try:
            restored = ckptr.restore(path, abstract)
        except Exception as e:
            raise CheckpointError(f"cannot restore checkpoint {path}: {e}") from e
        return jax.tree.map(lambda t, r: np.zeros(np.shape(t), dtype(t)) if _is_empty(t) else r,
                            target, restored)


PRETRAINED = pathlib.Path(__file__).parent / "assets" / "pretrained"


PRETRAINED_FIELDS = ("policy_params", "q_params", "target_q_params", "log_alpha", "normalizer")


def pretrained_networks(sac_state) -> dict:
    """The part of a `SACState` a pretrained checkpoint holds: networks and normaliser, no
    optimiser state."""
    return {k: getattr(sac_state, k) for k in PRETRAINED_FIELDS}


def pretrained_target(obs_size: int, action_size: int, sac_config) -> dict:
    """The abstract tree of a pretrained checkpoint for networks of `sac_config`."""
    from srlar_jax.sac import make_sac

    return pretrained_networks(jax.eval_shape(make_sac(obs_size, action_size, sac_config).init,
                                              jax.random.PRNGKey(0)))


def load_pretrained_dir(path, env_name: str, obs_size: int, action_size: int,
                        sac_config) -> tuple[dict, dict]:
    """(networks, metadata) of a pretrained directory (params/ + pretrained.json), as a run
    writes into run_dir/pretrained. Refuses another env's policy and networks whose shapes do
    not fit `sac_config` (e.g. other hidden widths)."""
    path = pathlib.Path(path)
    if not (path / "pretrained.json").exists():
        raise CheckpointError(f"{path} is not a pretrained directory: no pretrained.json "
                              "(a run writes one into run_dir/pretrained)")
    meta = json.loads((path / "pretrained.json").read_text())
    if meta.get("env") != env_name:
        raise CheckpointError(f"{path} holds a policy of env {meta.get('env')!r}, not {env_name!r}")
    try:
        tree = restore_pytree(path / "params", pretrained_target(obs_size, action_size, sac_config))
    except CheckpointError as e:
        saved = meta.get("sac") or {}
        widths = {k: tuple(saved[k]) for k in ("policy_hidden", "critic_hidden") if k in saved}
        if widths and widths != {k: tuple(getattr(sac_config, k)) for k in widths}:
            flags = " ".join(f"--sac.{k.replace('_', '-')} {' '.join(map(str, v))}"
                             for k, v in widths.items())
            raise CheckpointError(f"{e}. Its networks have other widths: pass {flags}") from None
        raise
    return tree, meta


def load_pretrained(env_name: str, obs_size: int, action_size: int, sac_config,
                    model: str = "sero", method: str = "srlar", root=PRETRAINED
                    ) -> tuple[dict, dict]:
    """(networks, metadata) of the training-phase policy shipped for `env_name` on `model`."""
    path = shipped_dir(env_name, method, model, root)
    if not (path / "pretrained.json").exists():
        raise CheckpointError(f"no pretrained policy shipped for {env_name!r} on model "
                              f"{model!r} (method {method}) under {root}; shipped: "
                              f"{', '.join(shipped(root)) or 'none'}")
    return load_pretrained_dir(path, env_name, obs_size, action_size, sac_config)


def shipped(root=PRETRAINED) -> list[str]:
    """The shipped policies as "<model>/<dir>" names."""
    root = pathlib.Path(root)
    return sorted(f"{m.name}/{d.name}" for m in root.iterdir() if m.is_dir()
                  for d in m.iterdir() if (d / "pretrained.json").exists()) if root.exists() else []


def shipped_dir(env_name: str, method: str = "srlar", model: str = "sero",
                root=PRETRAINED) -> pathlib.Path:
    """Where the policy shipped for `env_name` on `model` lives: `<model>/<env>` for SAC's
    training phase (every method but SeRO), `<model>/<env>-sero` for SeRO's dropout actor."""
    return pathlib.Path(root) / model / (f"{env_name}-sero" if methods.is_sero(method) else env_name)


def shipped_recovered_dir(env_name: str, model: str = "sero", root=PRETRAINED) -> pathlib.Path:
    """Where a policy retrained from the OOD spawn is shipped for `env_name` on `model`
    (`<model>/<env>-recovered`): what a full retraining run reaches, for the CPU demonstration."""
    return pathlib.Path(root) / model / f"{env_name}-recovered"


def pretrained_model(meta: dict) -> str:
    """The env model a pretrained.json's policy was trained on (policies from before the model
    switch were trained on the brax model)."""
    return meta.get("model", "brax")


# How a pretrained.json's sero_variance_max was recorded (its "sero_variance_from"). Maps
# without the field predate 35d48e9 (2026-12-14), when the random-action prefill still entered
# m_j and its unsettled observation normaliser set every entry (srlar_jax.sero).
SERO_VARIANCE_FROM = "training_iterations"


class StaleVarianceMapWarning(Warning):
    """A SeRO variance map recorded under the old rule (the prefill included)."""


def sero_variance_max(meta: dict, path, sac_config) -> list[float]:
    """SeRO's frozen m_j from a pretrained.json, checked against the actor's last hidden width.
    Warns (`StaleVarianceMapWarning`) for a map recorded under the old rule."""
    vm = meta.get("sero_variance_max")
    width = sac_config.policy_hidden[-1]
    if vm is None:
        raise CheckpointError(
            f"{path} holds no SeRO variance map (sero_variance_max in pretrained.json): it was "
            "not trained with SeRO's dropout actor; train one with `--phase train "
            "--retrain.method sero`")
    if len(vm) != width:
        raise CheckpointError(f"{path}: sero_variance_max has {len(vm)} entries, the actor's "
                              f"last hidden layer {width}")
    if meta.get("sero_variance_from") != SERO_VARIANCE_FROM:
        warnings.warn(
            f"{path}: its SeRO variance map was recorded with the random-action prefill "
            "included, whose unsettled normaliser inflates it (u(s) stays near 0.05 out of "
            "distribution); train the dropout actor again with `--phase train "
            "--retrain.method sero` for a map recorded from the training iterations",
            StaleVarianceMapWarning, stacklevel=2)
    return vm


ANCHORS = "anchors"  # the anchor set's directory inside a pretrained directory


def save_anchor_set(pretrained_dir, anchor_set) -> None:
    """The anchor set of pi_pre (obs, action, return_to_go), beside its networks."""
    save_pytree(pathlib.Path(pretrained_dir) / ANCHORS,
                {"obs": anchor_set.obs, "action": anchor_set.action,
                 "return_to_go": anchor_set.return_to_go})


def load_anchor_set(pretrained_dir, obs_size: int, action_size: int):
    """The anchor set saved in `pretrained_dir`, or None if it holds none. Refuses one whose
    observations or actions do not fit the env."""
    from srlar_jax.retrain import AnchorSet

    path = pathlib.Path(pretrained_dir) / ANCHORS
    if not path.exists():
        return None
    n = saved_shapes(path).get("obs", (0,))[0]
    target = {"obs": jax.ShapeDtypeStruct((n, obs_size), np.float32),
              "action": jax.ShapeDtypeStruct((n, action_size), np.float32),
              "return_to_go": jax.ShapeDtypeStruct((n,), np.float32)}
    t = restore_pytree(path, target)
    return AnchorSet(t["obs"], t["action"], t["return_to_go"])
