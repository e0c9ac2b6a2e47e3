"""Transparent huge pages for the large host allocations of XLA's CPU runtime (Linux, glibc >= 2.35).

Every jitted call on the CPU backend allocates its temporary buffers afresh (hundreds of MB for a paper-size
train step); with 4 KiB pages the kernel faults in and zeroes every page on every call. Where the system's
THP mode is `madvise` (the common default), glibc only asks for 2 MiB pages when started with
`GLIBC_TUNABLES=glibc.malloc.hugetlb=1`. That setting is read once, when the process starts, so the `imupose`
command re-executes itself with it (once, before JAX is imported); `IMUPOSE_HUGEPAGES=0` turns this off.
Library users (notebooks, scripts) set it themselves: `GLIBC_TUNABLES=glibc.malloc.hugetlb=1 python ...`.
Measured effect: benchmarks/README.md ("Huge pages").
"""

from __future__ import annotations

import os
import pathlib
import platform
import sys
from collections.abc import Mapping

TUNABLE = "glibc.malloc.hugetlb=1"
OPT_OUT = "IMUPOSE_HUGEPAGES"
THP_ENABLED = pathlib.Path("/sys/kernel/mm/transparent_hugepage/enabled")


def thp_mode(path: pathlib.Path = THP_ENABLED) -> str:
    """The kernel's THP mode ("always", "madvise", "never"), or "" where it cannot be read."""
    try:
        text = path.read_text()
    except OSError:
        return ""
    start, end = text.find("["), text.find("]")
    return text[start + 1 : end] if 0 <= start < end else ""


def _glibc_at_least(libc: tuple[str, str], major: int, minor: int) -> bool:
    name, version = libc
    try:
        have = tuple(int(v) for v in version.split(".")[:2])
    except ValueError:
        return False
    return name == "glibc" and have >= (major, minor)


def reexec_env(environ: Mapping[str, str], thp: str, libc: tuple[str, str]) -> dict[str, str] | None:
    """The environment to re-execute with, or None to run as is.

    Args:
      environ: the current environment.
      thp: `thp_mode()`; only "madvise" needs the tunable ("always" gives huge pages anyway, "never" none).
      libc: `platform.libc_ver()`; the `glibc.malloc.hugetlb` tunable exists from glibc 2.35.
    """
    if environ.get(OPT_OUT, "1") == "0" or thp != "madvise" or not _glibc_at_least(libc, 2, 35):
        return None
    tunables = environ.get("GLIBC_TUNABLES", "")
    if "glibc.malloc.hugetlb" in tunables:
        return None  # set already (by the user, or by our own re-exec)
    env = dict(environ)
    env["GLIBC_TUNABLES"] = f"{tunables}:{TUNABLE}" if tunables else TUNABLE
    return env


def maybe_reexec() -> None:
    """Re-executes this process's command line with huge pages enabled where `reexec_env` says so.

    Call it first thing in a console entry point (never from library code); on any failure it returns and
    the program runs unchanged.
    """
    if not sys.platform.startswith("linux"):
        return
    env = reexec_env(os.environ, thp_mode(), platform.libc_ver())
    argv = getattr(sys, "orig_argv", None)
    if env is None or not argv:
        return
    try:
        sys.stdout.flush()
        sys.stderr.flush()
        os.execve(sys.executable, [sys.executable, *argv[1:]], env)
    except OSError:
        return
