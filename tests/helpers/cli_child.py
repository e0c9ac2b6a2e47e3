"""Helpers of the hardening tests (tests/test_hardening_*.py): run `imupose` in a child process and measure it.

`run_cli` runs the command through a small wrapper process, so the wrapper's
`resource.getrusage(RUSAGE_CHILDREN).ru_maxrss` is the peak resident memory of that one command.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import time

BUDGET = "1G"  # IMUPOSE_MEMORY_BUDGET in the children: refusals must come well before the default 4G
BUDGET_BYTES = 1 << 30
TIME_LIMIT_S = 60.0

_WRAPPER = r"""
import json, resource, subprocess, sys
p = subprocess.run([sys.executable, "-m", "imupose", *sys.argv[1:]], capture_output=True, text=True,
                   stdin=subprocess.DEVNULL if not sys.stdin or sys.stdin.isatty() else None)
rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024  # kilobytes on Linux
print(json.dumps({"rc": p.returncode, "stdout": p.stdout, "stderr": p.stderr, "maxrss": rss}))
"""

REPO = str(pathlib.Path(__file__).resolve().parents[2])


def child_env(**extra) -> dict:
    env = dict(os.environ)
    env.update(IMUPOSE_MEMORY_BUDGET=BUDGET, IMUPOSE_HUGEPAGES="0", JAX_PLATFORMS="cpu",
               PYTHONPATH=REPO + os.pathsep + env.get("PYTHONPATH", ""))
    env.update({k: str(v) for k, v in extra.items()})
    return env


def run_cli(args, *, cwd=None, env=None, stdin: str | None = None, timeout: float = TIME_LIMIT_S + 30,
            umask: int | None = None) -> dict:
    """Runs `python -m imupose ARGS`; returns rc, stdout, stderr, maxrss (bytes) and seconds."""
    t0 = time.monotonic()
    kw = {"preexec_fn": (lambda: os.umask(umask))} if umask is not None else {}
    p = subprocess.run([sys.executable, "-c", _WRAPPER, *map(str, args)], capture_output=True, text=True,
                       cwd=cwd, env=env or child_env(), input=stdin, timeout=timeout, **kw)
    seconds = time.monotonic() - t0
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout.strip().splitlines()[-1])
    out["seconds"] = seconds
    return out


def assert_refused(res: dict, *needles, cmd: str | None = None) -> str:
    """Exit 2, one stderr line without a traceback that names the needles, within the time and memory limits."""
    err = res["stderr"]
    assert res["rc"] == 2, (res["rc"], err[-2000:])
    assert "Traceback" not in err, err[-2000:]
    lines = [ln for ln in err.splitlines() if ln.strip() and ": warning: " not in ln]
    assert len(lines) == 1, f"not one error line: {err!r}"
    assert " error: " in lines[0], lines[0]
    if cmd:
        assert lines[0].startswith(f"imupose {cmd}: error: "), lines[0]
    for n in needles:
        assert str(n) in lines[0], (n, lines[0])
    assert res["seconds"] < TIME_LIMIT_S, res["seconds"]
    assert res["maxrss"] < BUDGET_BYTES, res["maxrss"]
    return lines[0]


def listing(folder) -> list[str]:
    """Every path below `folder` (relative), to check that nothing was written."""
    folder = pathlib.Path(folder)
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*")) if folder.exists() else []
