"""The recording format dispatcher: a file's format from its name or extension, and the reader for it."""

from __future__ import annotations

import os
import pathlib
import warnings

from imupose.core import fileio
from imupose.core.errors import InputError
from imupose.io import dip, mvnx, recording, sensormap, transpose, xsens_mt

FORMATS = ("auto", "transpose", "dip", "totalcapture", "mvnx", "xsens", "npz", "csv")


def detect_format(path) -> str:
    """The reader for `path` from its extension (a directory means Xsens MT text exports)."""
    p = pathlib.Path(path)
    if p.is_dir():
        return "xsens"
    ext = p.suffix.lower()
    table = {".pt": "transpose", ".pkl": "dip", ".mvnx": "mvnx", ".txt": "xsens", ".npz": "npz", ".csv": "csv"}
    if ext not in table:
        raise InputError(f"{path}: cannot tell the format from the extension {ext or '(none)'!r}; pass --format "
                         f"({'|'.join(FORMATS[1:])})")
    return table[ext]


def read_recording(path, format: str = "auto", *, sensor_map=None, fps: float | None = None,
                   source: str = "segments", fusion: str = "auto") -> recording.Recording:
    """Reads any supported recording into a `Recording`.

    Args:
      path: file (or, for Xsens MT text exports, a directory or comma-separated list of files).
      format: auto | transpose | dip | totalcapture | mvnx | xsens | npz | csv ("auto" uses the extension;
        .pkl files are told apart as DIP-IMU or TotalCapture by their keys).
      sensor_map: device label -> body position (`sensormap.parse_sensor_map` input) for mvnx and xsens.
      fps: overrides the file's frame rate where the format has one, required where it has none.
      source: mvnx only: "segments" (MVN's calibrated segment orientations, model-ready) or "sensors" (raw
        sensor orientations, for `imupose calibrate`).
      fusion: xsens only, for files without orientation columns: "auto" | "9d" | "6d" (see `imupose.io.fusion`).

    Raises:
      InputError: unknown format, missing/unreadable file, or invalid content.
    """
    fmt = (format or "auto").lower()
    if fmt not in FORMATS:
        raise InputError(f"--format: unknown format {format!r}; choose from {'|'.join(FORMATS)}")
    text = str(path)
    if fmt in ("auto", "xsens") and "," in text and not os.path.exists(text):
        paths = [s.strip() for s in text.split(",") if s.strip()]
    else:
        paths = [text]
    for p in paths:
        if not os.path.exists(p):
            raise InputError(f"{p}: file not found")
        if not os.path.isdir(p) and fileio.check_regular_file(p).st_size == 0:  # FIFOs and devices are refused
            raise InputError(f"{p}: empty file")
    if fmt == "auto":
        fmt = detect_format(paths[0])
    mapping = sensormap.parse_sensor_map(sensor_map) if sensor_map is not None else None
    if mapping is not None and fmt not in ("mvnx", "xsens"):
        warnings.warn(f"--sensor-map ignored: {fmt} recordings place their sensors by position (the order of "
                      f"{', '.join(recording.SENSOR_NAMES)}); only mvnx and xsens files name devices", stacklevel=2)
    try:
        if fmt == "transpose":
            return transpose.read_transpose(paths[0], fps=fps)
        if fmt in ("dip", "totalcapture"):
            reader = {"dip": dip.read_pkl, "totalcapture": dip.read_totalcapture}[fmt]
            return reader(paths[0], fps=fps)
        if fmt == "mvnx":
            return mvnx.read_mvnx(paths[0], sensor_map=mapping, fps=fps, source=source)
        if fmt == "xsens":
            return xsens_mt.read_xsens_recording(paths, sensor_map=mapping, fps=fps, fusion=fusion)
        if fmt == "npz":
            return recording.read_npz(paths[0], fps=fps)
        return recording.read_csv(paths[0], fps=fps)
    except IsADirectoryError:
        raise InputError(f"{paths[0]}: is a directory, expected a {fmt} file") from None
    except PermissionError:
        raise InputError(f"{paths[0]}: permission denied") from None
