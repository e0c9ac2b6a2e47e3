"""Data-parallel training: a Mesh over a batch axis, the batch sharded, parameters replicated; multi-host hook."""

from __future__ import annotations

import itertools
import logging
import os

import jax
import numpy as np
import orbax.checkpoint as ocp
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from imupose.core.errors import InputError
from imupose.data import sharding as data_sharding
from imupose.training import step as step_lib

log = logging.getLogger(__name__)

BATCH_AXIS = data_sharding.BATCH_AXIS  # the one mesh axis: rows of the batch

# Multi-host: set IMUPOSE_DISTRIBUTED=1 on every process (docs/scale.md). The coordinator comes from
# IMUPOSE_COORDINATOR (host:port), IMUPOSE_NUM_PROCESSES and IMUPOSE_PROCESS_ID when given; otherwise
# jax.distributed.initialize() detects the cluster (SLURM, Open MPI, Cloud TPU, ...).
_ENV_ENABLE = "IMUPOSE_DISTRIBUTED"
# Seconds: how long a process waits for all others to join (IMUPOSE_INIT_TIMEOUT) and after how long without a
# heartbeat a process counts as dead, which ends the others too (IMUPOSE_HEARTBEAT_TIMEOUT); default JAX's.
_ENV_TIMEOUTS = {"IMUPOSE_INIT_TIMEOUT": "initialization_timeout",
                 "IMUPOSE_HEARTBEAT_TIMEOUT": "heartbeat_timeout_seconds"}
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
        for env, arg in _ENV_TIMEOUTS.items():
            if env in os.environ:
                kwargs[arg] = _positive_int(env)
        jax.distributed.initialize(**kwargs)
    log.info("process %d of %d, %d local / %d global devices", jax.process_index(), jax.process_count(),
             jax.local_device_count(), jax.device_count())
    return jax.process_count() > 1


_barriers = itertools.count()


def barrier(name: str) -> None:
    """Waits until every process of a multi-process run got here (the coordination service's barrier, not a
    device collective); nothing with one process.

    XLA's CPU (gloo) collectives give up when the peers' first collective starts more than 30 s apart, which
    a loaded machine reaches while processes build their data and compile; the loop therefore meets here
    before its first collective. The timeout is IMUPOSE_INIT_TIMEOUT (default 300 s).
    """
    if jax.process_count() == 1:
        return
    timeout_s = _positive_int("IMUPOSE_INIT_TIMEOUT") if "IMUPOSE_INIT_TIMEOUT" in os.environ else 300
    sync = ocp.multihost.get_barrier_sync_fn()
    sync(key=f"imupose-{name}-{next(_barriers)}", timeout_ms=1000 * timeout_s)


# Why a training loop stops, in priority order when processes differ (only a signal or the clock can make them).
_STOPS = (None, "interrupted", "max_steps", "max_minutes", "early_stopping", "max_epochs")


def agreed_stop(reason: str | None) -> str | None:
    """The reason to stop at this step that every process of a multi-process run takes: the first of `_STOPS`
    that any process has (a signal reaches each process at its own time, and each has its own clock), so that
    no process is left waiting in a collective for the others. One tiny all-gather per call, on every process;
    one process: `reason` itself (no communication)."""
    if jax.process_count() == 1:
        return reason
    codes = np.asarray(multihost_utils.process_allgather(np.int32(_STOPS.index(reason))))
    return _STOPS[int(codes[codes > 0].min())] if np.any(codes > 0) else None


def _positive_int(env: str) -> int:
    text = os.environ[env]
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value <= 0:
        raise InputError(f"{env}={text!r}: expected a positive number of seconds")
    return value


def batch_mesh(devices=None) -> Mesh:
    """A 1-D Mesh named 'batch' over `devices` (default: every device of every process, the mesh
    `pipeline.DataSource` builds its per-process rows for)."""
    if devices is None:
        return data_sharding.rows_mesh()
    return Mesh(np.asarray(list(devices)), (BATCH_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def batch_sharded(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over the mesh, trailing axes whole; a valid prefix for any Batch leaf."""
    return NamedSharding(mesh, PartitionSpec(BATCH_AXIS))


def shard_batch(batch, mesh: Mesh):
    """Places a global batch, rows split over the mesh's devices.

    Single process: `device_put` of the whole batch. Multi-process: a leaf that is already a global array
    (`pipeline.DataSource` builds each process's rows only and assembles them) keeps its place; a host array
    is taken as the whole global batch (every process computes the same one), of which each process keeps
    only its own contiguous block of rows (`jax.make_array_from_process_local_data`).
    """
    sharding = batch_sharded(mesh)
    if jax.process_count() == 1:
        return jax.device_put(batch, sharding)
    n, pid = jax.process_count(), jax.process_index()

    def local(a):
        if _is_global(a):
            return jax.device_put(a, sharding)
        a = np.asarray(a)
        rows = a.shape[0] // n
        return jax.make_array_from_process_local_data(sharding, a[pid * rows : (pid + 1) * rows], a.shape)

    return jax.tree.map(local, batch)


def _is_global(a) -> bool:
    return isinstance(a, jax.Array) and not a.is_fully_addressable


def replicate(tree, mesh: Mesh):
    """Every leaf copied to every device of the mesh (parameters, optimizer state, keys).

    Multi-process: every process holds the same values (the same seed, or the same restored checkpoint); each
    contributes its copy (`data_sharding.global_copy`); leaves that are already global arrays keep their place.
    """
    return data_sharding.global_copy(tree, replicated(mesh))


def host_local(tree):
    """This process's copy of replicated (global) arrays, on its first local device: for computations each
    process runs whole on its own, such as validation; single-process trees are returned unchanged."""
    return jax.tree.map(lambda a: a.addressable_data(0) if _is_global(a) else a, tree)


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
        self._compiled = None

    def __call__(self, state, batch, key):
        state = replicate(state, self.mesh)
        key = replicate(key, self.mesh)
        batch = shard_batch(batch, self.mesh)
        if jax.process_count() == 1:
            return self._step(state, batch, key)
        if self._compiled is None:  # multi-process: compile, then meet, so the first all-reduce starts together
            self._compiled = self._step.lower(state, batch, key).compile()
            barrier("first-step")
        return self._compiled(state, batch, key)


def use_data_parallel(batch_size: int) -> bool:
    """True when training should shard: more than one device in total, the batch divides evenly over them,
    and IMUPOSE_DATA_PARALLEL is not 0.

    Raises:
      InputError: several processes (which can only train together, sharded) and a batch that does not divide
        evenly over all their devices, or IMUPOSE_DATA_PARALLEL=0.
    """
    n = jax.device_count()
    off = os.environ.get(_ENV_DISABLE, "1").lower() in ("0", "false", "no", "off")
    if jax.process_count() > 1 and (off or batch_size % n):
        raise InputError(f"{jax.process_count()} processes with {n} devices in all: train.batch_size ({batch_size}) "
                         f"must be a multiple of {n}" + (f" and {_ENV_DISABLE} not 0" if off else ""))
    if off:
        return False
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
