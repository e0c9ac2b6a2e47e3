"""Xsens MVNX (XML) reader: sensor orientations, free accelerations, magnetic field, segment orientations.

MVNX v4 (MVN 2018+): `<subject frameRate=.. segmentCount=.. configuration=..>` holds `<segments>` (23 labels),
`<sensors>` (one `<sensor label=..>` per IMU, e.g. 11 for the UpperBody configuration: no legs) and `<frames>`;
frames of type "normal" carry, per frame, `orientation` (4 x segments, quaternions wxyz, R_global_segment),
`sensorOrientation` (4 x sensors, wxyz, R_global_sensor), `sensorFreeAcceleration` (3 x sensors, m/s^2 in the
global frame, gravity removed) and `sensorMagneticField` (3 x sensors, sensor frame, a.u.). The Xsens global frame
is Z up, X forward, Y left; segment frames coincide with it in MVN's T-pose (checked on the shared file's
"identity" frame: arms along +-Y, facing +X). `XSENS_TO_SMPL` maps it to the SMPL frame (Y up, the body facing +Z,
left = +X): v_smpl = P v_xsens, R_smpl = P R_xsens P^T.

Two readings of one file (`source=`):
  "segments" (default): MVN's own calibrated segment orientations of LeftForeArm, RightForeArm, LeftLowerLeg,
    RightLowerLeg, Head, Pelvis in the SMPL frame, calibrated=True -- ready for the model.
  "sensors": the raw sensor orientations R_global_sensor (all sensors share MVN's global frame), calibrated=False,
    for `imupose calibrate`; acc is free acceleration in that frame (acc_frame "inertial"), mag in sensor axes.
Positions without a sensor (legs in UpperBody) are reported by a warning and `Recording.present`.
"""

from __future__ import annotations

import io
import os
import re
import warnings
import xml.etree.ElementTree as ET

import defusedxml
import defusedxml.ElementTree as DET

import numpy as np

from imupose.core.errors import InputError
from imupose.io import recording

XSENS_TO_SMPL = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])

# MVN segment label for each of our six positions (also the sensor label in MVN full-body/upper-body setups).
MVN_LABELS = ("LeftForeArm", "RightForeArm", "LeftLowerLeg", "RightLowerLeg", "Head", "Pelvis")

_FRAME_FIELDS = ("orientation", "sensorOrientation", "sensorFreeAcceleration", "sensorMagneticField")


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _floats(text: str | None, n: int, where: str, what: str) -> np.ndarray:
    try:
        v = np.array((text or "").split(), dtype=np.float64)
    except ValueError:
        raise InputError(f"{where}: non-numeric value in {what}") from None
    if v.size != n:
        raise InputError(f"{where}: {what} has {v.size} values, expected {n}")
    return v


def _int_attr(el, key: str, where: str, default=None):
    v = el.get(key)
    if v is None:
        if default is not None:
            return default
        raise InputError(f"{where}: <{_local(el.tag)}> lacks the {key!r} attribute")
    try:
        return int(v)
    except ValueError:
        raise InputError(f"{where}: <{_local(el.tag)} {key}={v!r}> is not an integer") from None


MAX_ATTRIBUTES = 256  # attributes of one XML element (MVNX elements have under 10; expat slows down past 10^5)


def _most_attributes(data: bytes) -> int:
    """An upper bound on the attributes of any one element: the most '=' between two '<' (every attribute has
    one, and a '<' cannot appear inside an attribute value). Counted before parsing, since expat reads all of an
    element's attributes before any handler could count them. Counted on bytes for UTF-8 and single-byte
    encodings (their bytes below 0x80 are ASCII characters), on 16-bit code units for UTF-16."""
    if data[:2] in (b"\xff\xfe", b"<\x00"):
        b = np.frombuffer(data[: len(data) // 2 * 2], "<u2")
    elif data[:2] in (b"\xfe\xff", b"\x00<"):
        b = np.frombuffer(data[: len(data) // 2 * 2], ">u2")
    else:
        b = np.frombuffer(data, np.uint8)
    eq = np.flatnonzero(b == ord("="))
    if eq.size <= MAX_ATTRIBUTES:
        return int(eq.size)
    lt = np.flatnonzero(b == ord("<"))
    return int(np.bincount(np.searchsorted(lt, eq)).max())


def parse_mvnx(source) -> dict:
    """Parses an MVNX file into arrays (no mapping to positions).

    Args:
      source: path or bytes.

    Returns:
      dict with fps (float), configuration (str), segment_labels, sensor_labels (lists of str),
      times (F,) seconds or None, segment_quat (F, S, 4), sensor_quat (F, N, 4) or None, sensor_free_acc
      (F, N, 3) or None, sensor_mag (F, N, 3) or None.

    Raises:
      InputError: not XML, not MVNX, entity declarations, missing or inconsistent fields.
    """
    where = "mvnx data" if isinstance(source, (bytes, bytearray)) else str(source)
    if isinstance(source, (bytes, bytearray)):
        data = bytes(source)
    else:
        with open(source, "rb") as f:
            data = f.read()
    if not data.strip():
        raise InputError(f"{where}: empty file")
    attrs = _most_attributes(data)
    if attrs > MAX_ATTRIBUTES:
        raise InputError(f"{where}: an XML element has about {attrs} attributes, over the limit of {MAX_ATTRIBUTES} "
                         f"(MVNX elements have a few; crafted or corrupt file)")
    subject = None
    segments: list[str] = []
    sensors: list[str] = []
    frames: dict[str, list] = {k: [] for k in _FRAME_FIELDS}
    times: list[float] = []
    has_time = True
    root_tag = None
    n_seg = n_sens = None
    path: list[str] = []
    try:
        # defusedxml refuses DTDs, entity declarations and external references in any encoding (a byte search
        # for "<!ENTITY" misses UTF-16); MVNX needs none of them.
        for event, el in DET.iterparse(io.BytesIO(data), events=("start", "end"), forbid_dtd=True):
            tag = _local(el.tag)
            if event == "start":
                path.append(tag)
                if root_tag is None:
                    root_tag = tag
                    if tag != "mvnx":
                        raise InputError(f"{where}: not an MVNX file (root element <{tag}>)")
                continue
            path.pop()
            parent = path[-1] if path else None
            if tag == "segment" and parent == "segments":
                segments.append(el.get("label") or "")
            elif tag == "sensor" and parent == "sensors":
                sensors.append(el.get("label") or "")
            elif tag == "frame" and parent == "frames":
                if el.get("type", "normal") == "normal":
                    if n_seg is None:
                        n_seg, n_sens = len(segments), len(sensors)
                        if n_seg == 0:
                            raise InputError(f"{where}: no <segment> definitions before the frames")
                    k = len(times)
                    fw = f"{where}: frame {k}"
                    t = el.get("time")
                    if t is None:
                        has_time = False
                    else:
                        try:
                            times.append(float(t) / 1000.0)
                        except ValueError:
                            raise InputError(f"{fw}: time={t!r} is not a number") from None
                    if t is None:
                        times.append(float("nan"))
                    kids = {_local(c.tag): c.text for c in el}
                    if "orientation" not in kids:
                        raise InputError(f"{fw}: no <orientation> (segment orientations)")
                    frames["orientation"].append(_floats(kids["orientation"], 4 * n_seg, fw, "orientation"))
                    for key, width in (("sensorOrientation", 4), ("sensorFreeAcceleration", 3),
                                       ("sensorMagneticField", 3)):
                        if key in kids and n_sens:
                            frames[key].append(_floats(kids[key], width * n_sens, fw, key))
                el.clear()
            elif tag == "subject":
                subject = dict(el.attrib)
                el.clear()
    except ET.ParseError as e:
        raise InputError(f"{where}: not valid XML ({e})") from None
    except defusedxml.DefusedXmlException as e:
        raise InputError(f"{where}: XML DTDs and entity declarations are not allowed in MVNX files ({e})") from None
    except LookupError as e:  # an unknown encoding in the XML declaration
        raise InputError(f"{where}: not readable XML ({e})") from None
    except ValueError as e:  # expat: "multi-byte encodings are not supported" (shift_jis, euc-jp, gbk, big5, ...)
        if "encoding" not in str(e):
            raise
        m = re.match(rb"""\s*<\?xml[^>]*?encoding\s*=\s*["']([A-Za-z0-9._-]{1,40})["']""", data[:400])
        enc = m.group(1).decode("ascii") if m else "of this file"
        raise InputError(f"{where}: the XML encoding {enc} is not supported (multi-byte encodings other than "
                         f"UTF-8 and UTF-16 cannot be read); save the file as UTF-8") from None
    except RecursionError:
        raise InputError(f"{where}: XML nested too deeply") from None
    if root_tag is None:
        raise InputError(f"{where}: not an MVNX file")
    if subject is None:
        raise InputError(f"{where}: no <subject> element")
    nf = len(times)
    if nf == 0:
        raise InputError(f"{where}: no frames of type 'normal'")
    try:
        fps = float(subject.get("frameRate", "nan"))
    except ValueError:
        raise InputError(f"{where}: frameRate={subject.get('frameRate')!r} is not a number") from None
    out = {"fps": fps, "configuration": subject.get("configuration", ""), "segment_labels": segments,
           "sensor_labels": sensors, "times": np.array(times) if has_time else None}
    out["segment_quat"] = np.stack(frames["orientation"]).reshape(nf, n_seg, 4)
    for key, name, width in (("sensorOrientation", "sensor_quat", 4), ("sensorFreeAcceleration",
                             "sensor_free_acc", 3), ("sensorMagneticField", "sensor_mag", 3)):
        rows = frames[key]
        if rows and len(rows) != nf:
            raise InputError(f"{where}: {key} in {len(rows)} of {nf} frames")
        out[name] = np.stack(rows).reshape(nf, n_sens, width) if rows else None
    return out


def _to_smpl_rot(R: np.ndarray) -> np.ndarray:
    return XSENS_TO_SMPL @ R @ XSENS_TO_SMPL.T


def read_mvnx(path, sensor_map: dict | None = None, fps: float | None = None,
              source: str = "segments") -> recording.Recording:
    """Reads an MVNX file into a `Recording` (see the module docstring for the two `source`s).

    Args:
      path: .mvnx file.
      sensor_map: {MVN label (lower case): position} (from `sensormap.parse_sensor_map`); default `MVN_LABELS`.
      fps: overrides the file's frameRate.
      source: "segments" (calibrated, SMPL frame) or "sensors" (raw, for calibration).

    Raises:
      InputError: see `parse_mvnx`; unknown source; no usable position.
    """
    where = str(path)
    if source not in ("segments", "sensors"):
        raise InputError(f"{where}: source must be 'segments' or 'sensors', got {source!r}")
    d = parse_mvnx(path)
    seg_labels, sens_labels = d["segment_labels"], d["sensor_labels"]
    mapping = sensor_map or {lab.lower(): pos for lab, pos in zip(MVN_LABELS, recording.SENSOR_NAMES)}
    if sensor_map:
        unknown = [k for k in sensor_map if k not in [s.lower() for s in sens_labels + seg_labels]]
        if unknown:
            raise InputError(f"{where}: sensor map names {unknown}, not among the sensors {sens_labels}")
    # The <sensors> list decides which positions are measured (segments exist for all 23 in every config).
    sens_keys = [s.lower() for s in sens_labels]
    slots_sens = [sens_keys.index(k) if k in sens_keys else None
                  for k in ({v: k for k, v in mapping.items()}.get(p) for p in recording.SENSOR_NAMES)]
    present = np.array([s is not None for s in slots_sens])
    nf = d["segment_quat"].shape[0]
    if source == "sensors":
        if d["sensor_quat"] is None:
            raise InputError(f"{where}: no sensorOrientation data (export sensor data from MVN)")
        if not present.any():
            raise InputError(f"{where}: none of the sensors {sens_labels} maps to "
                             f"{', '.join(recording.SENSOR_NAMES)}; pass --sensor-map")
        ori = np.tile(np.eye(3), (nf, 6, 1, 1))
        acc = np.zeros((nf, 6, 3)) if d["sensor_free_acc"] is not None else None
        mag = np.zeros((nf, 6, 3)) if d["sensor_mag"] is not None else None
        for j, i in enumerate(slots_sens):
            if i is None:
                continue
            ori[:, j] = recording.quats_to_matrices(d["sensor_quat"][:, i], f"{where} sensor {sens_labels[i]}")
            if acc is not None:
                acc[:, j] = d["sensor_free_acc"][:, i]
            if mag is not None:
                mag[:, j] = d["sensor_mag"][:, i]
        calibrated, acc_frame = False, "inertial"
    else:
        seg_keys = [s.lower() for s in seg_labels]
        inv = {v: k for k, v in mapping.items()}
        ori = np.tile(np.eye(3), (nf, 6, 1, 1))
        for j, pos in enumerate(recording.SENSOR_NAMES):
            lab = inv.get(pos)
            if lab is None or lab not in seg_keys:
                present[j] = False
                continue
            i = seg_keys.index(lab)
            ori[:, j] = _to_smpl_rot(recording.quats_to_matrices(d["segment_quat"][:, i],
                                                                 f"{where} segment {seg_labels[i]}"))
        if not sens_labels:
            present[:] = [inv.get(p) in seg_keys for p in recording.SENSOR_NAMES]
        if not present.any():
            raise InputError(f"{where}: none of {', '.join(recording.SENSOR_NAMES)} found among the segments")
        acc = None
        if d["sensor_free_acc"] is not None:
            acc = np.zeros((nf, 6, 3))
            for j, i in enumerate(slots_sens):
                if i is not None:
                    acc[:, j] = d["sensor_free_acc"][:, i] @ XSENS_TO_SMPL.T
        mag, calibrated, acc_frame = None, True, "world"
    recording.warn_missing(present, f"{where} ({d['configuration'] or 'MVNX'} configuration)")
    ori = recording.fill_missing(ori, present)
    ts = d["times"]
    if ts is not None and nf > 1 and not np.all(np.diff(ts) > 0):
        warnings.warn(f"{where}: frame times are not strictly increasing; ignoring them", stacklevel=2)
        ts = None
    ids = tuple(sens_labels[i] if i is not None else "" for i in slots_sens)
    return recording.Recording(ori=ori, fps=fps if fps is not None else d["fps"], acc=acc, mag=mag,
                               timestamps=ts, calibrated=calibrated, present=present, source_ids=ids,
                               name=os.path.basename(where), acc_frame=acc_frame)
