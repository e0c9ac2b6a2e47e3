"""Reading .npz files whose headers are checked before anything is allocated.

`numpy.load` trusts each member's header: a 200-byte file can claim 1e12 frames, and a `.npy` renamed to `.npz`
comes back as an array instead of an archive. `load_npz` reads every member's header first and refuses, with an
`InputError` naming the file: a file that is not a zip archive; members that are not `.npy`; object, structured
or void dtypes; a header whose data would not fit the member's stored size; and a total above the memory budget
(`imupose.core.limits`).
"""

from __future__ import annotations

import os
import zipfile
import zlib

import numpy as np

from imupose.core import limits
from imupose.core.errors import InputError

_PLAIN_KINDS = "biufcUS"  # bool, ints, uints, floats, complex, fixed-width strings (no object/void/structured)


def _header(f, where: str, name: str) -> tuple[tuple[int, ...], np.dtype]:
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _fortran, dtype = np.lib.format.read_array_header_1_0(f)
        elif version in ((2, 0), (3, 0)):
            shape, _fortran, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise ValueError(f"unsupported .npy version {version}")
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error, SyntaxError, TypeError) as e:
        raise InputError(f"{where}: member {name!r} is not a valid .npy array ({type(e).__name__}: {e})") from None
    if dtype.hasobject or dtype.kind not in _PLAIN_KINDS or dtype.fields is not None:
        raise InputError(f"{where}: not a plain npz file (member {name!r} has dtype {dtype}; only plain numeric "
                         f"or string arrays)")
    return tuple(int(s) for s in shape), dtype


def load_npz(path, where: str | None = None) -> dict[str, np.ndarray]:
    """All arrays of an .npz file, with `allow_pickle=False`, after checking every member's header.

    Args:
      path: the file (a path or a seekable binary file object).
      where: the name used in error messages (default: the path).

    Returns:
      {member name without .npy: array}.

    Raises:
      InputError: not an npz (e.g. a renamed .npy), a bad or oversized member, a corrupt archive.
      FileNotFoundError, PermissionError: as from `open`.
    """
    where = where or (os.fspath(path) if isinstance(path, (str, os.PathLike)) else "<npz>")
    try:
        zf = zipfile.ZipFile(path)
    except zipfile.BadZipFile:
        if hasattr(path, "read"):
            path.seek(0)
            magic = path.read(6)
        else:
            with open(path, "rb") as f:
                magic = f.read(6)
        kind = ("a single .npy array, not an .npz archive" if magic == b"\x93NUMPY"
                else "not a zip archive: truncated, or another format")
        raise InputError(f"{where}: cannot read as npz ({kind})") from None
    except (OSError, EOFError, ValueError) as e:
        if isinstance(e, (FileNotFoundError, PermissionError, IsADirectoryError)):
            raise
        raise InputError(f"{where}: cannot read as npz ({type(e).__name__}: {e})") from None
    out = {}
    with zf:
        total = 0.0
        infos = zf.infolist()
        for zi in infos:
            if not zi.filename.endswith(".npy"):
                raise InputError(f"{where}: member {zi.filename!r} is not a .npy array")
            total += zi.file_size
        limits.check_bytes(total, where, f"{len(infos)} array(s) of {total:.0f} bytes uncompressed")
        try:
            for zi in infos:
                with zf.open(zi) as f:
                    shape, dtype = _header(f, where, zi.filename)
                    need = float(np.prod([float(s) for s in shape])) * dtype.itemsize
                    if need > zi.file_size:
                        raise InputError(f"{where}: member {zi.filename!r} claims shape {shape} ({need:.0f} bytes) "
                                         f"but stores {zi.file_size} bytes (corrupt or crafted header)")
                with zf.open(zi) as f:
                    out[zi.filename[:-4]] = np.lib.format.read_array(f, allow_pickle=False)
        except InputError:
            raise
        except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error, NotImplementedError, KeyError,
                MemoryError, RuntimeError) as e:
            raise InputError(f"{where}: cannot read as npz ({type(e).__name__}: {e})") from None
    return out
