"""One training per workdir: an advisory lock file, WORKDIR/.imupose-train.lock.

The lock is an `fcntl.flock` on that file, which the kernel releases when the holder exits in any way (kill -9
included), and the file records the holder's process id, host and start time. A second `imupose train` on the
same workdir refuses with an `InputError` naming the holder. A lock file left by a process that is no longer
running is stale: it is taken over with a warning naming the dead process.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import pathlib
import socket
import stat
import time
import warnings

from imupose.core.errors import InputError

LOCK_NAME = ".imupose-train.lock"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _holder(f) -> dict:
    f.seek(0)
    try:
        info = json.loads(f.read(4096) or "{}")
        return info if isinstance(info, dict) else {}
    except ValueError:
        return {}


def _open_lock(path: pathlib.Path) -> int:
    """A descriptor of the lock file, created with O_EXCL|O_NOFOLLOW when missing; an existing one is opened with
    O_NOFOLLOW and must be a regular file with one link. A symlink (or hard link) planted there is refused, so
    the lock never writes through it into another file.

    Raises:
      InputError: the path is a symlink, not a regular file, has other links, or cannot be opened.
    """
    flags = os.O_RDWR | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    refuse = f"{path}: the training lock is {{}}; refusing to write through it (remove it and run again)"
    for _ in range(3):  # a lock file removed between the two opens: try again
        try:
            return os.open(path, flags | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            pass
        try:
            fd = os.open(path, flags | getattr(os, "O_NONBLOCK", 0))
        except FileNotFoundError:
            continue
        except OSError as e:
            if e.errno == errno.ELOOP or path.is_symlink():
                raise InputError(refuse.format("a symbolic link")) from None
            raise InputError(f"{path}: cannot open the training lock ({e.strerror or e})") from None
        st = os.fstat(fd)
        problem = ("not a regular file" if not stat.S_ISREG(st.st_mode) else
                   f"a file with {st.st_nlink} hard links" if st.st_nlink != 1 else None)
        if problem is None:
            os.set_blocking(fd, True)
            return fd
        os.close(fd)
        raise InputError(refuse.format(problem))
    raise InputError(f"{path}: cannot create the training lock (it keeps disappearing)")


@contextlib.contextmanager
def hold(workdir):
    """Holds the training lock of `workdir` (created if missing) for the `with` block.

    Raises:
      InputError: another running process holds it (the message names its process id and host); the lock path
        is a symlink, a hard link or not a regular file (`_open_lock`).
    """
    import fcntl

    path = pathlib.Path(workdir) / LOCK_NAME
    f = os.fdopen(_open_lock(path), "r+", encoding="utf-8")
    try:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            info = _holder(f)
            who = f"process {info.get('pid', '?')} on {info.get('host', '?')}"
            if info.get("started"):
                who += f", started {info['started']}"
            raise InputError(f"{workdir}: another `imupose train` is using this workdir ({who}); wait for it to "
                             f"finish, stop it, or use another --workdir") from None
        old = _holder(f)
        pid = old.get("pid")
        if isinstance(pid, int) and pid != os.getpid() and old.get("host") == socket.gethostname():
            state = "no longer running" if not _alive(pid) else "running but not holding the lock"
            warnings.warn(f"{path}: stale lock of process {pid} ({state}) taken over", stacklevel=3)
        f.seek(0)
        f.truncate()
        f.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                            "started": time.strftime("%Y-%m-%d %H:%M:%S")}))
        f.flush()
        yield path
        f.seek(0)
        f.truncate()  # released: an empty file is not a stale lock
        f.flush()
    finally:
        f.close()
