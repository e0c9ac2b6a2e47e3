"""Data-parallel training: a Mesh over a batch axis, the batch sharded, parameters replicated; multi-host hook."""

from __future__ import annotations

import logging
import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from imupose.training import step as step_lib

log = logging.getLogger(__name__)

BATCH_AXIS = "batch"

# Multi-host: set IMUPOSE_DISTRIBUTED=1 on every process (see benchmarks/README.md, "Multi-device"). The
# coordinator comes from IMUPOSE_COORDINATOR (host:port), IMUPOSE_NUM_PROCESSES and IMUPOSE_PROCESS_ID when
# given; otherwise jax.distributed.initialize() detects the cluster (SLURM, Open MPI, Cloud TPU, ...).
_ENV_ENABLE = "IMUPOSE_DISTRIBUTED"
# IMUPOSE_DATA_PARALLEL=0 keeps training on one device even when several are visible.
_ENV_DISABLE = "IMUPOSE_DATA_PARALLEL"


def maybe_initialize_distributed() -> bool:
    """Calls `jax.distributed.initialize` once when IMUPOSE_DISTRIBUTED=1; must run before any JAX computation.

    Returns:
      True when this process is part of a multi-process run.
    """
    if os.environ.get(_ENV_ENABLE, "0").lower() not in ("1", "true", "yes", "on"):
        return jax.process_count() > 1
    if not jax.distributed.is_initialized():
        kwargs = {}
        if "IMUPOSE_COORDINATOR" in os.environ:
            kwargs = {
                "coordinator_address": os.environ["IMUPOSE_COORDINATOR"],
                "num_processes": int(os.environ["IMUPOSE_NUM_PROCESSES"]),
                "process_id": int(os.environ["IMUPOSE_PROCESS_ID"]),
            }
        jax.distributed.initialize(**kwargs)
    log.info("process %d of %d, %d local / %d global devices", jax.process_index(), jax.process_count(),
             jax.local_device_count(), jax.device_count())
    return jax.process_count() > 1


def batch_mesh(devices=None) -> Mesh:
    """A 1-D Mesh named 'batch' over `devices` (default: every device of every process)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (BATCH_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def batch_sharded(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over the mesh, trailing axes whole; a valid prefix for any Batch leaf."""
    return NamedSharding(mesh, PartitionSpec(BATCH_AXIS))


def shard_batch(batch, mesh: Mesh):
    """Places a global batch, rows split over the mesh's devices.

    Single process: `device_put` of the whole batch. Multi-process: every process computes the same global
    batch (the samplers are pure functions of the seed and epoch), keeps only its own contiguous block of
    rows and assembles the global array with `jax.make_array_from_process_local_data`, so no process ever
    transfers rows it does not compute on.
    """
    sharding = batch_sharded(mesh)
    if jax.process_count() == 1:
        return jax.device_put(batch, sharding)
    n, pid = jax.process_count(), jax.process_index()

    def local(a):
        a = np.asarray(a)
        rows = a.shape[0] // n
        return jax.make_array_from_process_local_data(sharding, a[pid * rows : (pid + 1) * rows], a.shape)

    return jax.tree.map(local, batch)


def replicate(tree, mesh: Mesh):
    """Every leaf copied to every device of the mesh (parameters, optimizer state, keys)."""
    return jax.device_put(tree, replicated(mesh))


def sharded_train_step(mesh: Mesh, *, donate: bool = True):
    """`step.train_step` (unchanged, pure) jitted for `mesh`: state and key replicated, batch split by rows.

    XLA inserts the all-reduce of the gradients (the loss is a mean over the batch). With partitionable
    threefry (JAX's default) the dropout masks do not depend on the sharding, so one step gives the same
    result as on one device (tests/test_parallel.py).
    """
    rep, rows = replicated(mesh), batch_sharded(mesh)
    return jax.jit(step_lib.train_step, in_shardings=(rep, rows, rep), out_shardings=(rep, rep),
                   donate_argnums=0 if donate else ())


class DataParallelStep:
    """Drop-in for the jitted train step in `train.train_and_evaluate`: `step(state, batch, key)`.

    Places the batch (sharded) and the state and key (replicated) before calling the sharded step; after the
    first step the state already has the replicated sharding and its `device_put` is a no-op.
    """

    def __init__(self, mesh: Mesh):
        self.mesh = mesh
        self._step = sharded_train_step(mesh)

    def __call__(self, state, batch, key):
        state = replicate(state, self.mesh)
        key = replicate(key, self.mesh)
        return self._step(state, shard_batch(batch, self.mesh), key)


def use_data_parallel(batch_size: int) -> bool:
    """True when training should shard: more than one device in total, the batch divides evenly over them,
    and IMUPOSE_DATA_PARALLEL is not 0."""
    if os.environ.get(_ENV_DISABLE, "1").lower() in ("0", "false", "no", "off"):
        return False
    n = jax.device_count()
    return n > 1 and batch_size % n == 0


def train_step_for(batch_size: int):
    """The step `train_and_evaluate` uses: `DataParallelStep` over all devices when `use_data_parallel`,
    else None (the caller keeps its single-device jitted step)."""
    if not use_data_parallel(batch_size):
        if jax.device_count() > 1:
            log.warning("%d devices but batch size %d does not divide evenly: training on one device",
                        jax.device_count(), batch_size)
        return None
    log.info("data-parallel training over %d devices", jax.device_count())
    return DataParallelStep(batch_mesh())
