"""Iterating motion files in directories, single files and .tar/.tar.gz/.tar.xz/.zip archives.

Nothing is unpacked to disk: members are read into memory one at a time, in archive order (a
compressed tar is one stream, so sequential order is the only cheap one).
"""

from __future__ import annotations

import dataclasses
import os
import posixpath
import tarfile
import zipfile
from collections.abc import Iterator

from imupose.core import errors

MOTION_SUFFIXES = (".bvh", ".npz")
_TAR_SUFFIXES = (".tar", ".tar.gz", ".tgz", ".tar.xz", ".txz", ".tar.bz2")


@dataclasses.dataclass(frozen=True)
class Member:
    """One motion file: a readable name ("archive.tar.xz:data/x.bvh" or a path) and its bytes."""

    name: str
    data: bytes

    @property
    def kind(self) -> str:
        return "npz" if self.name.lower().endswith(".npz") else "bvh"


@dataclasses.dataclass(frozen=True)
class Skipped:
    """A member that could not even be read (bad name, unreadable archive)."""

    name: str
    reason: str


def is_archive(path: str) -> bool:
    low = path.lower()
    return low.endswith(_TAR_SUFFIXES) or low.endswith(".zip")


def is_motion(name: str) -> bool:
    """A .bvh or .npz file, except AMASS's per-subject `shape.npz` (betas only, no motion)."""
    low = name.lower()
    return low.endswith(MOTION_SUFFIXES) and posixpath.basename(low.replace("\\", "/")) != "shape.npz"


def safe_member_name(name: str) -> str | None:
    """The normalised member name, or None if it is absolute or climbs out with '..'."""
    n = name.replace("\\", "/")
    if n.startswith("/") or (len(n) > 1 and n[1] == ":"):
        return None
    parts = [p for p in n.split("/") if p not in ("", ".")]
    if any(p == ".." for p in parts):
        return None
    return posixpath.join(*parts) if parts else None


def _iter_tar(path: str) -> Iterator[Member | Skipped]:
    try:
        # "r|*": streaming mode, one pass over the (possibly compressed) stream, no seeking.
        with tarfile.open(path, mode="r|*") as tf:
            for ti in tf:
                if not ti.isfile() or not is_motion(ti.name):
                    continue
                safe = safe_member_name(ti.name)
                if safe is None:
                    yield Skipped(f"{path}:{ti.name}", "unsafe member name (absolute or '..')")
                    continue
                f = tf.extractfile(ti)
                yield Member(f"{path}:{safe}", f.read() if f is not None else b"")
    except (tarfile.TarError, OSError, EOFError) as e:
        yield Skipped(path, f"cannot read archive ({type(e).__name__}: {e})")
    except Exception as e:  # lzma.LZMAError, zlib.error: truncated/corrupt compressed streams
        yield Skipped(path, f"cannot read archive ({type(e).__name__}: {e})")


def _iter_zip(path: str) -> Iterator[Member | Skipped]:
    try:
        with zipfile.ZipFile(path) as zf:
            for zi in zf.infolist():
                if zi.is_dir() or not is_motion(zi.filename):
                    continue
                safe = safe_member_name(zi.filename)
                if safe is None:
                    yield Skipped(f"{path}:{zi.filename}", "unsafe member name (absolute or '..')")
                    continue
                try:
                    yield Member(f"{path}:{safe}", zf.read(zi))
                except Exception as e:
                    yield Skipped(f"{path}:{safe}", f"cannot read member ({e})")
    except (zipfile.BadZipFile, OSError) as e:
        yield Skipped(path, f"cannot read archive ({type(e).__name__}: {e})")


def _read_file(path: str) -> Member | Skipped:
    try:
        with open(path, "rb") as f:
            return Member(path, f.read())
    except OSError as e:
        return Skipped(path, f"cannot read ({e.strerror or e})")


def list_sources(sources) -> list[str]:
    """Expands directories into the sorted motion files and archives below them.

    Raises:
      InputError: a source does not exist.
    """
    out = []
    for src in sources:
        src = os.fspath(src)
        if os.path.isdir(src):
            found = []
            for root, dirs, files in os.walk(src):
                dirs.sort()
                for f in sorted(files):
                    p = os.path.join(root, f)
                    if is_motion(f) or is_archive(f):
                        found.append(p)
            out += found
        elif os.path.isfile(src):
            out.append(src)
        else:
            raise errors.InputError(f"{src}: no such file or directory")
    return out


def iter_members(sources) -> Iterator[Member | Skipped]:
    """Yields every motion file (BVH/npz) in `sources` (paths, directories, archives)."""
    for path in list_sources(sources):
        if is_archive(path):
            yield from (_iter_zip(path) if path.lower().endswith(".zip") else _iter_tar(path))
        elif is_motion(path):
            yield _read_file(path)
        else:
            yield Skipped(path, "not a .bvh, .npz or archive file")
