"""BVH reading (any skeleton, any channel order) and an SMPL-24 BVH writer."""

from __future__ import annotations

import dataclasses
import os
import re

import numpy as np

from imupose.core import errors, fileio, smpl
from imupose.geometry import rotations_np

_AXES = rotations_np.AXES
_ROT_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")
_POS_CHANNELS = ("Xposition", "Yposition", "Zposition")
MAX_CHANNELS_PER_JOINT = 6
MAX_FRAME_TIME = 1.0  # seconds: a BVH slower than 1 frame per second is not motion capture
MAX_JOINTS = 1000  # joints (ROOT, JOINT) in a HIERARCHY: a humanoid with fingers and face has a few hundred
_JOINT_TOKEN = re.compile(r"(?<!\S)(?:ROOT|JOINT)(?!\S)")
_ROW_CHUNK = 1 << 20  # characters of the MOTION section checked at a time by `_check_rows`


@dataclasses.dataclass(frozen=True)
class BVHSkeleton:
    """The HIERARCHY section of a BVH file.

    Attributes:
      names: joint names in file (topological) order.
      parents: parent index per joint, root = -1.
      offsets: (J, 3) float64 OFFSETs in file units.
      channels: per joint, the tuple of channel names in file order.
      end_sites: (J, 3) float64 End Site offset per joint (zeros where there is none).
      has_end_site: (J,) bool.
    """

    names: tuple[str, ...]
    parents: tuple[int, ...]
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    end_sites: np.ndarray
    has_end_site: np.ndarray

    @property
    def num_channels(self) -> int:
        return sum(len(c) for c in self.channels)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def children(self, j: int) -> list[int]:
        return [i for i, p in enumerate(self.parents) if p == j]


@dataclasses.dataclass(frozen=True)
class BVHData:
    """A parsed BVH file: skeleton, frame time and the (T, C) float64 channel values."""

    skeleton: BVHSkeleton
    frame_time: float
    values: np.ndarray
    name: str = ""

    @property
    def fps(self) -> float:
        """1 / Frame Time, snapped to a whole number when within 0.01% (0.0333333 s -> 30)."""
        fps = 1.0 / self.frame_time
        r = round(fps)
        return float(r) if r > 0 and abs(fps - r) < 1e-4 * r else fps

    @property
    def num_frames(self) -> int:
        return int(self.values.shape[0])

    def local_rotations(self) -> np.ndarray:
        """(T, J, 3, 3) float64 local rotations R_parent_joint (identity for joints without
        rotation channels); angles in degrees applied in channel order, R = R_c1 R_c2 R_c3."""
        sk = self.skeleton
        T = self.num_frames
        out = np.broadcast_to(np.eye(3), (T, len(sk.names), 3, 3)).copy()
        col = 0
        groups: dict[str, list[tuple[int, list[int]]]] = {}
        for j, chans in enumerate(sk.channels):
            rot_cols = [col + i for i, c in enumerate(chans) if c in _ROT_CHANNELS]
            order = "".join(c[0] for c in chans if c in _ROT_CHANNELS)
            if rot_cols:
                groups.setdefault(order, []).append((j, rot_cols))
            col += len(chans)
        for order, items in groups.items():
            joints = [j for j, _ in items]
            cols = np.array([c for _, c in items])  # (n, k)
            angles = np.deg2rad(self.values[:, cols])  # (T, n, k)
            out[:, joints] = rotations_np.euler_to_matrix(angles, order)
        return out

    def translations(self) -> np.ndarray:
        """(T, J, 3) float64 per-joint translations in file units: the position channels
        where present (they replace the OFFSET, the usual BVH reading), else the OFFSET."""
        sk = self.skeleton
        T = self.num_frames
        out = np.broadcast_to(sk.offsets, (T, len(sk.names), 3)).copy()
        col = 0
        for j, chans in enumerate(sk.channels):
            for i, c in enumerate(chans):
                if c in _POS_CHANNELS:
                    out[:, j, _AXES[c[0]]] = self.values[:, col + i]
            col += len(chans)
        return out


def _err(name: str, msg: str) -> errors.InputError:
    return errors.InputError(f"{name}: {msg}")


def _num(tok: str, name: str, what: str) -> float:
    try:
        v = float(tok)
    except ValueError:
        raise _err(name, f"malformed BVH: expected a number for {what}, got {tok!r}") from None
    if not np.isfinite(v):
        raise _err(name, f"malformed BVH: non-finite {what} ({tok})")
    return v


def _parse_hierarchy(tokens: list[str], name: str) -> BVHSkeleton:
    names, parents, offsets, channels = [], [], [], []
    seen: set[str] = set()  # the names, for a duplicate check in constant time (linear parsing)
    end_sites: dict[int, np.ndarray] = {}
    stack: list[int] = []  # joint index per open brace (-2 for an End Site)
    pos = 0
    n = len(tokens)

    def need(k):
        if pos + k > n:
            raise _err(name, "malformed BVH: hierarchy ends early (truncated file?)")

    pending = None  # ("joint", idx) or ("end", parent)
    while pos < n:
        t = tokens[pos]
        if t in ("ROOT", "JOINT"):
            need(2)
            if t == "ROOT" and names:
                raise _err(name, "malformed BVH: more than one ROOT is not supported")
            jname = tokens[pos + 1]
            if jname in seen:
                raise _err(name, f"malformed BVH: duplicate joint name {jname!r}")
            seen.add(jname)
            parent = stack[-1] if stack else -1
            if t == "JOINT" and parent < 0:
                raise _err(name, f"malformed BVH: JOINT {jname!r} outside a parent joint")
            names.append(jname)
            parents.append(parent)
            offsets.append(np.zeros(3))
            channels.append(())
            pending = ("joint", len(names) - 1)
            pos += 2
        elif t == "End":
            need(2)
            if not stack or stack[-1] < 0:
                raise _err(name, "malformed BVH: End Site outside a joint")
            pending = ("end", stack[-1])
            pos += 2
        elif t == "{":
            if pending is None:
                raise _err(name, "malformed BVH: unexpected '{'")
            stack.append(pending[1] if pending[0] == "joint" else -2 - pending[1])
            pending = None
            pos += 1
        elif t == "}":
            if not stack:
                raise _err(name, "malformed BVH: unbalanced '}'")
            stack.pop()
            pos += 1
        elif t == "OFFSET":
            need(4)
            if not stack:
                raise _err(name, "malformed BVH: OFFSET outside a joint")
            off = np.array([_num(x, name, "OFFSET") for x in tokens[pos + 1 : pos + 4]])
            top = stack[-1]
            if top >= 0:
                offsets[top] = off
            else:
                end_sites[-2 - top] = off
            pos += 4
        elif t == "CHANNELS":
            need(2)
            if not stack or stack[-1] < 0:
                raise _err(name, "malformed BVH: CHANNELS outside a joint")
            try:
                k = int(tokens[pos + 1])
            except ValueError:
                raise _err(name, f"malformed BVH: bad channel count {tokens[pos + 1]!r}") from None
            if not 0 <= k <= MAX_CHANNELS_PER_JOINT:
                raise _err(name, f"malformed BVH: channel count {k} (a joint has 0 to {MAX_CHANNELS_PER_JOINT})")
            need(2 + k)
            chans = tuple(tokens[pos + 2 : pos + 2 + k])
            for c in chans:
                if c not in _ROT_CHANNELS and c not in _POS_CHANNELS:
                    raise _err(name, f"malformed BVH: unknown channel {c!r}")
            channels[stack[-1]] = chans
            pos += 2 + k
        else:
            raise _err(name, f"malformed BVH: unexpected token {t!r} in HIERARCHY")
    if stack:
        raise _err(name, "malformed BVH: unbalanced braces in HIERARCHY (truncated file?)")
    if not names:
        raise _err(name, "malformed BVH: no joints in HIERARCHY")
    J = len(names)
    ends = np.zeros((J, 3))
    has_end = np.zeros(J, bool)
    for j, off in end_sites.items():
        ends[j] = off
        has_end[j] = True
    return BVHSkeleton(
        names=tuple(names), parents=tuple(parents), offsets=np.array(offsets, np.float64),
        channels=tuple(channels), end_sites=ends, has_end_site=has_end,
    )


def parse_bvh(data: bytes | str, name: str = "<bvh>") -> BVHData:
    """Parses BVH text.

    Raises:
      InputError: malformed or truncated file, zero frames, NaN/inf values; the message starts
        with `name`.
    """
    if isinstance(data, bytes):
        data = data.removeprefix(b"\xef\xbb\xbf")  # a UTF-8 byte order mark (Windows editors write one)
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            text = data.decode("latin-1")
    else:
        text = data.removeprefix("\ufeff")
    head, sep, motion = text.partition("MOTION")
    if not sep:
        raise _err(name, "malformed BVH: no MOTION section (truncated or not a BVH file)")
    # Counted on the text before it is split into tokens, and only up to the cap: it holds before anything is built
    # for the joints.
    joints = 0
    for _ in _JOINT_TOKEN.finditer(head):
        joints += 1
        if joints > MAX_JOINTS:
            raise _err(name, f"malformed BVH: more than {MAX_JOINTS} joints in HIERARCHY, over the limit (a humanoid "
                             f"skeleton has far fewer)")
    htok = head.split()
    if not htok or htok[0] != "HIERARCHY":
        raise _err(name, "malformed BVH: file does not start with HIERARCHY")
    sk = _parse_hierarchy(htok[1:], name)
    m = re.match(r"\s*Frames:\s*(\S+)\s*Frame\s+Time:\s*(\S+)", motion)
    if not m:
        raise _err(name, "malformed BVH: MOTION section lacks 'Frames:' / 'Frame Time:'")
    try:
        num_frames = int(m.group(1))
    except ValueError:
        raise _err(name, f"malformed BVH: bad frame count {m.group(1)!r}") from None
    frame_time = _num(m.group(2), name, "Frame Time")
    if num_frames <= 0:
        raise _err(name, "zero-length motion (Frames: 0)")
    if frame_time <= 0:
        raise _err(name, f"malformed BVH: Frame Time must be positive, got {frame_time}")
    if frame_time > MAX_FRAME_TIME:
        raise _err(name, f"malformed BVH: Frame Time {frame_time:g} s is over {MAX_FRAME_TIME:g} s (under 1 fps)")
    body = motion[m.end():]
    C = sk.num_channels
    if C == 0:
        raise _err(name, "malformed BVH: no CHANNELS in HIERARCHY (no motion to read)")
    # Each value takes at least two characters ("0 "): a frame count the file cannot hold is refused before
    # anything is allocated for it.
    if num_frames * C > (len(body) + 1) // 2:
        raise _err(name, f"truncated BVH: Frames: {num_frames} x {C} channels cannot fit in {len(body)} characters")
    # np.fromstring(sep=" ") is a C whitespace tokenizer, ~10x faster than split()+float().
    try:
        with np.errstate(all="ignore"):
            vals = np.fromstring(body, dtype=np.float64, sep=" ") if C else np.zeros(0)
    except ValueError:  # numpy >= 2: a non-numeric token
        vals = None
    expected = num_frames * C
    if vals is None or vals.size != expected:
        # fromstring stops at the first bad token: tell truncation from garbage.
        tokens = body.split()
        if len(tokens) < expected:
            raise _err(name, f"truncated BVH: {len(tokens)} values for {num_frames} frames x "
                             f"{C} channels (expected {expected})")
        for tok in tokens:
            try:
                float(tok)
            except ValueError:
                raise _err(name, f"malformed BVH: non-numeric motion value {tok!r}") from None
        if len(tokens) > expected:
            raise _err(name, f"malformed BVH: {len(tokens)} values for {num_frames} frames x "
                             f"{C} channels (expected {expected})")
        vals = np.array(tokens, dtype=np.float64)
    if not np.all(np.isfinite(vals)):
        bad = int(np.argmax(~np.isfinite(vals))) // max(C, 1)
        raise _err(name, f"NaN or infinite motion values (first at frame {bad})")
    bad_row = _check_rows(body, C)
    if bad_row is not None:
        frame, line, count = bad_row
        line += text[: len(text) - len(body)].count("\n")  # the line number in the file
        raise _err(name, f"malformed BVH: line {line + 1} (frame {frame}) has {count} values, expected {C} (one "
                         f"frame per line, one value per channel)")
    return BVHData(skeleton=sk, frame_time=frame_time, values=vals.reshape(num_frames, C), name=name)


def _check_rows(body: str, C: int) -> tuple[int, int, int] | None:
    """(frame, line, count) of the first non-blank line of the MOTION values that does not hold exactly C values,
    or None. `line` counts from 0 at the start of `body`; \\n, \\r and \\r\\n all end a line.

    Values that add up to Frames x channels but sit on lines of other lengths (a value moved to the next line,
    one value per line) are a damaged file, not one frame per line. Scanned in chunks of `_ROW_CHUNK` characters
    with the token and line state carried over, so memory stays small for any file size."""
    frame = line = 0  # non-blank lines and lines before the current one
    count = 0  # values so far on the current line
    prev_ws = True  # the character before the chunk was whitespace
    for start in range(0, len(body), _ROW_CHUNK):
        b = np.frombuffer(body[start:start + _ROW_CHUNK].encode("utf-8", "surrogatepass"), np.uint8)
        ws = (b == 32) | ((b >= 9) & (b <= 13))
        nl = b == 10
        nl[:-1] |= (b[:-1] == 13) & (b[1:] != 10)  # a lone \r (old Mac files); \r\n is one line end
        nl[-1:] |= b[-1:] == 13
        before = np.empty_like(ws)
        before[0] = prev_ws
        before[1:] = ws[:-1]
        starts = np.flatnonzero(~ws & before)
        ends = np.flatnonzero(nl)
        # values per line of this chunk: line k holds the starts between the (k-1)th and kth line end
        per_line = np.diff(np.searchsorted(starts, ends), prepend=0)
        if per_line.size:
            per_line[0] += count
            full = per_line  # every line that ends in this chunk
            nonblank = np.flatnonzero(full)
            wrong = nonblank[full[nonblank] != C]
            if wrong.size:
                k = int(wrong[0])
                return frame + int(np.count_nonzero(full[:k])), line + k, int(full[k])
            frame += nonblank.size
            line += per_line.size
            count = int(starts.size - np.searchsorted(starts, ends[-1]))
        else:
            count += int(starts.size)
        prev_ws = bool(ws[-1]) if ws.size else prev_ws
    if count and count != C:
        return frame, line, count
    return None


def read_bvh(path: str | os.PathLike) -> BVHData:
    """Reads and parses a BVH file (see `parse_bvh`)."""
    path = os.fspath(path)
    return parse_bvh(fileio.read_bytes(path), name=path)


# --- SMPL-24 writer ---------------------------------------------------------------------------

_SMPL_END_SITES = {  # leaf joint -> End Site offset (m), pointing along the segment
    "head": (0.0, 0.10, 0.0),
    "left_hand": (0.08, 0.0, 0.0),
    "right_hand": (-0.08, 0.0, 0.0),
    "left_foot": (0.0, 0.0, 0.05),
    "right_foot": (0.0, 0.0, 0.05),
}


def write_smpl_bvh(motion, path: str | os.PathLike, *, order: str = "ZXY") -> None:
    """Writes a `Motion` as a BVH of the SMPL-24 skeleton (neutral offsets, centimetres).

    The rest pose is the SMPL T-pose (Y up, facing +Z); joint names are `smpl.JOINT_NAMES`,
    so `retarget` reads it back with skeleton `smpl` (or `auto`). The root carries the six
    channels Xposition Yposition Zposition + rotations, its OFFSET is zero and its position
    channels hold the absolute pelvis position (offsets[0] + trans), as Blender expects.
    """
    rot = np.asarray(motion.rot, np.float64)
    T = rot.shape[0]
    offsets = np.asarray(smpl.OFFSETS, np.float64) * 100.0
    parents = smpl.PARENTS
    names = smpl.JOINT_NAMES
    trans = np.zeros((T, 3)) if motion.trans is None else np.asarray(motion.trans, np.float64)
    root_pos = (offsets[0] + trans * 100.0)
    rot_names = " ".join(f"{a}rotation" for a in order)
    children = {j: [c for c, p in enumerate(parents) if p == j] for j in range(len(names))}
    lines = ["HIERARCHY"]

    def emit(j, depth):
        ind = "\t" * depth
        if parents[j] < 0:
            lines.append(f"{ind}ROOT {names[j]}")
            lines.append(f"{ind}{{")
            lines.append(f"{ind}\tOFFSET 0.000000 0.000000 0.000000")
            lines.append(f"{ind}\tCHANNELS 6 Xposition Yposition Zposition {rot_names}")
        else:
            o = offsets[j]
            lines.append(f"{ind}JOINT {names[j]}")
            lines.append(f"{ind}{{")
            lines.append(f"{ind}\tOFFSET {o[0]:.6f} {o[1]:.6f} {o[2]:.6f}")
            lines.append(f"{ind}\tCHANNELS 3 {rot_names}")
        if children[j]:
            for c in children[j]:
                emit(c, depth + 1)
        else:
            e = np.asarray(_SMPL_END_SITES.get(names[j], (0.0, 0.05, 0.0))) * 100.0
            lines.extend([f"{ind}\tEnd Site", f"{ind}\t{{",
                      f"{ind}\t\tOFFSET {e[0]:.6f} {e[1]:.6f} {e[2]:.6f}", f"{ind}\t}}"])
        lines.append(f"{ind}}}")

    emit(0, 0)
    fps = float(motion.fps)
    lines += ["MOTION", f"Frames: {T}", f"Frame Time: {1.0 / fps:.8f}"]
    # Joints in DFS (file) order: emit() walked children in index order.
    order_idx: list[int] = []

    def walk(j):
        order_idx.append(j)
        for c in children[j]:
            walk(c)

    walk(0)
    eul = np.rad2deg(rotations_np.matrix_to_euler(rot[:, order_idx], order))  # (T, J, 3)
    frame = np.concatenate([root_pos, eul.reshape(T, -1)], axis=1)
    body = "\n".join(" ".join(f"{v:.6f}" for v in row) for row in frame)
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n" + body + "\n")


# --- any skeleton -----------------------------------------------------------------------------


def format_bvh(data: BVHData, precision: int = 6) -> str:
    """`data` (any skeleton, e.g. an ASF/AMC read by `imupose.io.asf_amc`) as BVH text; `parse_bvh` reads it back
    to the same skeleton and values (to `precision` decimals)."""
    sk = data.skeleton
    kids = {j: sk.children(j) for j in range(len(sk.names))}
    lines = ["HIERARCHY"]
    order: list[int] = []

    def vec(v):
        return " ".join(f"{x:.{precision}f}" for x in v)

    def emit(j, depth):
        order.append(j)
        ind = "\t" * depth
        lines.append(f"{ind}{'ROOT' if sk.parents[j] < 0 else 'JOINT'} {sk.names[j]}")
        lines.append(f"{ind}{{")
        lines.append(f"{ind}\tOFFSET {vec(sk.offsets[j])}")
        lines.append(f"{ind}\tCHANNELS {len(sk.channels[j])}" + "".join(f" {c}" for c in sk.channels[j]))
        for c in kids[j]:
            emit(c, depth + 1)
        if sk.has_end_site[j]:
            lines.extend([f"{ind}\tEnd Site", f"{ind}\t{{", f"{ind}\t\tOFFSET {vec(sk.end_sites[j])}", f"{ind}\t}}"])
        lines.append(f"{ind}}}")

    emit(0, 0)
    if order != list(range(len(sk.names))):
        raise ValueError("format_bvh: joints must be in depth-first order (as parse_bvh returns them)")
    lines += ["MOTION", f"Frames: {data.num_frames}", f"Frame Time: {data.frame_time:.8f}"]
    lines += [" ".join(f"{v:.{precision}f}" for v in row) for row in data.values]
    return "\n".join(lines) + "\n"
