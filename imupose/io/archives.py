"""Iterating motion files in directories, single files and .tar/.tar.gz/.tar.xz/.zip archives.

Nothing is unpacked to disk: members are read into memory one at a time, in archive order (a
compressed tar is one stream, so sequential order is the only cheap one).

Every member's declared size is checked before it is read: at most IMUPOSE_ARCHIVE_MEMBER_MAX bytes per member
(and per plain file), IMUPOSE_ARCHIVE_TOTAL_MAX per archive, and parsing a member (about 5x its size) must fit
the memory budget (`imupose.core.limits`). Members that are not regular files (symlinks, hard links, devices,
FIFOs) are skipped and listed, like members with unsafe names.
"""

from __future__ import annotations

import dataclasses
import os
import posixpath
import tarfile
import zipfile
from collections.abc import Iterator

from imupose.core import errors, fileio, limits
from imupose.io import asf_amc

PARSE_FACTOR = 5  # peak memory of parsing a member, in multiples of its size (text, tokens, arrays)

MOTION_SUFFIXES = (".bvh", ".npz", ".amc")
SKELETON_SUFFIX = ".asf"  # an AMC's skeleton (see `imupose.io.asf_amc.asf_candidates`)
_TAR_SUFFIXES = (".tar", ".tar.gz", ".tgz", ".tar.xz", ".txz", ".tar.bz2")


@dataclasses.dataclass(frozen=True)
class Member:
    """One motion file: a readable name ("archive.tar.xz:data/x.bvh" or a path) and its bytes; an AMC carries its
    ASF skeleton as `companion` (name, bytes)."""

    name: str
    data: bytes
    companion: tuple[str, bytes] | None = None

    @property
    def kind(self) -> str:
        low = self.name.lower()
        return "npz" if low.endswith(".npz") else "amc" if low.endswith(".amc") else "bvh"


@dataclasses.dataclass(frozen=True)
class Skipped:
    """A member that could not even be read (bad name, unreadable archive)."""

    name: str
    reason: str


def is_archive(path: str) -> bool:
    low = path.lower()
    return low.endswith(_TAR_SUFFIXES) or low.endswith(".zip")


def is_motion(name: str) -> bool:
    """A .bvh, .amc or .npz file, except AMASS's per-subject `shape.npz` (betas only, no motion)."""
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


def _size_problem(size: int, total: int) -> str | None:
    """Why a member of `size` bytes (after `total` bytes of this archive) must not be read, or None."""
    cap, total_cap, budget = (limits.limit("IMUPOSE_ARCHIVE_MEMBER_MAX"), limits.limit("IMUPOSE_ARCHIVE_TOTAL_MAX"),
                              limits.memory_budget())
    if size > cap:
        return f"{size} bytes uncompressed, over IMUPOSE_ARCHIVE_MEMBER_MAX={cap:.0f}"
    if total + size > total_cap:
        return f"the archive's members pass IMUPOSE_ARCHIVE_TOTAL_MAX={total_cap:.0f} bytes uncompressed"
    if PARSE_FACTOR * size > budget:
        return f"parsing {size} bytes would pass the memory budget (IMUPOSE_MEMORY_BUDGET={budget})"
    return None


TAR_HEADER_MAX = 1 << 20  # bytes of one PAX extended header or GNU long name / long link (real ones: under 1 KiB)


class _CappedTarInfo(tarfile.TarInfo):
    """`tarfile.TarInfo` whose PAX and GNU long-name headers are read only up to TAR_HEADER_MAX bytes.

    tarfile reads such a header's whole declared size into memory (a 7 MB tar.gz can declare 1.5 GB). An oversized
    one is skipped unread (the stream is advanced past it), and the member it belongs to is marked
    `imupose_skipped` so that `_iter_tar` lists it as skipped instead of reading it under a wrong name."""

    imupose_skipped: str | None = None

    def _skip_oversized(self, tarfile_, kind: str):
        fileobj = tarfile_.fileobj
        fileobj.seek(fileobj.tell() + self._block(self.size))  # forward seek of a stream: reads, keeps nothing
        try:
            nxt = self.fromtarfile(tarfile_)
        except tarfile.HeaderError as e:
            raise tarfile.SubsequentHeaderError(str(e)) from None
        nxt.offset = self.offset
        nxt.imupose_skipped = (f"its {kind} header is {self.size} bytes, over the limit of {TAR_HEADER_MAX} "
                               f"(crafted or corrupt archive)")
        return nxt

    def _proc_gnulong(self, tarfile_):
        if self.size > TAR_HEADER_MAX:
            return self._skip_oversized(tarfile_, "GNU long name")
        return super()._proc_gnulong(tarfile_)

    def _proc_pax(self, tarfile_):
        if self.size > TAR_HEADER_MAX:
            return self._skip_oversized(tarfile_, "PAX extended")
        return super()._proc_pax(tarfile_)


def _tar_kind(ti: tarfile.TarInfo) -> str:
    return ("symlink" if ti.issym() else "hard link" if ti.islnk() else "FIFO" if ti.isfifo()
            else "device" if ti.isdev() else "special member")


def _iter_tar(path: str) -> Iterator[Member | Skipped]:
    total = 0
    pairing = _AmcPairing()
    try:
        # "r|*": streaming mode, one pass over the (possibly compressed) stream, no seeking.
        with tarfile.open(path, mode="r|*", tarinfo=_CappedTarInfo) as tf:
            for ti in tf:
                if getattr(ti, "imupose_skipped", None):
                    yield Skipped(f"{path}:{ti.name}", f"not read: {ti.imupose_skipped}")
                    continue
                if ti.isdir():
                    continue
                if not ti.isfile():
                    yield Skipped(f"{path}:{ti.name}", f"not a regular file (a {_tar_kind(ti)})")
                    continue
                if not (is_motion(ti.name) or is_skeleton(ti.name)):
                    continue
                safe = safe_member_name(ti.name)
                if safe is None:
                    yield Skipped(f"{path}:{ti.name}", "unsafe member name (absolute or '..')")
                    continue
                problem = _size_problem(ti.size, total)
                if problem:
                    yield Skipped(f"{path}:{safe}", f"too large ({problem})")
                    continue
                total += ti.size
                f = tf.extractfile(ti)
                yield from pairing.add(path, safe, f.read() if f is not None else b"")
            yield from pairing.finish(path)
    except (tarfile.TarError, OSError, EOFError) as e:
        yield Skipped(path, f"cannot read archive ({type(e).__name__}: {e})")
    except Exception as e:  # lzma.LZMAError, zlib.error: truncated/corrupt compressed streams
        yield Skipped(path, f"cannot read archive ({type(e).__name__}: {e})")


def _iter_zip(path: str) -> Iterator[Member | Skipped]:
    total = 0
    pairing = _AmcPairing()
    try:
        with zipfile.ZipFile(path) as zf:
            for zi in zf.infolist():
                if zi.is_dir():
                    continue
                mode = (zi.external_attr >> 16) & 0o170000
                if mode and mode != 0o100000:  # Unix file type bits: anything but a regular file
                    kind = {0o120000: "symlink", 0o020000: "device", 0o060000: "device", 0o010000: "FIFO",
                            0o140000: "socket"}.get(mode, "special member")
                    yield Skipped(f"{path}:{zi.filename}", f"not a regular file (a {kind})")
                    continue
                if not (is_motion(zi.filename) or is_skeleton(zi.filename)):
                    continue
                safe = safe_member_name(zi.filename)
                if safe is None:
                    yield Skipped(f"{path}:{zi.filename}", "unsafe member name (absolute or '..')")
                    continue
                problem = _size_problem(zi.file_size, total)
                if problem:
                    yield Skipped(f"{path}:{safe}", f"too large ({problem})")
                    continue
                total += zi.file_size
                try:
                    data = zf.read(zi)
                except Exception as e:
                    yield Skipped(f"{path}:{safe}", f"cannot read member ({e})")
                    continue
                yield from pairing.add(path, safe, data)
            yield from pairing.finish(path)
    except (zipfile.BadZipFile, OSError) as e:
        yield Skipped(path, f"cannot read archive ({type(e).__name__}: {e})")


def is_skeleton(name: str) -> bool:
    return name.lower().endswith(SKELETON_SUFFIX)


class _AmcPairing:
    """Gives each AMC member of an archive its ASF (`asf_amc.asf_candidates`); an AMC that comes before its ASF in
    archive order waits (in memory) until the ASF arrives or the archive ends."""

    def __init__(self):
        self.asfs: dict[str, bytes] = {}
        self.waiting: list[tuple[str, bytes]] = []

    def add(self, path: str, safe: str, data: bytes) -> Iterator[Member]:
        if is_skeleton(safe):
            self.asfs[safe] = data
            still = []
            for name, amc in self.waiting:
                hit = asf_amc.asf_candidates(name, list(self.asfs))
                if hit is not None and posixpath.basename(hit).lower() == _subject_asf(name):
                    yield Member(f"{path}:{name}", amc, (f"{path}:{hit}", self.asfs[hit]))
                else:
                    still.append((name, amc))
            self.waiting = still
        elif safe.lower().endswith(".amc"):
            hit = asf_amc.asf_candidates(safe, list(self.asfs))
            if hit is not None and posixpath.basename(hit).lower() == _subject_asf(safe):
                yield Member(f"{path}:{safe}", data, (f"{path}:{hit}", self.asfs[hit]))
            else:
                self.waiting.append((safe, data))
        else:
            yield Member(f"{path}:{safe}", data)

    def finish(self, path: str) -> Iterator[Member | Skipped]:
        for name, amc in self.waiting:
            hit = asf_amc.asf_candidates(name, list(self.asfs))
            if hit is None:
                yield Skipped(f"{path}:{name}", f"no ASF skeleton for this AMC in the archive (expected "
                                                f"{_subject_asf(name)} beside it)")
            else:
                yield Member(f"{path}:{name}", amc, (f"{path}:{hit}", self.asfs[hit]))
        self.waiting = []


def _subject_asf(amc_name: str) -> str:
    return posixpath.basename(amc_name).split("_", 1)[0].rsplit(".", 1)[0].lower() + ".asf"


def _read_file(path: str) -> Member | Skipped:
    try:
        problem = _size_problem(os.path.getsize(path), 0)
        if problem:
            return Skipped(path, f"too large ({problem})")
        companion = None
        if path.lower().endswith(".amc"):
            try:
                asf = asf_amc.asf_for(path)
            except errors.InputError as e:
                return Skipped(path, str(e).removeprefix(f"{path}: "))
            with open(asf, "rb") as f:
                companion = (asf, f.read())
        with open(path, "rb") as f:
            return Member(path, f.read(), companion)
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
        elif os.path.exists(src):  # a FIFO or device: refused by name, never opened
            fileio.check_regular_file(src)
        else:
            raise errors.InputError(f"{src}: no such file or directory")
    return out


def iter_members(sources) -> Iterator[Member | Skipped]:
    """Yields every motion file (BVH/AMC/npz) in `sources` (paths, directories, archives); an AMC comes with its ASF."""
    for path in list_sources(sources):
        if not os.path.isfile(path):  # a FIFO or device found in a directory: opening it could block forever
            try:
                fileio.check_regular_file(path)
            except errors.InputError as e:
                yield Skipped(path, str(e).removeprefix(f"{path}: "))
            continue
        if is_archive(path):
            yield from (_iter_zip(path) if path.lower().endswith(".zip") else _iter_tar(path))
        elif is_motion(path):
            yield _read_file(path)
        else:
            yield Skipped(path, "not a .bvh, .amc, .npz or archive file")
