"""One training per workdir: an advisory lock file, WORKDIR/.imupose-train.lock.

The lock is an `fcntl.flock` on that file, which the kernel releases when the holder exits in any way (kill -9
included), and the file records the holder's process id, host and start time. A second `imupose train` on the
same workdir refuses with an `InputError` naming the holder. A lock file left by a process that is no longer
running is stale: it is taken over with a warning naming the dead process.
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import socket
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


@contextlib.contextmanager
def hold(workdir):
    """Holds the training lock of `workdir` (created if missing) for the `with` block.

    Raises:
      InputError: another running process holds it (the message names its process id and host).
    """
    import fcntl

    path = pathlib.Path(workdir) / LOCK_NAME
    f = open(path, "a+", encoding="utf-8")  # noqa: SIM115 - held for the block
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
