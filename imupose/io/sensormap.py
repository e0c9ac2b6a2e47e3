"""Sensor names/IDs -> the six body positions, from `a=b,...` command-line text or a JSON file.

A map is `{device_label: position}` with positions from `core.smpl.SENSOR_NAMES` (left_forearm, right_forearm,
left_lower_leg, right_lower_leg, head, pelvis) or an alias in `ALIASES` (e.g. LeftForeArm, l_lowarm, root).
Either side may be the position: `00B41234=left_forearm` and `left_forearm=00B41234` mean the same.
A JSON file holds one object, e.g. `{"00B41234": "left_forearm", "00B41235": "pelvis"}`.
Device labels are matched case-insensitively.
"""

from __future__ import annotations

import os
import re

from imupose.core.smpl import SENSOR_NAMES
from imupose.core.errors import InputError
from imupose.core.fileio import read_json


ALIASES: dict[str, str] = {
    "left_forearm": "left_forearm", "leftforearm": "left_forearm", "l_forearm": "left_forearm",
    "lforearm": "left_forearm", "l_lowarm": "left_forearm", "left_lower_arm": "left_forearm",
    "leftlowerarm": "left_forearm", "left_wrist": "left_forearm", "lwrist": "left_forearm",
    "right_forearm": "right_forearm", "rightforearm": "right_forearm", "r_forearm": "right_forearm",
    "rforearm": "right_forearm", "r_lowarm": "right_forearm", "right_lower_arm": "right_forearm",
    "rightlowerarm": "right_forearm", "right_wrist": "right_forearm", "rwrist": "right_forearm",
    "left_lower_leg": "left_lower_leg", "leftlowerleg": "left_lower_leg", "l_lowleg": "left_lower_leg",
    "left_shank": "left_lower_leg", "lshank": "left_lower_leg", "left_knee": "left_lower_leg",
    "right_lower_leg": "right_lower_leg", "rightlowerleg": "right_lower_leg", "r_lowleg": "right_lower_leg",
    "right_shank": "right_lower_leg", "rshank": "right_lower_leg", "right_knee": "right_lower_leg",
    "head": "head", "pelvis": "pelvis", "root": "pelvis", "hips": "pelvis", "sacrum": "pelvis",
}


def _key(s: str) -> str:
    return re.sub(r"[\s\-]+", "_", str(s).strip().lower())


def position(name: str) -> str | None:
    """The canonical position for a name or alias, or None."""
    k = _key(name)
    return ALIASES.get(k) or ALIASES.get(k.replace("_", ""))


def parse_sensor_map(spec) -> dict[str, str]:
    """Parses a sensor map.

    Args:
      spec: a dict, `"dev1=left_forearm,dev2=pelvis"` text, or the path of a JSON file holding such a dict.

    Returns:
      {device label (lower case): position name}.

    Raises:
      InputError: unreadable file, bad syntax, unknown position, or a position/device assigned twice.
    """
    if isinstance(spec, dict):
        pairs = list(spec.items())
    else:
        text = str(spec).strip()
        if not text:
            raise InputError("--sensor-map: empty")
        if text.lower().endswith(".json") or (os.path.isfile(text) and "=" not in text):
            try:
                obj = read_json(text, "a JSON object")
            except InputError as e:
                raise InputError(f"--sensor-map: {e}") from None
            if not isinstance(obj, dict):
                raise InputError(f"--sensor-map: {text}: expected a JSON object {{device: position}}")
            pairs = list(obj.items())
        else:
            pairs = []
            for item in text.split(","):
                if not item.strip():
                    continue
                if "=" not in item:
                    raise InputError(f"--sensor-map: expected DEVICE=POSITION pairs, got {item.strip()!r}")
                a, b = item.split("=", 1)
                pairs.append((a.strip(), b.strip()))
    out: dict[str, str] = {}
    for a, b in pairs:
        if not isinstance(a, str) or not isinstance(b, str) or not a.strip() or not b.strip():
            raise InputError(f"--sensor-map: bad entry {a!r}={b!r}")
        pa, pb = position(a), position(b)
        if pb is not None:
            dev, pos = a, pb
        elif pa is not None:
            dev, pos = b, pa
        else:
            raise InputError(f"--sensor-map: neither {a!r} nor {b!r} is a body position "
                             f"({', '.join(SENSOR_NAMES)})")
        dev = dev.strip().lower()
        if dev in out:
            raise InputError(f"--sensor-map: device {dev!r} is mapped twice")
        if pos in out.values():
            raise InputError(f"--sensor-map: position {pos!r} is assigned twice")
        out[dev] = pos
    return out


def assign(labels, mapping: dict[str, str] | None = None, *, where: str = "recording") -> list[int | None]:
    """For each of the six positions, the index of the device label that goes there (None = absent).

    Args:
      labels: the device's sensor labels (names, serial numbers, file stems).
      mapping: from `parse_sensor_map`; without one, labels that are themselves positions/aliases are used.

    Raises:
      InputError: a mapped device that is not among `labels`, or two labels for one position.
    """
    keys = [str(l).strip().lower() for l in labels]
    slots: list[int | None] = [None] * len(SENSOR_NAMES)
    if mapping:
        for dev, pos in mapping.items():
            if dev not in keys:
                raise InputError(f"{where}: sensor map names {dev!r}, which is not among the sensors "
                                 f"{list(labels)}")
            slots[SENSOR_NAMES.index(pos)] = keys.index(dev)
        return slots
    for i, label in enumerate(labels):
        pos = position(label)
        if pos is None:
            continue
        j = SENSOR_NAMES.index(pos)
        if slots[j] is not None:
            raise InputError(f"{where}: both {labels[slots[j]]!r} and {label!r} look like {pos}; pass "
                             f"--sensor-map")
        slots[j] = i
    return slots
