"""Which rows of a global batch this process builds, and global arrays from per-process parts (multi-process).

With several processes (`jax.distributed`, `imupose.training.parallel`) the batch's rows are split over one
1-D mesh of every device of every process, in `jax.devices()` order: process p owns the contiguous block of
rows of its own devices. One process: everything is local and these helpers change nothing.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

BATCH_AXIS = "batch"


def rows_mesh() -> Mesh:
    """The 1-D mesh named 'batch' over every device of every process (the data-parallel training mesh)."""
    return Mesh(np.asarray(jax.devices()), (BATCH_AXIS,))


def rows_sharding(mesh: Mesh | None = None) -> NamedSharding:
    """Leading (batch) axis split over the mesh, trailing axes whole."""
    return NamedSharding(rows_mesh() if mesh is None else mesh, PartitionSpec(BATCH_AXIS))


def replicated(mesh: Mesh | None = None) -> NamedSharding:
    """Every device of the mesh holds the whole array."""
    return NamedSharding(rows_mesh() if mesh is None else mesh, PartitionSpec())


def process_rows(num_rows: int, sharding: NamedSharding | None = None) -> slice:
    """The rows of a global batch of `num_rows` rows that this process's devices hold under `sharding`
    (default `rows_sharding()`): one contiguous block, as `jax.make_array_from_process_local_data` expects."""
    sharding = rows_sharding() if sharding is None else sharding
    starts = sorted({idx[0].start or 0 for idx in sharding.addressable_devices_indices_map((num_rows,)).values()})
    per_device = num_rows // len(sharding.device_set)
    start, stop = starts[0], starts[-1] + per_device
    if stop - start != per_device * len(starts):
        raise ValueError(f"this process's devices do not hold one contiguous block of rows ({starts})")
    return slice(start, stop)


def global_rows(tree, num_rows: int, sharding: NamedSharding | None = None):
    """A global array of `num_rows` rows per leaf from this process's block of rows (`process_rows`), split
    as `sharding` (default `rows_sharding()`); one process: the leaves placed as they are."""
    sharding = rows_sharding() if sharding is None else sharding
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)
    return jax.tree.map(lambda a: jax.make_array_from_process_local_data(
        sharding, np.asarray(a), (num_rows, *np.shape(a)[1:])), tree)


def global_copy(tree, sharding):
    """Every leaf (the same value on every process: a seed's key, initial or restored parameters) as one global
    array placed by `sharding` (typically replicated); leaves that are global arrays already are moved
    (`jax.device_put`) and PRNG key arrays are carried as their key data."""
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def one(a):
        if isinstance(a, jax.Array) and not a.is_fully_addressable:
            return jax.device_put(a, sharding)
        if isinstance(a, jax.Array) and jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key):
            data = one(jax.random.key_data(a))
            return jax.random.wrap_key_data(data, impl=jax.random.key_impl(a))
        a = np.asarray(a)
        return jax.make_array_from_process_local_data(sharding, a, a.shape)

    return jax.tree.map(one, tree)
