"""Fuzz: 1,000 seeded random mutations of (a trimmed copy of) the shared MVNX file; only InputError may escape."""

import re
import warnings

import numpy as np
import pytest

from imupose.core.errors import InputError
from imupose.io import formats, mvnx

N_MUTATIONS = 1000
_TOKENS = [b"nan", b"inf", b"-", b"1e999", b"<", b">", b"&", b"&amp;", b'"', b"</frame>", b"<frame>", b"\x00",
           b"\xff\xfe", b" 0 ", b"]]>", b"<!--", b"-->", b"type=\"normal\"", b"frameRate=\"0\"", b"999999999"]


def _trimmed(path, normal_frames=3) -> bytes:
    """Header, segment/sensor definitions and the first few normal frames of the file, closed properly."""
    data = path.read_bytes()
    ends = [m.end() for m in re.finditer(rb"</frame>", data)]
    cut = ends[2 + normal_frames]  # 3 calibration frames (identity, tpose, tpose-isb) come first
    return data[:cut] + b"\n\t\t</frames>\n\t</subject>\n</mvnx>\n"


def _mutate(rng: np.random.Generator, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 4))):
        op = int(rng.integers(0, 7))
        i = int(rng.integers(0, len(b)))
        if op == 0:  # flip a byte
            b[i] = int(rng.integers(0, 256))
        elif op == 1:  # truncate
            del b[i:]
        elif op == 2:  # delete a span
            del b[i:i + int(rng.integers(1, 200))]
        elif op == 3:  # duplicate a span
            j = i + int(rng.integers(1, 300))
            b[i:i] = b[i:j]
        elif op == 4:  # insert a hostile token
            b[i:i] = _TOKENS[int(rng.integers(0, len(_TOKENS)))]
        elif op == 5:  # change a digit
            digits = [m.start() for m in re.finditer(rb"[0-9]", bytes(b[i:i + 400]))]
            if digits:
                b[i + digits[0]] = ord(str(int(rng.integers(0, 10))))
        else:  # drop a whole element line
            lines = bytes(b).split(b"\n")
            del lines[int(rng.integers(0, len(lines)))]
            b = bytearray(b"\n".join(lines))
        if not b:
            break
    return bytes(b)


def test_mvnx_fuzz(shared_data, tmp_path):
    base = _trimmed(shared_data / "real-imu" / "blender_mvnx_upperbody" / "test_mocap.mvnx")
    (tmp_path / "base.mvnx").write_bytes(base)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert formats.read_recording(tmp_path / "base.mvnx").num_frames == 3
    rng = np.random.default_rng(20240601)
    outcomes = {"ok": 0, "InputError": 0}
    path = tmp_path / "m.mvnx"
    for k in range(N_MUTATIONS):
        data = _mutate(rng, base)
        path.write_bytes(data)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                rec = formats.read_recording(path, source=("segments", "sensors")[k % 2])
        except InputError as e:
            assert str(e).strip(), f"mutation {k}: empty error message"
            outcomes["InputError"] += 1
            continue
        except Exception as e:  # noqa: BLE001 -- the point of the test
            pytest.fail(f"mutation {k}: {type(e).__name__}: {e}")
        assert np.all(np.isfinite(rec.ori)) and rec.ori.shape[1:] == (6, 3, 3)
        outcomes["ok"] += 1
    # Both outcomes occur: the mutations are neither all fatal nor all harmless.
    print(outcomes)
    assert outcomes["ok"] > 50 and outcomes["InputError"] > 200, outcomes


def test_parse_bytes_matches_file(shared_data):
    path = shared_data / "real-imu" / "blender_mvnx_upperbody" / "test_mocap.mvnx"
    a = mvnx.parse_mvnx(_trimmed(path))
    assert a["segment_quat"].shape == (3, 23, 4) and a["sensor_quat"].shape == (3, 11, 4)
    assert a["configuration"] == "UpperBody" and a["fps"] == 60
