"""File helpers: reading with a one-line `InputError`, and the one atomic writer."""

from __future__ import annotations

import os
import pathlib
import stat
import tempfile
from collections.abc import Callable

from imupose.core import limits
from imupose.core.errors import InputError

_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def check_regular_file(path, what: str = "file", *, missing: str = "file not found") -> os.stat_result:
    """The `os.stat` of `path` if it is a regular file (after symlinks), else an `InputError` naming it and what
    it is: inputs are read from regular files only, so a FIFO or a device (`/dev/zero`) is refused before it is
    read, not read until memory runs out.

    Raises:
      InputError: missing ("file not found"), unreadable, or not a regular file (a directory, FIFO, device).
    """
    where = os.fspath(path)
    try:
        st = os.stat(where)
    except FileNotFoundError as e:
        raise InputError(f"{where}: {missing or f'cannot read ({e.strerror})'}") from None
    except OSError as e:
        raise InputError(f"{where}: cannot read ({e.strerror or e})") from None
    if not stat.S_ISREG(st.st_mode):
        kind = next((k for test, k in _KINDS if test(st.st_mode)), "not a plain file")
        raise InputError(f"{where}: not a regular {what} ({kind}); inputs are read from regular files only")
    return st


def read_bytes(path) -> bytes:
    """The bytes of a regular file, or an `InputError` naming it."""
    where = os.fspath(path)
    check_regular_file(where, missing="")
    try:
        with open(where, "rb") as f:
            return f.read()
    except OSError as e:
        raise InputError(f"{where}: cannot read ({e.strerror or e})") from None


def read_json(path, what: str = "a JSON file", *, expect: type | None = None):
    """A parsed JSON file, or an `InputError` naming it and saying what it should have been
    (`what` reads after "not": e.g. "a calibration JSON file").

    The nesting depth is checked before parsing (`limits.loads_json`, IMUPOSE_JSON_MAX_DEPTH); with `expect`
    (e.g. dict) the top-level value must be of that type.
    """
    where = os.fspath(path)
    size = check_regular_file(where).st_size
    limits.check_json_size(size, where)  # before reading: the size cap, and the parse's memory in the budget
    try:
        with open(where, "rb") as f:
            raw = f.read(size + 1)  # a file that grew since the stat is checked again below
        text = raw.decode("utf-8-sig")
    except FileNotFoundError:
        raise InputError(f"{where}: file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{where}: not {what} ({e})") from None
    data = limits.loads_json(text, where, what)
    if expect is not None and not isinstance(data, expect):
        kind = {dict: "a JSON object", list: "a JSON array"}.get(expect, expect.__name__)
        raise InputError(f"{where}: not {what} (expected {kind}, got {type(data).__name__})")
    return data


def finite_json(obj):
    """`obj` with every NaN or infinite float (Python or numpy) replaced by None (JSON null), numpy scalars and
    arrays as plain Python values: JSON has no NaN, and a result file must be readable by any JSON parser."""
    import math

    import numpy as np

    if isinstance(obj, dict):
        return {k: finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_json(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return finite_json(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def dumps_json(obj, **kwargs) -> str:
    """`json.dumps` of `finite_json(obj)` (never NaN or Infinity in the text)."""
    import json

    return json.dumps(finite_json(obj), allow_nan=False, **kwargs)


def current_umask() -> int:
    """The process's umask (read by setting and restoring it)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def check_output(path, *, inputs=(), what: str = "") -> None:
    """Refuses to write `path` when it exists and is not a regular file (a device node, FIFO, socket or
    directory, also behind a symlink), or when it is one of `inputs` (the same file, also through a symlink or a
    hard link). A missing path is fine: outputs go to regular files or new paths only.

    `what` (e.g. "--out") starts the message when given. Raises:
      InputError: naming the path and why.
    """
    where = os.fspath(path)
    head = f"{what} {where}" if what else where
    try:
        st = os.stat(where)
    except (FileNotFoundError, NotADirectoryError):
        return
    except OSError as e:
        raise InputError(f"{head}: cannot write there ({e.strerror or e})") from None
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"{head}: exists and is {_kind(st.st_mode)}, not a regular file; refusing to replace "
                         f"it (write to a regular file or a new path)")
    for src in inputs:
        if src is None or os.fspath(src) in ("", "-"):
            continue
        try:
            same = os.path.samefile(where, os.fspath(src))
        except OSError:
            continue
        if same:
            raise InputError(f"{head}: is the input {os.fspath(src)} (the same file); writing it would replace "
                             f"the input: choose another output path")


def atomic_write(path, write: Callable[[str], None]) -> pathlib.Path:
    """Calls write(tmp) for a fresh temporary path in `path`'s folder, then renames it over `path`.

    The folder is created when missing. Readers see the old file or the whole new one, never a part; on any error
    the temporary file is removed and the error propagates. The temporary name keeps the suffix (.npz, .json, ...)
    for writers that dispatch on it. The file gets the mode a plain `open` would give it (0666 less the umask:
    0644 under umask 022, 0600 under 077), not the temporary file's 0600. An existing `path` that is not a regular
    file is refused first (`check_output`). Returns `path` as a `pathlib.Path`.
    """
    path = pathlib.Path(path)
    check_output(path)  # never replace a device node, FIFO or directory by a regular file
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~current_umask())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def write_text_atomic(path, text: str) -> pathlib.Path:
    """Writes `text` (UTF-8) to `path` with `atomic_write`."""

    def write(tmp):
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)

    return atomic_write(path, write)
