"""Data parallelism on JAX's own sharding: one program over a device mesh, one or many hosts.

The mesh has two axes, ``("seeds", "data")`` of sizes ``(seed_devices, devices /
seed_devices)``. Every seed's env batch, evaluation envs, replay buffer rows and sampled
batches are split over ``"data"``; networks, optimiser states, normaliser, keys and counters
are replicated over it; the seeds axis of the vmapped run sits on ``"seeds"``. The trainer
is the same code as on one device: `jax.jit` with these shardings lets XLA's SPMD partitioner
split the work, and every mean over a batch (the losses, hence the gradients; the
normaliser's statistics; the metrics) becomes an all-reduce inside the compiled step, so the
replicated parameters get the same averaged update on every device. The replay buffer is laid
out as one ring per device (`replay.ReplayBuffer(num_shards=...)`), so inserts and samples stay
on their device; random numbers are drawn as on one device (JAX's partitionable threefry).

Multi-host: call `initialize` (the CLI does, from `--coordinator` / `--num-processes` /
`--process-id` or the cluster's environment) before anything touches a device; the mesh then
spans every process's devices and each process runs the same program.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from srlar_jax import checkpoint
from srlar_jax.checkpoint import to_host  # noqa: F401 (this module's name for it)
from srlar_jax.config import Config

AXES = ("seeds", "data")


class DeviceError(ValueError):
    """The run asks for more devices than there are."""


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None) -> bool:
    """`jax.distributed.initialize` for a multi-host run; returns whether it was called.

    With no arguments it is called only when a cluster launcher's environment says the job
    has several processes (SLURM's SLURM_NTASKS > 1, or JAX_COORDINATOR_ADDRESS set), and
    JAX reads the rest from that environment."""
    # Collectives between CPU processes (tests, CPU clusters); no effect on GPU/TPU clients.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if coordinator is None and num_processes is None and process_id is None:
        if int(os.environ.get("SLURM_NTASKS", "1")) <= 1 and not os.environ.get(
                "JAX_COORDINATOR_ADDRESS"):
            return False
        jax.distributed.initialize()
        return True
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                               process_id=process_id)
    return True


# How long a process waits at `barrier` for the others (their compiles run at their own pace:
# minutes on a loaded CPU host).
BARRIER_TIMEOUT_S = 1800


def barrier(name: str, timeout_s: float = BARRIER_TIMEOUT_S) -> None:
    """Wait until every process of a multi-host run reaches `barrier(name)`; a no-op in a
    one-process run.

    Call it between compiling a program and running it for the first time. The first run of
    a program with cross-process collectives sets up their communicators, and on CPU hosts
    Gloo gives that set-up a fixed 30 s: a process whose compile finished more than 30 s before
    another's would fail with "Gloo context initialization failed: DEADLINE_EXCEEDED". This
    barrier is the coordination service's (no collective, no compile), with its own limit."""
    if jax.process_count() == 1:
        return
    from jax._src import distributed  # the client `jax.distributed.initialize` made

    distributed.global_state.client.wait_at_barrier(f"srlar_jax:{name}", int(timeout_s * 1000))


def make_mesh(config: Config, devices=None) -> Mesh:
    """The ("seeds", "data") mesh of the first `config.devices` devices."""
    devices = list(jax.devices() if devices is None else devices)
    if config.devices > len(devices):
        raise DeviceError(
            f"devices={config.devices} but JAX sees {len(devices)} "
            f"({devices[0].platform}); lower --devices (on a CPU, XLA_FLAGS="
            f"--xla_force_host_platform_device_count=N makes N host devices)")
    grid = np.asarray(devices[: config.devices]).reshape(config.seed_devices, config.data_shards)
    return Mesh(grid, AXES)


def constrain(mesh: Mesh | None, tree: Any, axis: int = 0) -> Any:
    """Splits `axis` of every leaf of `tree` over "data" (inside a jitted, seeds-vmapped
    function); the identity without a mesh."""
    if mesh is None:
        return tree
    spec = P(*([None] * axis), "data")
    return jax.lax.with_sharding_constraint(tree, NamedSharding(mesh, spec))


# Fields of the trainer's RunState whose leaves carry an env or buffer-row axis (after the
# seeds axis): those are split over "data". Everything else is replicated over it.
_SPLIT = ("env_state", "episodes", "buffer/data")


def run_state_shardings(mesh: Mesh, run_state_shape: Any) -> Any:
    """A NamedSharding per leaf of a seeds-batched RunState (as `jax.eval_shape` gives it)."""
    def one(kp, leaf):
        path = checkpoint.key_path_str(kp)
        split = any(path == f or path.startswith(f + "/") for f in _SPLIT) and leaf.ndim >= 2
        return NamedSharding(mesh, P("seeds", "data") if split else P("seeds"))

    return jax.tree_util.tree_map_with_path(one, run_state_shape)


def seeds_sharding(mesh: Mesh) -> NamedSharding:
    """Per-seed values (keys, metrics): split over "seeds", replicated over "data"."""
    return NamedSharding(mesh, P("seeds"))


def global_array(x, sharding: NamedSharding) -> jax.Array:
    """The same host value on every process, as one array laid out by `sharding` (each
    process fills its own devices' parts)."""
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])
