"""ASF skeleton + AMC motion (Acclaim; CMU's native format) read as a `bvh.BVHData`, so retargeting, detection and the
self-check treat it like any BVH.

The ASF gives each bone a `direction` and `length` (in the world at rest), an `axis` (the orientation C of the
bone's own frame, Euler angles in the given order, in `:units angle`) and its `dof`; the AMC gives per frame the
root's `order` channels and each bone's dof values (`:DEGREES` or `:RADIANS`). The world rotation of a bone relative
to rest is Delta_b = Delta_parent C_b M_b C_b^-1 (M_b the AMC rotation, composed in dof order). As a BVH: one joint per
bone at the bone's start, oriented C_b at rest, with local rotation L_b = C_parent^T C_b M_b and OFFSET C_parent^T
(length_parent direction_parent); the root is C_root M_root at the AMC position. Lengths become centimetres:
`:units length L` means 1/L inch (CMU: 0.45). An AMC does not store its frame rate: `AMC_FPS` (120, CMU's rate).

How an AMC finds its ASF (`asf_for`): beside it, `<subject>.asf` where the subject is the AMC's name up to the first
"_" (CMU: 11_01.amc -> 11.asf), else the only .asf in that folder.
"""

from __future__ import annotations

import os
import posixpath

import numpy as np

from imupose.core import errors, fileio
from imupose.geometry import rotations_np
from imupose.io import bvh

AMC_FPS = 120.0
_AXES = "XYZ"


def _err(name: str, msg: str) -> errors.InputError:
    return errors.InputError(f"{name}: {msg}")


def _text(data, name) -> str:
    if isinstance(data, str):
        return data
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def _floats(tokens, name, what) -> list[float]:
    try:
        out = [float(t) for t in tokens]
    except ValueError:
        raise _err(name, f"malformed ASF: expected numbers for {what}, got {' '.join(tokens)!r}") from None
    if not all(np.isfinite(out)):
        raise _err(name, f"malformed ASF: non-finite {what}")
    return out


def _euler(angles_rad, order: str) -> np.ndarray:
    """Rotations applied in `order` (first listed first, about the fixed axes): R = R_last ... R_first."""
    a = np.asarray(angles_rad, np.float64)
    return rotations_np.euler_to_matrix(a[..., ::-1], order[::-1])


class ASF:
    """A parsed ASF file: bones (name -> dict), the hierarchy, units."""

    def __init__(self, text: str, name: str):
        self.name = name
        self.length = 1.0
        self.deg = True
        self.root_order = ["TX", "TY", "TZ", "RX", "RY", "RZ"]
        self.root_axis = "XYZ"
        self.root_position = np.zeros(3)
        self.root_orientation = np.zeros(3)
        self.bones: dict[str, dict] = {}
        self.children: dict[str, list[str]] = {}
        section = None
        bone = None
        in_hier = False
        lines = [ln.split("#", 1)[0].strip() for ln in text.splitlines()]
        k = 0
        while k < len(lines):
            ln = lines[k]
            k += 1
            if not ln:
                continue
            if ln.startswith(":"):
                parts = ln.split()
                section = parts[0][1:].lower()
                in_hier = False
                continue
            tok = ln.split()
            key = tok[0].lower()
            if section == "units":
                if key == "length" and len(tok) > 1:
                    self.length = _floats(tok[1:2], name, "units length")[0]
                    if not self.length > 0:
                        raise _err(name, "malformed ASF: units length must be positive")
                elif key == "angle" and len(tok) > 1:
                    self.deg = tok[1].lower().startswith("deg")
            elif section == "root":
                if key == "order":
                    self.root_order = [t.upper() for t in tok[1:]]
                elif key == "axis" and len(tok) > 1:
                    self.root_axis = tok[1].upper()
                elif key == "position":
                    self.root_position = np.array(_floats(tok[1:4], name, "root position"))
                elif key == "orientation":
                    self.root_orientation = np.array(_floats(tok[1:4], name, "root orientation"))
            elif section == "bonedata":
                if key == "begin":
                    bone = {"dof": [], "direction": np.zeros(3), "length": 0.0, "axis": np.zeros(3), "order": "XYZ"}
                elif key == "end" and bone is not None:
                    if "name" not in bone:
                        raise _err(name, "malformed ASF: a bone without a name")
                    if bone["name"] in self.bones or bone["name"] == "root":
                        raise _err(name, f"malformed ASF: duplicate bone {bone['name']!r}")
                    self.bones[bone["name"]] = bone
                    bone = None
                elif bone is not None:
                    if key == "name" and len(tok) > 1:
                        bone["name"] = tok[1]
                    elif key == "direction":
                        bone["direction"] = np.array(_floats(tok[1:4], name, "direction"))
                    elif key == "length":
                        bone["length"] = _floats(tok[1:2], name, "length")[0]
                    elif key == "axis":
                        bone["axis"] = np.array(_floats(tok[1:4], name, "axis"))
                        bone["order"] = tok[4].upper() if len(tok) > 4 else "XYZ"
                    elif key == "dof":
                        bone["dof"] = [t.lower() for t in tok[1:]]
            elif section == "hierarchy":
                if key == "begin":
                    in_hier = True
                elif key == "end":
                    in_hier = False
                elif in_hier:
                    self.children.setdefault(tok[0], []).extend(tok[1:])
        for order in [self.root_axis] + [b["order"] for b in self.bones.values()]:
            if sorted(order) != list(_AXES):
                raise _err(name, f"malformed ASF: axis order {order!r} (needs X, Y and Z once each)")
        for b in self.bones.values():
            for d in b["dof"]:
                if d not in ("rx", "ry", "rz", "tx", "ty", "tz", "l"):
                    raise _err(name, f"malformed ASF: unknown dof {d!r} of bone {b['name']!r}")
        known = set(self.bones) | {"root"}
        for p, cs in self.children.items():
            for n in [p] + cs:
                if n not in known:
                    raise _err(name, f"malformed ASF: hierarchy names unknown bone {n!r}")
        if not self.bones:
            raise _err(name, "malformed ASF: no bones (no :bonedata section?)")

    def order(self) -> list[str]:
        """Bone names, parents before children (depth first from the root)."""
        out, seen = [], set()
        stack = list(reversed(self.children.get("root", [])))
        while stack:
            n = stack.pop()
            if n in seen:
                raise _err(self.name, f"malformed ASF: bone {n!r} appears twice in the hierarchy")
            seen.add(n)
            out.append(n)
            stack.extend(reversed(self.children.get(n, [])))
        return out

    def axis_matrix(self, bone: str) -> np.ndarray:
        if bone == "root":
            ang, order = self.root_orientation, self.root_axis
        else:
            ang, order = self.bones[bone]["axis"], self.bones[bone]["order"]
        return _euler(np.deg2rad(ang) if self.deg else ang, order)


def parse_asf_amc(asf_data, amc_data, name: str = "<amc>", asf_name: str = "<asf>",
                  fps: float = AMC_FPS) -> bvh.BVHData:
    """ASF + AMC bytes -> a `BVHData` (joints = "root" + the ASF bones, centimetres, ZXY Euler channels).

    Raises:
      InputError: malformed ASF or AMC, an AMC naming bones the ASF lacks, zero frames, non-finite values.
    """
    asf = ASF(_text(asf_data, asf_name), asf_name)
    bones = asf.order()
    names = ["root"] + bones
    parent = {c: p for p, cs in asf.children.items() for c in cs}
    index = {n: i for i, n in enumerate(names)}
    scale = 2.54 / asf.length  # cm per ASF length unit (1/L inch)
    C = {n: asf.axis_matrix(n) for n in names}
    vec = {n: (np.zeros(3) if n == "root" else asf.bones[n]["direction"] * asf.bones[n]["length"] * scale)
           for n in names}
    offsets = np.zeros((len(names), 3))
    parents = [-1]
    for n in bones:
        p = parent[n]
        parents.append(index[p])
        offsets[index[n]] = C[p].T @ vec[p]
    ends = np.zeros((len(names), 3))
    has_end = np.zeros(len(names), bool)
    for n in bones:
        if not asf.children.get(n):
            ends[index[n]] = C[n].T @ vec[n]
            has_end[index[n]] = True
    frames = _parse_amc(_text(amc_data, name), name, asf, set(bones))
    T = len(frames)
    amc_deg = frames.deg
    local = np.broadcast_to(np.eye(3), (T, len(names), 3, 3)).copy()
    root_pos = np.zeros((T, 3))
    rvals = np.asarray(frames.values["root"], np.float64)  # (T, k)
    rot_axes, rot_cols = [], []
    for i, ch in enumerate(asf.root_order):
        if ch.startswith("T") and len(ch) == 2 and ch[1] in _AXES:
            root_pos[:, _AXES.index(ch[1])] = rvals[:, i] * scale
        elif ch.startswith("R") and len(ch) == 2 and ch[1] in _AXES:
            rot_axes.append(ch[1])
            rot_cols.append(i)
        else:
            raise _err(asf_name, f"malformed ASF: unknown root order channel {ch!r}")
    M = _euler(_angles(rvals[:, rot_cols], amc_deg), "".join(rot_axes)) if rot_axes else np.eye(3)
    local[:, 0] = C["root"] @ M
    for n in bones:
        b = asf.bones[n]
        rd = [(k, d[1].upper()) for k, d in enumerate(b["dof"]) if d.startswith("r")]
        if rd and n in frames.values:
            v = np.asarray(frames.values[n], np.float64)
            M = _euler(_angles(v[:, [k for k, _ in rd]], amc_deg), "".join(a for _, a in rd))
        else:
            M = np.eye(3)
        local[:, index[n]] = C[parent[n]].T @ C[n] @ M
    eul = np.rad2deg(rotations_np.matrix_to_euler(local, "ZXY"))  # (T, J, 3)
    values = np.concatenate([root_pos, eul.reshape(T, -1)], axis=1)
    channels = [("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")]
    channels += [("Zrotation", "Xrotation", "Yrotation")] * len(bones)
    sk = bvh.BVHSkeleton(names=tuple(names), parents=tuple(parents), offsets=offsets, channels=tuple(channels),
                         end_sites=ends, has_end_site=has_end)
    if not np.all(np.isfinite(values)):
        raise _err(name, "NaN or infinite motion values")
    return bvh.BVHData(skeleton=sk, frame_time=1.0 / fps, values=values, name=name)


def _angles(v, deg: bool):
    return np.deg2rad(v) if deg else v


class _Frames:
    def __init__(self):
        self.values: dict[str, list] = {}
        self.deg = True
        self.count = 0

    def __len__(self):
        return self.count


def _parse_amc(text: str, name: str, asf: ASF, bones: set) -> _Frames:
    out = _Frames()
    width = {n: len(asf.bones[n]["dof"]) for n in bones}
    width["root"] = len(asf.root_order)
    current: dict | None = None
    frames: list[dict] = []
    for ln in text.splitlines():
        ln = ln.split("#", 1)[0].strip()
        if not ln:
            continue
        if ln.startswith(":"):
            low = ln.lower()
            if low.startswith(":radians"):
                out.deg = False
            elif low.startswith(":degrees"):
                out.deg = True
            continue
        tok = ln.split()
        if len(tok) == 1 and tok[0].isdigit():
            current = {}
            frames.append(current)
            continue
        if current is None:
            raise _err(name, f"malformed AMC: values before the first frame number ({tok[0]!r})")
        b = tok[0]
        if b not in width:
            raise _err(name, f"AMC bone {b!r} is not in the ASF skeleton {asf.name}")
        try:
            vals = [float(t) for t in tok[1:]]
        except ValueError:
            raise _err(name, f"malformed AMC: non-numeric value in {ln[:60]!r}") from None
        if len(vals) != width[b]:
            raise _err(name, f"malformed AMC: bone {b!r} has {len(vals)} values, the ASF gives it {width[b]} dof")
        current[b] = vals
    frames = [f for f in frames if f]
    if not frames:
        raise _err(name, "zero-length motion (no frames in the AMC)")
    for b, w in width.items():
        if w == 0:
            continue
        rows = []
        for i, f in enumerate(frames):
            if b not in f:
                if b == "root":
                    raise _err(name, f"malformed AMC: frame {i + 1} has no root values (truncated file?)")
                rows = None
                break
            rows.append(f[b])
        if rows is not None:
            out.values[b] = rows
        elif any(b in f for f in frames):
            raise _err(name, f"malformed AMC: bone {b!r} is missing from some frames (truncated file?)")
    if "root" not in out.values:
        out.values["root"] = [[0.0] * width["root"]] * len(frames)
    out.count = len(frames)
    return out


def asf_candidates(amc_name: str, asf_names) -> str | None:
    """The ASF (from `asf_names`, paths or member names) that `amc_name` uses: see the module doc."""
    folder = posixpath.dirname(amc_name.replace("\\", "/"))
    base = posixpath.basename(amc_name.replace("\\", "/"))
    subject = base.split("_", 1)[0].rsplit(".", 1)[0]
    same = [a for a in asf_names if posixpath.dirname(a.replace("\\", "/")) == folder]
    for a in same:
        if posixpath.basename(a.replace("\\", "/")).lower() == f"{subject.lower()}.asf":
            return a
    return same[0] if len(same) == 1 else None


def asf_for(amc_path: str) -> str:
    """The ASF file beside an AMC file on disk.

    Raises:
      InputError: none (or several, none named after the subject) found.
    """
    folder = os.path.dirname(os.path.abspath(amc_path))
    try:
        asfs = sorted(os.path.join(folder, f) for f in os.listdir(folder) if f.lower().endswith(".asf"))
    except OSError as e:
        raise _err(amc_path, f"cannot list its folder for the ASF skeleton ({e.strerror or e})") from None
    hit = asf_candidates(os.path.abspath(amc_path), asfs)
    if hit is None:
        subject = os.path.basename(amc_path).split("_", 1)[0].rsplit(".", 1)[0]
        raise _err(amc_path, f"no ASF skeleton for this AMC: put {subject}.asf beside it (found "
                             f"{len(asfs)} .asf file(s) there)")
    return hit


def read_asf_amc(amc_path, asf_path=None, fps: float = AMC_FPS) -> bvh.BVHData:
    """Reads an AMC file and its ASF (found with `asf_for` unless given)."""
    amc_path = os.fspath(amc_path)
    asf_path = os.fspath(asf_path) if asf_path is not None else asf_for(amc_path)
    return parse_asf_amc(fileio.read_bytes(asf_path), fileio.read_bytes(amc_path), name=amc_path, asf_name=asf_path,
                         fps=fps)
