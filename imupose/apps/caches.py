"""Where the `imupose` command keeps what it can reuse: generated demo models and banks, and compiled programs.

Every `imupose` process compiles the same XLA programs again (the model at each padded shape, the rate
conversions): seconds per command, paid by each file of a batch job. The console entry point therefore turns on
JAX's persistent compilation cache in `cache_dir() / "jax"` before JAX is imported, unless
`JAX_COMPILATION_CACHE_DIR` is set already (the user's own) or `IMUPOSE_JAX_CACHE=0`. Library users (notebooks,
scripts) set `JAX_COMPILATION_CACHE_DIR` themselves. Measured effect: benchmarks/README.md ("Compilation cache").
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import MutableMapping

OPT_OUT = "IMUPOSE_JAX_CACHE"
# Programs that compile faster than this are not worth a file (JAX's default is 1 s; most of ours take 0.2-2 s).
MIN_COMPILE_SECONDS = "0.2"


def cache_dir(environ: MutableMapping[str, str] = os.environ) -> pathlib.Path:
    """Where generated models, banks and compiled programs are cached (IMUPOSE_CACHE, else ~/.cache/imupose)."""
    return pathlib.Path(environ.get("IMUPOSE_CACHE", pathlib.Path.home() / ".cache" / "imupose"))


def use_compilation_cache(environ: MutableMapping[str, str] = os.environ) -> pathlib.Path | None:
    """Points JAX's persistent compilation cache at `cache_dir() / "jax"` through the environment JAX reads when
    it is imported; returns that folder, or None where the user's setting or `IMUPOSE_JAX_CACHE=0` wins."""
    if environ.get(OPT_OUT, "1") == "0" or environ.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    path = cache_dir(environ) / "jax"
    environ["JAX_COMPILATION_CACHE_DIR"] = str(path)
    environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", MIN_COMPILE_SECONDS)
    return path
