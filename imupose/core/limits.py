"""Limits on what an input file or argument may make imupose allocate or parse, in one place.

Every reader checks the sizes a file declares (frame counts, array headers, archive members, nesting) against
these before allocating, and refuses with an `InputError` that names the limit and how to raise it. Each limit
has one environment variable (read at call time, so a test or a shell can raise it):

  IMUPOSE_MEMORY_BUDGET        bytes one input may make imupose allocate (default 4G; suffixes K, M, G, T)
  IMUPOSE_JSON_MAX_DEPTH       nesting depth of any JSON input (default 64)
  IMUPOSE_JSON_MAX_SIZE        bytes of one JSON input: a file or one stream line (default 64M)
  IMUPOSE_ARCHIVE_MEMBER_MAX   decompressed bytes of one archive member or motion file (default 256M)
  IMUPOSE_ARCHIVE_TOTAL_MAX    decompressed bytes of all members of one archive (default 64G)
  IMUPOSE_MAX_UPSAMPLE         largest resampling factor (target fps / source fps, default 100)

`docs/errors_and_recovery.md` lists them with the config ranges.
"""

from __future__ import annotations

import json
import os

import numpy as np

from imupose.core.errors import InputError

_SUFFIX = {"": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}
_DEFAULTS = {
    "IMUPOSE_MEMORY_BUDGET": "4G",
    "IMUPOSE_JSON_MAX_DEPTH": "64",
    "IMUPOSE_JSON_MAX_SIZE": "64M",
    "IMUPOSE_ARCHIVE_MEMBER_MAX": "256M",
    "IMUPOSE_ARCHIVE_TOTAL_MAX": "64G",
    "IMUPOSE_MAX_UPSAMPLE": "100",
}


def _parse_size(text: str) -> float:
    t = text.strip().upper().removesuffix("B").removesuffix("I")
    unit = t[-1:] if t[-1:] in _SUFFIX and t[-1:] else ""
    num = float(t[: len(t) - len(unit)] if unit else t)
    if not (np.isfinite(num) and num > 0):
        raise ValueError(text)
    return num * _SUFFIX[unit]


def limit(name: str) -> float:
    """The current value of limit `name` (one of the IMUPOSE_* variables above)."""
    text = os.environ.get(name, "").strip() or _DEFAULTS[name]
    try:
        return _parse_size(text)
    except (ValueError, IndexError):
        raise InputError(f"{name}={text!r}: expected a positive number (bytes may end in K, M, G or T)") from None


def memory_budget() -> int:
    """Bytes one input may make imupose allocate (IMUPOSE_MEMORY_BUDGET, default 4 GiB)."""
    return int(limit("IMUPOSE_MEMORY_BUDGET"))


def _human(n: float) -> str:
    for unit, size in (("TiB", 1 << 40), ("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{int(n)} bytes"


def check_bytes(nbytes: float, where: str, what: str) -> None:
    """Refuses an allocation of `nbytes` for `what` (read from `where`) above the memory budget.

    Raises:
      InputError: naming the size, the budget and IMUPOSE_MEMORY_BUDGET.
    """
    budget = memory_budget()
    if not np.isfinite(nbytes) or nbytes > budget:
        raise InputError(f"{where}: {what} would need {_human(nbytes) if np.isfinite(nbytes) else 'unbounded'} "
                         f"of memory, over the memory budget of {_human(budget)} (raise it with "
                         f"IMUPOSE_MEMORY_BUDGET=8G, see docs/errors_and_recovery.md)")


def check_elements(shape, itemsize: int, where: str, what: str) -> None:
    """`check_bytes` for an array of `shape` with `itemsize` bytes per element."""
    n = 1.0
    for s in shape:
        n *= float(s)
    check_bytes(n * itemsize, where, what)


def check_resample(num_frames: int, src_fps: float, dst_fps: float, frame_bytes: int, where: str) -> None:
    """Refuses resampling `num_frames` frames from `src_fps` to `dst_fps` that upsamples by more than
    IMUPOSE_MAX_UPSAMPLE or whose result (`frame_bytes` per frame, about 8x that with the interpolation's
    temporaries) would not fit the memory budget.

    Raises:
      InputError: naming the rates and the limit.
    """
    if not (np.isfinite(src_fps) and np.isfinite(dst_fps) and src_fps > 0 and dst_fps > 0):
        raise InputError(f"{where}: cannot resample from {src_fps} Hz to {dst_fps} Hz (rates must be positive)")
    ratio, cap = dst_fps / src_fps, limit("IMUPOSE_MAX_UPSAMPLE")
    if ratio > cap:
        raise InputError(f"{where}: resampling from {src_fps:g} Hz to {dst_fps:g} Hz multiplies the frames by "
                         f"{ratio:.3g}, over the limit of {cap:g} (raise it with IMUPOSE_MAX_UPSAMPLE)")
    check_bytes(8.0 * num_frames * max(ratio, 1.0) * frame_bytes, where,
                f"resampling {num_frames} frames from {src_fps:g} Hz to {dst_fps:g} Hz")


def json_max_depth() -> int:
    return int(limit("IMUPOSE_JSON_MAX_DEPTH"))


# Peak memory of parsing JSON, in multiples of its size: the text, its decoded str and the Python objects (a list
# of small numbers or empty containers takes up to ~20 bytes per character).
JSON_PARSE_FACTOR = 24
_JSON_CHUNK = 1 << 18  # characters scanned at a time by `json_depth` (~75 bytes of numpy temporaries each)


def check_json_size(nbytes: float, where: str) -> None:
    """Refuses a JSON input of `nbytes` over IMUPOSE_JSON_MAX_SIZE, or whose parse would not fit the memory budget.
    Called with a file's size before it is read.

    Raises:
      InputError: naming `where`, the size and the limit.
    """
    cap = limit("IMUPOSE_JSON_MAX_SIZE")
    if nbytes > cap:
        raise InputError(f"{where}: JSON of {_human(nbytes)}, over the limit of {_human(cap)} for one JSON input "
                         f"(raise it with IMUPOSE_JSON_MAX_SIZE)")
    check_bytes(JSON_PARSE_FACTOR * float(nbytes), where, f"parsing {_human(nbytes)} of JSON")


def json_depth(text: str | bytes) -> int:
    """The deepest nesting of arrays/objects in JSON text (brackets inside strings are not counted).

    Scans `_JSON_CHUNK` characters at a time with the string state carried over, so its memory is ~20 MiB
    whatever the size of the text (it was ~55 bytes per character when done in one piece)."""
    if isinstance(text, str):
        if "[" not in text and "{" not in text:
            return 0
    elif b"[" not in text and b"{" not in text:
        return 0
    deepest = depth = 0
    inside, escaped = False, False  # inside a string; the previous character was an odd backslash
    for start in range(0, len(text), _JSON_CHUNK):
        piece = text[start:start + _JSON_CHUNK]
        raw = piece.encode("utf-8", "surrogatepass") if isinstance(piece, str) else bytes(piece)
        b = np.frombuffer(raw, np.uint8)
        bs = b == ord("\\")
        # run length of backslashes ending just before each position, the carried-over run counted at the start
        idx = np.arange(b.size)
        last_non = np.maximum.accumulate(np.where(bs, -1, idx))
        run_before = np.empty(b.size, np.int64)
        run_before[0] = 1 if escaped else 0
        run_before[1:] = idx[:-1] - last_non[:-1] + np.where(last_non[:-1] < 0, 1 if escaped else 0, 0)
        real = (b == ord('"')) & (run_before % 2 == 0)
        toggles = np.cumsum(real)
        inside_here = ((toggles - real) % 2 == 1) ^ inside
        step = np.zeros(b.size, np.int64)
        step[(b == ord("[")) | (b == ord("{"))] = 1
        step[(b == ord("]")) | (b == ord("}"))] = -1
        step[inside_here] = 0
        level = depth + np.cumsum(step)
        deepest = max(deepest, int(np.max(level, initial=depth)))
        depth = int(level[-1]) if level.size else depth
        inside = bool(inside ^ (int(toggles[-1]) % 2 == 1)) if b.size else inside
        run_end = (b.size - 1 - int(last_non[-1])) + (1 if escaped and last_non[-1] < 0 else 0) if b.size else 0
        escaped = run_end % 2 == 1
    return deepest


def loads_json(text: str | bytes, where: str, what: str = "a JSON file", *, allow_nan: bool = True):
    """`json.loads` with the nesting depth checked first (IMUPOSE_JSON_MAX_DEPTH).

    Raises:
      InputError: too deep, not JSON (or NaN/Infinity constants when not `allow_nan`), naming `where`.
    """
    check_json_size(len(text), where)
    depth, cap = json_depth(text), json_max_depth()
    if depth > cap:
        raise InputError(f"{where}: JSON nested {depth} levels deep, over the limit of {cap} (raise it with "
                         f"IMUPOSE_JSON_MAX_DEPTH)")

    def no_constant(name):
        raise ValueError(f"{name} is not valid JSON")

    try:
        return json.loads(text, **({} if allow_nan else {"parse_constant": no_constant}))
    except (ValueError, UnicodeDecodeError, RecursionError) as e:
        raise InputError(f"{where}: not {what} ({type(e).__name__}: {str(e)[:200]})") from None
