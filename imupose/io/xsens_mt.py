"""Xsens MT text exports (MT Manager "Export ASCII"): one file per sensor with raw Acc/Gyr/Mag columns.

Layout: `//` comment lines (e.g. `// Sample rate: 120.0Hz`, `// DeviceId: 00B4...`), then a header row and one
row per sample, separated by tabs (also `,` or `;`). Recognised columns: PacketCounter/Counter,
Acc_X/Y/Z (m/s^2, sensor axes, gravity included), Gyr_X/Y/Z (rad/s), Mag_X/Y/Z (a.u.), and when exported
Quat_q0..q3 (wxyz, R_earth_sensor); other columns (SampleTimeFine, Mat, Euler, FreeAcc, GPS, ...) are
ignored. Without orientation columns, orientations are fused from Acc/Gyr(/Mag) with `imupose.io.fusion` (VQF).
A recording of several sensors is several files; which file is which body position comes from a sensor map
(file stem or DeviceId -> position), e.g. `--sensor-map walking_xsens_lowerLeg=right_lower_leg`.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import re
import warnings
from typing import NamedTuple

import numpy as np

from imupose.io import sensormap
from imupose.core.errors import InputError
from imupose.io import fusion as _fusion
from imupose.io import recording


class XsensMT(NamedTuple):
    """One sensor's samples. acc/gyr/mag: (T, 3) or None; quat: (T, 4) wxyz or None; counter: (T,) or None."""

    label: str
    device_id: str
    fps: float | None
    counter: np.ndarray | None
    acc: np.ndarray | None
    gyr: np.ndarray | None
    mag: np.ndarray | None
    quat: np.ndarray | None


def read_xsens_mt(path) -> XsensMT:
    """Parses one MT text export.

    Raises:
      InputError: no header, non-numeric values, ragged rows, no Acc/Gyr and no orientation columns.
    """
    where = str(path)
    try:
        text = pathlib.Path(path).read_text(encoding="utf-8", errors="strict")
    except UnicodeDecodeError:
        try:
            text = pathlib.Path(path).read_text(encoding="latin-1")
        except OSError as e:
            raise InputError(f"{where}: cannot read ({e})") from None
    fps = None
    device = ""
    lines = text.splitlines()
    body_start = None
    for k, line in enumerate(lines):
        s = line.strip()
        if not s:
            continue
        if s.startswith("//"):
            m = re.search(r"sample\s*rate\s*:\s*([0-9.eE+-]+)", s, re.IGNORECASE)
            if m:
                try:
                    fps = float(m.group(1))
                except ValueError:
                    raise InputError(f"{where}: bad sample rate in {s!r}") from None
            m = re.search(r"device\s*id\s*:\s*(\S+)", s, re.IGNORECASE)
            if m:
                device = m.group(1)
            continue
        body_start = k
        break
    if body_start is None:
        raise InputError(f"{where}: no header row (not an Xsens MT text export)")
    header_line = lines[body_start]
    delim = "\t" if "\t" in header_line else (";" if ";" in header_line else ",")
    header = [h.strip() for h in header_line.split(delim)]
    while header and not header[-1]:
        header.pop()
    col = {h.lower(): i for i, h in enumerate(header)}
    rows = []
    for k, line in enumerate(lines[body_start + 1:], start=body_start + 2):
        if not line.strip() or line.lstrip().startswith("//"):
            continue
        cells = [c.strip() for c in line.split(delim)]
        while len(cells) > len(header) and not cells[-1]:
            cells.pop()
        if len(cells) != len(header):
            raise InputError(f"{where}: line {k} has {len(cells)} columns, the header has {len(header)}")
        try:
            rows.append([float(c) if c else np.nan for c in cells])
        except ValueError:
            raise InputError(f"{where}: line {k}: non-numeric value") from None
    if not rows:
        raise InputError(f"{where}: header but no samples")
    table = np.array(rows, np.float64)

    def get(names):
        keys = [n.lower() for n in names]
        if all(k in col for k in keys):
            return table[:, [col[k] for k in keys]]
        return None

    counter = next((table[:, col[k]] for k in ("packetcounter", "counter") if k in col), None)
    acc = get(["Acc_X", "Acc_Y", "Acc_Z"])
    gyr = get(["Gyr_X", "Gyr_Y", "Gyr_Z"])
    mag = get(["Mag_X", "Mag_Y", "Mag_Z"])
    quat = get(["Quat_q0", "Quat_q1", "Quat_q2", "Quat_q3"])
    if quat is None and (acc is None or gyr is None):
        raise InputError(f"{where}: needs Acc_X..Z and Gyr_X..Z (or Quat_q0..q3) columns; has {header}")
    for name, v in (("Acc", acc), ("Gyr", gyr), ("Mag", mag), ("Quat", quat)):
        if v is not None and not np.all(np.isfinite(v)):
            bad = int(np.nonzero(~np.isfinite(v).all(1))[0][0])
            raise InputError(f"{where}: missing or non-finite {name} value in sample {bad}")
    return XsensMT(label=pathlib.Path(path).stem, device_id=device, fps=fps, counter=counter, acc=acc, gyr=gyr,
                   mag=mag, quat=quat)


def _looks_like_mt(path) -> bool:
    try:
        with open(path, "rb") as f:
            head = f.read(8192)
    except OSError:
        return False
    return b"Acc_X" in head or b"Quat_q0" in head


def _expand(paths) -> list[str]:
    out = []
    for p in ([paths] if isinstance(paths, (str, os.PathLike)) else paths):
        p = str(p)
        if os.path.isdir(p):
            files = sorted(str(f) for f in pathlib.Path(p).glob("*.txt") if _looks_like_mt(f))
            if not files:
                raise InputError(f"{p}: no .txt Xsens exports in this folder")
            out += files
        else:
            out.append(p)
    return out


def _unwrap(counter: np.ndarray) -> np.ndarray:
    c = counter.astype(np.int64)
    d = np.diff(c)
    d = np.where(d < -32768, d + 65536, d)  # 16-bit packet counters wrap
    return np.concatenate([c[:1], c[0] + np.cumsum(d)])


def read_xsens_recording(paths, sensor_map: dict | None = None, fps: float | None = None,
                         fusion: str = "auto") -> recording.Recording:
    """Reads MT text exports of up to six sensors into a raw (calibrated=False) `Recording`.

    Args:
      paths: a file, a folder of .txt exports, or a list of files.
      sensor_map: {file stem or DeviceId (lower case): position}; without one, file stems that are position
        names/aliases (e.g. pelvis.txt, LeftForeArm.txt) are used.
      fps: sample rate, when the files' `// Sample rate:` line is missing or wrong.
      fusion: "auto" | "9d" | "6d" for files without orientation columns (see `imupose.io.fusion`).

    Raises:
      InputError: unreadable files, no usable position, differing sample rates, missing fps.
    """
    files = _expand(paths)
    data = [read_xsens_mt(f) for f in files]
    where = files[0] if len(files) == 1 else os.path.dirname(files[0]) or files[0]
    labels = [d.label for d in data]
    if sensor_map:
        ids = {d.device_id.lower(): d.label.lower() for d in data if d.device_id}
        sensor_map = {ids.get(k, k): v for k, v in sensor_map.items()}
    slots = sensormap.assign(labels, sensor_map, where=where)
    if all(s is None for s in slots):
        raise InputError(f"{where}: cannot tell which body position the files {labels} are; pass --sensor-map "
                         f"FILESTEM=POSITION,... (positions: {', '.join(recording.SENSOR_NAMES)})")
    used = [data[s] for s in slots if s is not None]
    rates = {d.fps for d in used if d.fps is not None}
    if fps is None:
        if not rates:
            raise InputError(f"{where}: no '// Sample rate:' line; pass the frame rate (fps)")
        if len(rates) > 1:
            raise InputError(f"{where}: files have different sample rates {sorted(rates)}")
        fps = rates.pop()
    # Align on the packet counter when every file has one, else on the first sample.
    starts = [0] * len(used)
    if all(d.counter is not None for d in used):
        cs = [_unwrap(d.counter) for d in used]
        for d, c in zip(used, cs):
            if np.any(np.diff(c) != 1):
                warnings.warn(f"{d.label}: {int(np.sum(np.diff(c) - 1))} samples missing (packet counter "
                              f"gaps); treating the data as contiguous", stacklevel=2)
        first = max(int(c[0]) for c in cs)
        starts = [int(np.clip(first - c[0], 0, len(c) - 1)) for c in cs]
    n = min(len(d.acc if d.acc is not None else d.quat) - s for d, s in zip(used, starts))
    lengths = {len(d.acc if d.acc is not None else d.quat) for d in used}
    if len(lengths) > 1:
        warnings.warn(f"{where}: files differ in length {sorted(lengths)}; using the {n} common samples",
                      stacklevel=2)
    present = np.array([s is not None for s in slots])
    recording.warn_missing(present, where)
    t = n
    ori = np.tile(np.eye(3), (t, 6, 1, 1))
    has = {k: all(getattr(d, k) is not None for d in used) for k in ("acc", "gyr", "mag")}
    acc = np.zeros((t, 6, 3)) if has["acc"] else None
    gyr = np.zeros((t, 6, 3)) if has["gyr"] else None
    mag = np.zeros((t, 6, 3)) if has["mag"] else None
    need_fusion = []
    k = 0
    for j, s in enumerate(slots):
        if s is None:
            continue
        d, st = used[k], starts[k]
        k += 1
        sl = slice(st, st + n)
        if acc is not None:
            acc[:, j] = d.acc[sl]
        if gyr is not None:
            gyr[:, j] = d.gyr[sl]
        if mag is not None:
            mag[:, j] = d.mag[sl]
        if d.quat is not None:
            ori[:, j] = recording.quats_to_matrices(d.quat[sl], f"{files[s]}")
        else:
            need_fusion.append(j)
    rec = recording.Recording(ori=recording.fill_missing(ori, present), fps=fps, acc=acc, gyro=gyr, mag=mag,
                              calibrated=False, present=present, name=os.path.basename(str(where)),
                              source_ids=tuple(labels[s] if s is not None else "" for s in slots),
                              acc_frame="sensor")
    if need_fusion:
        fused = _fusion.fuse_recording(rec, mode=fusion)
        ori = np.array(rec.ori)
        ori[:, need_fusion] = fused.ori[:, need_fusion]
        rec = dataclasses.replace(rec, ori=recording.fill_missing(ori, present))
    return rec
