"""Hardening, round 2 (issue 37), the input readers and the viewer: crafted inputs made here, each ending in exit 2
with one line naming the file or option (or working, where it is valid input), within 60 s and the memory budget.

Classes: 1 the viewer's WebSocket origin check; 2 hangs (BVH joints, MVNX attributes, the viewer's server thread,
its frame rate); 4 memory (JSON size and depth, per-input budget of .pt files, tar headers, FIFOs and devices);
5-7 tracebacks, bad input accepted and wrong messages (.pt encryption, params.npz members, MVNX encodings, BOMs,
BVH rows of the wrong length).
"""

import base64
import gzip
import io
import json
import os
import shutil
import socket
import struct
import tarfile
import time
import tracemalloc
import zipfile

import numpy as np
import pytest
from helpers.cli_child import assert_refused, child_env, listing, run_cli
from helpers.bvh_text import TWO_JOINTS

from imupose.core import fileio, limits
from imupose.core.errors import InputError
from imupose.io import archives, bvh, formats, mvnx, recording, safe_pickle

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAPER6 = os.path.join(REPO, "imupose", "weights", "paper6")


def _has(mod) -> bool:
    try:
        __import__(mod)
        return True
    except ImportError:
        return False


needs_viser = pytest.mark.skipif(not _has("viser"), reason="the viewer needs viser (pip install -e '.[view]')")


# --- BVH -------------------------------------------------------------------------------------------------------

_TWO = TWO_JOINTS.format(channels="3 Zrotation Xrotation Yrotation", frames=3, frame_time=0.0333)
_ROWS = ["0 0 0 0 0 0", "1 1 1 1 1 1", "2 2 2 2 2 2"]


def _many_joints(n: int, deep: bool) -> str:
    parts = ["HIERARCHY", "ROOT j0", "{", "OFFSET 0 0 0", "CHANNELS 3 Zrotation Xrotation Yrotation"]
    for i in range(1, n):
        parts += [f"JOINT j{i}", "{", "OFFSET 0 1 0", "CHANNELS 3 Zrotation Xrotation Yrotation"]
        if not deep:
            parts.append("}")
    parts += ["}"] * (n if deep else 1)
    return "\n".join(parts + ["MOTION", "Frames: 1", "Frame Time: 0.0333", " ".join(["0"] * (3 * n))]) + "\n"


def test_bvh_joint_cap_counts_tokens_not_names():
    names = _many_joints(600, deep=False).replace("JOINT j", "JOINT JOINT_ROOT_j").replace("ROOT j0", "ROOT ROOT_0")
    assert len(bvh.parse_bvh(names).skeleton.names) == 600  # joint names holding ROOT / JOINT do not count
    with pytest.raises(InputError, match="more than 1000 joints"):
        bvh.parse_bvh(_many_joints(1001, deep=True))


@pytest.mark.slow
@pytest.mark.parametrize("deep", [False, True])
def test_bvh_joint_count_capped_and_parsing_linear(deep, monkeypatch):
    ok = bvh.parse_bvh(_many_joints(bvh.MAX_JOINTS, deep))  # at the cap: parsed, quickly
    assert len(ok.skeleton.names) == bvh.MAX_JOINTS
    t0 = time.monotonic()
    with pytest.raises(InputError, match=r"x\.bvh: malformed BVH: more than 1000 joints in HIERARCHY, over the limit"):
        bvh.parse_bvh(_many_joints(100_000, deep), "x.bvh")
    assert time.monotonic() - t0 < 5.0
    # linear: with the cap raised, 8000 joints take about as long per joint as 500 (quadratic: 16x; the parser
    # before this fix: 7x); the fastest of several runs, so that a busy machine does not decide
    monkeypatch.setattr(bvh, "MAX_JOINTS", 10_000)
    times = []
    for n in (500, 8000):
        text = _many_joints(n, deep)
        runs = []
        for _ in range(3):
            t0 = time.perf_counter()
            bvh.parse_bvh(text)
            runs.append(time.perf_counter() - t0)
        times.append(min(runs) / n)
    assert times[1] < 3 * times[0], times


def test_bvh_bom_and_line_endings_accepted():
    text = _TWO + "\n".join(_ROWS) + "\n"
    for variant in ("\ufeff" + text, text.replace("\n", "\r\n"), text.replace("\n", "\r"), text.rstrip("\n"),
                    text.replace("\n1 1", "\n\n \t\n1 1")):
        data = bvh.parse_bvh(variant.encode("utf-8"), "b.bvh") if variant.startswith("\ufeff") else \
            bvh.parse_bvh(variant, "b.bvh")
        np.testing.assert_array_equal(data.values[:, 0], [0, 1, 2])
    assert bvh.parse_bvh(("\ufeff" + text).encode()).num_frames == 3


@pytest.mark.parametrize("rows, line, frame, count", [
    (["0 0 0 0 0", "0 1 1 1 1 1 1", "2 2 2 2 2 2"], 19, 0, 5),  # a value moved to the next line
    (["0 0 0 0 0 0", "1 1 1 1 1 1 2", "2 2 2 2 2"], 20, 1, 7),  # ... and back
    (["0"] * 18, 19, 0, 1),  # one value per line
    (["0 0 0 0 0 0 1 1 1 1 1 1", "2 2 2 2 2 2"], 19, 0, 12),  # two frames on one line
])
def test_bvh_rows_of_other_lengths_refused(rows, line, frame, count):
    for sep in ("\n", "\r\n"):
        text = (_TWO + "\n".join(rows) + "\n").replace("\n", sep)
        with pytest.raises(InputError, match=rf"r\.bvh: malformed BVH: line {line} \(frame {frame}\) has {count} "
                                             rf"values, expected 6"):
            bvh.parse_bvh(text, "r.bvh")


@pytest.mark.slow
def test_bvh_ten_million_one_value_lines_refused_quickly():
    n = 10_000_000
    text = _TWO.replace("Frames: 3", f"Frames: {n // 6}") + "0\n" * (n // 6 * 6)
    t0 = time.monotonic()
    with pytest.raises(InputError, match=r"line 19 \(frame 0\) has 1 values, expected 6"):
        bvh.parse_bvh(text, "m.bvh")
    assert time.monotonic() - t0 < 20.0


def test_bvh_row_check_is_chunked(monkeypatch):
    """The same answers when the MOTION section is scanned in pieces of any size (a line across pieces)."""
    good = _TWO + "\n".join(_ROWS) + "\n"
    bad = _TWO + "0 0 0 0 0\n0 1 1 1 1 1 1\n2 2 2 2 2 2\n"
    for chunk in (1, 2, 3, 7, 64):
        monkeypatch.setattr(bvh, "_ROW_CHUNK", chunk)
        assert bvh.parse_bvh(good).num_frames == 3
        with pytest.raises(InputError, match=r"line 19 \(frame 0\) has 5 values"):
            bvh.parse_bvh(bad)


def test_csv_bom_accepted(tmp_path):
    rec = recording.Recording(ori=np.broadcast_to(np.eye(3, dtype=np.float32), (4, 6, 3, 3)).copy(), fps=60.0)
    recording.write_csv(tmp_path / "r.csv", rec)
    raw = (tmp_path / "r.csv").read_bytes()
    (tmp_path / "bom.csv").write_bytes(b"\xef\xbb\xbf" + raw)
    back = formats.read_recording(tmp_path / "bom.csv")
    np.testing.assert_allclose(back.ori, rec.ori, atol=1e-6)


# --- MVNX --------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("encoding", ["utf-8", "utf-16"])
def test_mvnx_attributes_per_element_capped(encoding):
    attrs = " ".join(f'a{i}="\u013c"' for i in range(400_000))  # U+013C holds the byte 0x3C ('<') in UTF-16
    doc = f'<?xml version="1.0" encoding="{encoding}"?><mvnx><subject {attrs}/></mvnx>'.encode(encoding)
    t0 = time.monotonic()
    with pytest.raises(InputError, match=r"mvnx data: an XML element has about 400000 attributes, over the limit "
                                         r"of 256"):
        mvnx.parse_mvnx(doc)
    assert time.monotonic() - t0 < 5.0
    # at the cap it is parsed (and then refused for what MVNX lacks, not for its attributes)
    few = " ".join(f'a{i}="1"' for i in range(mvnx.MAX_ATTRIBUTES))
    with pytest.raises(InputError, match="no <segment>|segments|frames") as e:
        mvnx.parse_mvnx(f'<mvnx><subject {few}/></mvnx>'.encode())
    assert "attributes" not in str(e.value)


@pytest.mark.slow
def test_mvnx_four_million_attributes_refused_quickly():
    doc = ("<mvnx><subject " + " ".join(f'a{i}="1"' for i in range(4_000_000)) + "/></mvnx>").encode()
    t0 = time.monotonic()
    with pytest.raises(InputError, match="4000000 attributes"):
        mvnx.parse_mvnx(doc)
    assert time.monotonic() - t0 < 10.0


@pytest.mark.parametrize("encoding", ["shift_jis", "euc-jp", "gbk"])
def test_mvnx_multibyte_encoding_named(tmp_path, encoding):
    f = tmp_path / f"{encoding}.mvnx"
    f.write_bytes(f'<?xml version="1.0" encoding="{encoding}"?>\n<mvnx><subject label="\u30c6\u30b9\u30c8"/>'
                  f'</mvnx>'.encode(encoding))
    with pytest.raises(InputError, match=rf"{encoding}\.mvnx: the XML encoding {encoding} is not supported .*save "
                                         rf"the file as UTF-8"):
        mvnx.read_mvnx(f)


# --- JSON size and depth ---------------------------------------------------------------------------------------------


def test_json_depth_scan_memory_is_bounded():
    text = "[" * 40 + "1," * 10_000_000 + "1" + "]" * 40  # 20 MB
    tracemalloc.start()
    try:
        assert limits.json_depth(text) == 40
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 32 << 20, peak  # was ~55 bytes per character (1.1 GB here)


def test_json_depth_chunked_equals_whole(monkeypatch):
    rng = np.random.default_rng(0)
    texts = ["".join(rng.choice(list('[]{}"\\ a,'), rng.integers(0, 40))) for _ in range(300)]
    texts += [json.dumps([["a\\\"[[", {"k[": ["\\\\", [1]]}]]), json.dumps({"a": "\\\\\\\"{{{"})]
    whole = [limits.json_depth(t) for t in texts]
    assert whole[-2:] == [5, 1]
    for chunk in (1, 2, 3, 5):
        monkeypatch.setattr(limits, "_JSON_CHUNK", chunk)
        assert [limits.json_depth(t) for t in texts] == whole


def test_json_size_capped_before_reading(tmp_path, monkeypatch):
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"x": [0.0] * 300_000}))
    monkeypatch.setenv("IMUPOSE_JSON_MAX_SIZE", "1M")
    with pytest.raises(InputError, match=r"c\.json: JSON of .* over the limit of 1 MiB .*IMUPOSE_JSON_MAX_SIZE"):
        fileio.read_json(f)
    monkeypatch.setenv("IMUPOSE_JSON_MAX_SIZE", "64M")
    monkeypatch.setenv("IMUPOSE_MEMORY_BUDGET", "10M")  # 24x its 1.5 MB to parse
    with pytest.raises(InputError, match=r"c\.json: parsing .* of JSON would need .*IMUPOSE_MEMORY_BUDGET"):
        fileio.read_json(f)
    monkeypatch.setenv("IMUPOSE_MEMORY_BUDGET", "1G")
    assert len(fileio.read_json(f)["x"]) == 300_000
    with pytest.raises(InputError, match="IMUPOSE_JSON_MAX_SIZE"):
        limits.loads_json("[" + "0," * (40 << 20) + "0]", "line 3")


# --- non-regular files --------------------------------------------------------------------------------------------


def test_fifos_and_devices_refused_by_name(tmp_path):
    fifo = tmp_path / "cal.json"
    os.mkfifo(fifo)
    for path, kind in ((fifo, "a FIFO"), ("/dev/zero", "a character device"), (tmp_path, "a directory")):
        with pytest.raises(InputError, match=rf"{path}: not a regular file \({kind}"):
            fileio.read_json(path)
        with pytest.raises(InputError, match=rf"{path}: not a regular file \({kind}"):
            fileio.read_bytes(path)
    for path in (fifo, "/dev/zero"):
        with pytest.raises(InputError, match=rf"{path}: not a regular file"):
            formats.read_recording(path, "csv")
        with pytest.raises(InputError, match=rf"{path}: not a regular file"):
            list(archives.iter_members([path]))
    with pytest.raises(InputError, match="file not found"):
        fileio.read_json(tmp_path / "missing.json")
    # a FIFO found in a folder given to prepare is skipped and listed, never opened (that would block)
    folder = tmp_path / "mocap"
    folder.mkdir()
    os.mkfifo(folder / "a.bvh")
    (folder / "b.bvh").write_text(_TWO + "\n".join(_ROWS) + "\n")
    out = list(archives.iter_members([folder]))
    assert [type(m).__name__ for m in out] == ["Skipped", "Member"]
    assert "not a regular file (a FIFO" in out[0].reason


# --- .pt and pickles: one budget per input ---------------------------------------------------------------------


def _tup(vals) -> bytes:
    return b"(" + b"".join(b"J" + struct.pack("<i", v) for v in vals) + b"t"


def _tensor(key: str, numel: int, shape, stride) -> bytes:
    return (b"ctorch._utils\n_rebuild_tensor_v2\n((X\x07\x00\x00\x00storagectorch\nFloatStorage\nX"
            + struct.pack("<i", len(key)) + key.encode() + b"X\x03\x00\x00\x00cpuJ" + struct.pack("<i", numel)
            + b"tQK\x00" + _tup(shape) + _tup(stride) + b"\x89ccollections\nOrderedDict\n)RtR")


def _pt(path, tensors, storages, *, encrypt=False, single=False):
    """A torch.save-style zip (protocol 2) of a list of tensors (or the one tensor, `single`), written by hand."""
    pkl = b"\x80\x02" + (tensors[0] if single else b"(" + b"".join(tensors) + b"l") + b"."
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("archive/data.pkl", pkl)
        for k, v in storages.items():
            z.writestr(f"archive/data/{k}", v)
    if encrypt:  # the "encrypted" flag bit in every local and central header
        b = bytearray(pathlib_bytes(path))
        for sig, off in ((b"PK\x03\x04", 6), (b"PK\x01\x02", 8)):
            i = b.find(sig)
            while i >= 0:
                b[i + off] |= 1
                i = b.find(sig, i + 4)
        with open(path, "wb") as f:
            f.write(bytes(b))
    return path


def pathlib_bytes(path) -> bytes:
    with open(path, "rb") as f:
        return f.read()


EYE = np.eye(3, dtype=np.float32).tobytes()


def test_pt_budget_counts_the_whole_input(tmp_path, monkeypatch):
    monkeypatch.setenv("IMUPOSE_MEMORY_BUDGET", "64M")
    # a stride-0 tensor of 9 stored floats that materialises 80 MB
    T = (80 << 20) // 216
    _pt(tmp_path / "s0.pt", [_tensor("0", 9, (T, 6, 3, 3), (0, 0, 3, 1))], {"0": EYE}, single=True)
    with pytest.raises(InputError, match=r"s0\.pt: a tensor of size .* would need 80 MiB of memory, over the memory "
                                         r"budget of 64 MiB"):
        safe_pickle.load_torch_zip(tmp_path / "s0.pt")
    # 8 tensors of 6 MB: each fits, together (storages and tensors) they do not
    n = (6 << 20) // 4
    _pt(tmp_path / "many.pt", [_tensor(str(i), n, (n,), (1,)) for i in range(8)],
        {str(i): bytes(4 * n) for i in range(8)})
    tracemalloc.start()
    try:
        with pytest.raises(InputError, match=r"many\.pt: .*with the \d+ bytes of this file's other tensors"):
            safe_pickle.load_torch_zip(tmp_path / "many.pt")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 64 << 20, peak
    # the same tensors under a budget that holds them all: read
    monkeypatch.setenv("IMUPOSE_MEMORY_BUDGET", "256M")
    assert [a.shape for a in safe_pickle.load_torch_zip(tmp_path / "many.pt")] == [(n,)] * 8
    # one storage shared by two views is counted once, the views each
    _pt(tmp_path / "ok.pt", [_tensor("0", 9, (9,), (1,)), _tensor("0", 9, (3, 3), (3, 1))], {"0": EYE})
    a, b = safe_pickle.load_torch_zip(tmp_path / "ok.pt")
    np.testing.assert_array_equal(a, np.eye(3).ravel())
    np.testing.assert_array_equal(b, np.eye(3))


def test_recording_checked_before_validation(tmp_path, monkeypatch):
    """A recording's orientations must fit VALIDATE_FACTOR x their size: a .pt whose tensor fits the budget alone
    is still refused before the checks allocate."""
    monkeypatch.setenv("IMUPOSE_MEMORY_BUDGET", "64M")
    T = (16 << 20) // 216
    _pt(tmp_path / "ori.pt", [_tensor("0", 9, (T, 6, 3, 3), (0, 0, 3, 1))], {"0": EYE}, single=True)
    with pytest.raises(InputError, match=rf"ori\.pt: checking the orientations of {T} frames would need"):
        formats.read_recording(tmp_path / "ori.pt")
    monkeypatch.setenv("IMUPOSE_MEMORY_BUDGET", "1G")
    assert formats.read_recording(tmp_path / "ori.pt").ori.shape == (T, 6, 3, 3)


def test_pt_encrypted_refused(tmp_path):
    f = _pt(tmp_path / "enc.pt", [_tensor("0", 9, (3, 3), (3, 1))], {"0": EYE}, encrypt=True, single=True)
    with pytest.raises(InputError, match=r"enc\.pt: encrypted torch file \(zip entry 'archive/data\.pkl' is "
                                         r"encrypted"):
        safe_pickle.load_torch_zip(f)
    with pytest.raises(InputError, match="encrypted torch file"):
        formats.read_recording(f)


# --- tar headers -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt, kind", [(tarfile.PAX_FORMAT, "PAX extended"), (tarfile.GNU_FORMAT, "GNU long name")])
def test_tar_header_capped_and_skipped_member_listed(tmp_path, fmt, kind):
    good = (_TWO + "\n".join(_ROWS) + "\n").encode()
    for name_len, gz in ((200, False), (24 << 20, True)):
        buf = io.BytesIO()
        with tarfile.open(fileobj=buf, mode="w", format=fmt) as tf:
            for n in ("x" * name_len + ".bvh", "b.bvh"):
                ti = tarfile.TarInfo(n)
                ti.size = len(good)
                tf.addfile(ti, io.BytesIO(good))
        path = tmp_path / (f"a{name_len}.tar.gz" if gz else f"a{name_len}.tar")
        path.write_bytes(gzip.compress(buf.getvalue(), 1) if gz else buf.getvalue())
        del buf
        tracemalloc.start()
        try:
            out = list(archives.iter_members([path]))
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert [type(m).__name__ for m in out] == (["Member", "Member"] if name_len == 200 else ["Skipped", "Member"])
        assert out[1].name.endswith(":b.bvh") and out[1].data == good  # the next member is read as usual
        if name_len > 200:
            assert f"its {kind} header is" in out[0].reason and "over the limit of 1048576" in out[0].reason
            assert peak < 16 << 20, peak  # the 24 MB header is never held


# --- params.npz ------------------------------------------------------------------------------------------------------


@pytest.fixture
def weights_copy(tmp_path):
    d = tmp_path / "m"
    shutil.copytree(PAPER6, d)
    os.unlink(d / "imupose_model_files.json")  # the record would refuse any edit first; these test the loader
    with np.load(d / "params.npz") as z:
        flat = {k: z[k] for k in z.files}
    return d, flat


@pytest.mark.slow
def test_params_npz_members_checked(weights_copy):
    from imupose.inference import loading

    d, flat = weights_copy
    kernel = next(k for k in flat if k.endswith("/kernel"))
    group = kernel.rsplit("/", 1)[0]
    cases = {
        "both": ({**flat, group: np.zeros(3, np.float32)}, rf"members '{group}' and '{group}/\w+' are both present"),
        "complex": ({**flat, kernel: flat[kernel].astype(np.complex64)}, rf"member '{kernel}' has dtype complex64"),
        "string": ({**flat, kernel: np.array(["a", "b"])}, rf"member '{kernel}' has dtype <U1"),
        "int": ({**flat, kernel: flat[kernel].astype(np.int32)}, rf"member '{kernel}' has dtype int32"),
    }
    for arrays, match in cases.values():
        np.savez(d / "params.npz", **arrays)
        with pytest.raises(InputError, match=rf"params\.npz: {match}"):
            loading.load_model(d)
    np.savez(d / "params.npz", **flat)
    assert loading.load_model(d).config.model.hidden > 0


# --- the viewer ------------------------------------------------------------------------------------------------------


def _prediction(path, T=30, fps=60.0, **override):
    from imupose.apps import predict
    from imupose.geometry import rotations
    from imupose.simulation import synth

    m = synth.generate(0, "walk", max(T, 2) / 60.0, 60.0)
    pose = np.array(rotations.so3_log(m.rot), np.float32)[:T]
    root = pose[:, 0].copy()
    pose[:, 0] = 0.0
    sig = np.full((T, 15, 3), 0.02, np.float32)
    pred = predict.PosePrediction(pose, sig, sig, sig * 0, np.ones(T, np.float32), root, np.ones(T, np.float32),
                                  fps)
    predict.write_prediction(pred._replace(trans=predict.prediction_trans(pred)), path)
    if override:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
        arrays.update(override)
        np.savez(path, **arrays)
    return path


def _with_fps(path, value):
    """A prediction whose stored frame rate (`fps`, and `mocap_framerate` where written) is `value`."""
    p = _prediction(path)
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    for k in ("fps", "mocap_framerate"):
        if k in arrays:
            arrays[k] = value
    np.savez(p, **arrays)
    return p


@pytest.mark.parametrize("fps", [0.0, float("nan"), -30.0, 1e-300, float("inf"), 1e5, "[]", "two"])
def test_viewer_refuses_bad_frame_rates(tmp_path, fps):
    from imupose.apps import view

    value = {"[]": np.zeros(0), "two": np.array([30.0, 60.0])}.get(fps, fps) if isinstance(fps, str) else fps
    p = _with_fps(tmp_path / "p.npz", np.asarray(value, np.float64))
    with pytest.raises(InputError, match=r"p\.npz: fps "):
        view.load_clip(p)
    j = tmp_path / "p.json"  # the same in a prediction JSON
    obj = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in np.load(p).items()}
    j.write_text(json.dumps(obj))
    with pytest.raises(InputError, match=r"p\.json: "):
        view.load_clip(j)


def test_viewer_refuses_zero_frames_and_accepts_slow_rates(tmp_path):
    from imupose.apps import view

    p = _prediction(tmp_path / "p.npz")
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    empty = {k: (v[:0] if v.ndim and v.shape[0] == 30 else v) for k, v in arrays.items()}
    np.savez(tmp_path / "empty.npz", **empty)
    with pytest.raises(InputError, match=r"empty\.npz: .*(no frames|0 frames)"):
        view.load_clip(tmp_path / "empty.npz")
    slow = _prediction(tmp_path / "slow.npz", fps=0.5)
    assert view.load_clip(slow).fps == 0.5


def _handshake(port: int, origin: str | None) -> str:
    """The status line the viewer answers a raw WebSocket handshake with."""
    with socket.create_connection(("127.0.0.1", port), timeout=20) as s:
        key = base64.b64encode(os.urandom(16)).decode()
        req = (f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
               f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
               + ("" if origin is None else f"Origin: {origin}\r\n") + "\r\n")
        s.sendall(req.encode())
        data = b""
        while b"\r\n\r\n" not in data:
            chunk = s.recv(4096)
            if not chunk:
                break
            data += chunk
    return data.split(b"\r\n", 1)[0].decode()


@needs_viser
def test_viewer_websocket_origin_check():
    from imupose.apps import view

    v = view.Viewer(0)
    try:
        port = v.server.get_port()
        refused = ["http://evil.example", "null", "file://", f"http://evil.example:{port}",
                   f"http://127.0.0.1:{port + 1}", f"https://127.0.0.1:{port}", f"http://127.0.0.1.evil.example:{port}",
                   f"http://localhost:{port}/x"]
        for origin in refused:
            assert _handshake(port, origin).startswith("HTTP/1.1 403"), origin
        for origin in (f"http://127.0.0.1:{port}", f"http://localhost:{port}", None):
            assert _handshake(port, origin).startswith("HTTP/1.1 101"), origin
    finally:
        v.stop()


@needs_viser
def test_viewer_wait_ends_when_the_server_thread_dies():
    from imupose.apps import view

    v = view.Viewer(0)
    try:
        ws = v.server._websock_server
        ws._background_event_loop.call_soon_threadsafe(ws._stop_event.set)  # the server thread ends on its own
        ws._server_thread.join(10)
        t0 = time.monotonic()
        with pytest.raises(InputError, match="the viewer's server stopped"):
            view.wait_for_signal(check=v.check_alive)
        assert time.monotonic() - t0 < 5.0
    finally:
        v.stop()


def test_origin_rule():
    from imupose.apps import view_server

    assert view_server.origin_allowed([], 8080)
    assert view_server.origin_allowed(["http://localhost:8080"], 8080)
    assert not view_server.origin_allowed(["http://localhost:8080", "http://localhost:8080"], 8080)
    assert not view_server.origin_allowed(["http://localhost:8081"], 8080)


# --- through the CLI (a child process each: exit 2, one line, time and peak memory) -------------------------------


@pytest.mark.slow
@needs_viser
def test_view_cli_port_taken_and_server_failure(tmp_path):
    p = _prediction(tmp_path / "p.npz")
    s = socket.socket()
    try:
        s.bind(("127.0.0.1", 65535))
        s.listen()
    except OSError:
        pass  # taken by someone else: as good
    try:
        res = run_cli(["view", p, "--port", "65535"], cwd=tmp_path)
    finally:
        s.close()
    line = assert_refused(res, "--port 65535", cmd="view")
    assert "in use" in line or "failed to start" in line, line  # the port check (issue 34) or the server thread


@pytest.mark.slow
def test_view_cli_bad_inputs(tmp_path):
    bad = {"fps0.npz": _with_fps(tmp_path / "fps0.npz", np.float64(0.0)),
           "tiny.npz": _with_fps(tmp_path / "tiny.npz", np.float64(1e-300)),
           "empty.npz": _with_fps(tmp_path / "empty.npz", np.zeros(0))}
    (tmp_path / "joints.bvh").write_text(_many_joints(100_000, deep=True))
    bad["joints.bvh"] = tmp_path / "joints.bvh"
    for name, path in bad.items():
        assert_refused(run_cli(["view", path], cwd=tmp_path), name, cmd="view")


@pytest.mark.slow
def test_cli_refusals(tmp_path):
    """FIFOs and devices, oversized JSON, long stream lines, BVH in a zip, .pt over the budget, each one line."""
    out = tmp_path / "out"
    out.mkdir()
    fifo = tmp_path / "cal.json"
    os.mkfifo(fifo)
    rec = tmp_path / "r.npz"
    np.savez(rec, ori=np.broadcast_to(np.eye(3, dtype=np.float32), (30, 6, 3, 3)), fps=60.0)
    big = tmp_path / "big.json"
    big.write_text(json.dumps({"x": [0.0] * 400_000}))  # 2 MB, over IMUPOSE_JSON_MAX_SIZE=1M below
    env = {"IMUPOSE_JSON_MAX_SIZE": "1M"}

    cases = [
        (["predict", "--input", rec, "--calibration", fifo, "--out", out / "p.npz"], ["cal.json", "a FIFO"]),
        (["predict", "--input", rec, "--calibration", "/dev/zero", "--out", out / "p.npz"], ["/dev/zero", "device"]),
        (["predict", "--input", "/dev/zero", "--format", "csv", "--out", out / "p.npz"], ["/dev/zero", "device"]),
        (["predict", "--input", rec, "--calibration", big, "--out", out / "p.npz"], ["big.json", "MAX_SIZE"]),
        (["prepare", fifo, "--out", out / "bank"], ["cal.json", "a FIFO"]),
    ]
    zpath = tmp_path / "deep.zip"
    with zipfile.ZipFile(zpath, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("deep.bvh", _many_joints(100_000, deep=True))
    cases.append((["prepare", zpath, "--out", out / "bank"], ["deep.zip"]))
    n = (300 << 20) // 4  # a 300 MB stride-0 tensor in a tiny .pt, under the 1G budget of the children
    _pt(tmp_path / "ori.pt", [_tensor("0", 9, (n // 9, 6, 3, 3), (0, 0, 3, 1))], {"0": EYE}, single=True)
    cases.append((["predict", "--input", tmp_path / "ori.pt", "--out", out / "p.npz"], ["ori.pt", "memory budget"]))
    for args, needles in cases:
        res = run_cli(args, cwd=tmp_path, env=child_env(**env))
        assert_refused(res, *needles)
    assert listing(out) == []
    # one stream line longer than the limit (no newline in 2 MB)
    res = run_cli(["predict", "--stream", "--checkpoint", "paper6"], cwd=tmp_path, env=child_env(**env),
                  stdin="{" + " " * (2 << 20))
    assert_refused(res, "line 1", "IMUPOSE_JSON_MAX_SIZE", cmd="predict")
    # the model files record
    d = tmp_path / "m"
    shutil.copytree(PAPER6, d)
    (d / "imupose_model_files.json").write_text(json.dumps({"files": {}, "pad": "x" * (2 << 20)}))
    res = run_cli(["predict", "--checkpoint", d, "--input", rec, "--out", out / "p.npz"], cwd=tmp_path,
                  env=child_env(**env))
    assert_refused(res, "imupose_model_files.json", "IMUPOSE_JSON_MAX_SIZE", cmd="predict")
