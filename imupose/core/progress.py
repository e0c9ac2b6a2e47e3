"""Progress bars on stderr, only when it is a terminal (never in logs, pipes or tests)."""

from __future__ import annotations

import sys


def bar(total: int | None, desc: str, unit: str = "it"):
    """A tqdm bar on stderr, or None when stderr is not a terminal or tqdm is missing; call `.update(n)` and
    `.close()` on it (`tick` and `close` accept None)."""
    if not (hasattr(sys.stderr, "isatty") and sys.stderr.isatty()):
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True, leave=False)


def tick(b, n: int = 1) -> None:
    if b is not None:
        b.update(n)


def close(b) -> None:
    if b is not None:
        b.close()
