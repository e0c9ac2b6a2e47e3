"""Hardening, classes 1 (native crash through the restricted unpickler) and 4 (tracebacks instead of one line):
crafted inputs made here; each ends in exit 2 with one line, within the time and memory limits, writing nothing."""

import io
import json
import pickle
import shutil
import struct
import zipfile

import numpy as np
import pytest

from helpers.cli_child import assert_refused, listing, run_cli
from imupose.core import configs, limits
from imupose.core.errors import InputError
from imupose.io import safe_pickle
from imupose.training import checkpoint

pytestmark = pytest.mark.slow


def _swap_dtype(obj, old: bytes, new: bytes, protocol=2) -> bytes:
    data = pickle.dumps(obj, protocol=protocol)
    assert old in data
    return data.replace(old, new)


def _pickles(tmp) -> dict[str, bytes]:
    """Crafted pickles using only allow-listed globals (plus one os.system call guarded by a sentinel)."""
    f8 = np.arange(4.0)
    sentinel = tmp / "sentinel"
    cases = {
        # object dtype in disguise: raw file bytes would be read as PyObject pointers (the segfault)
        "object_dtype": _swap_dtype({"imu_ori": f8}, b"f8", b"O8"),
        "object_dtype_p4": _swap_dtype({"imu_ori": f8}, b"f8", b"O8", protocol=4),
        "void_dtype": _swap_dtype({"imu_ori": f8}, b"f8", b"V8"),
        "structured_scalar": pickle.dumps({"x": np.zeros(1, [("a", "f8")])[0]}, protocol=2),
        "structured_array": pickle.dumps({"x": np.zeros(2, [("a", "f8"), ("b", "i4")])}, protocol=2),
        # shape and data disagree (reads past the buffer)
        "shape_mismatch": pickle.dumps({"imu_ori": np.zeros(4)}, 2).replace(
            b"K\x04\x85", b"J\x00\x00\x00\x10\x85"),
        # allocation from a count in a 30-byte file
        "bytearray_count": b"\x80\x02c__builtin__\nbytearray\n\x8a\x05\x00\x00\x00\xe5\x00\x85R.",
        "bytes_count": b"\x80\x02c__builtin__\nbytes\n\x8a\x05\x00\x00\x00\xe5\x00\x85R.",
        "ndarray_call": b"\x80\x02cnumpy\nndarray\n\x8a\x05\x00\x00\x00\xe5\x00\x85U\x02f8\x86R.",
        "reconstruct_huge": pickle.dumps(np.zeros(1), 2).replace(b"K\x00\x85", b"\x8a\x05\x00\x00\x00\xe5\x00\x85"),
        "binbytes8_claim": b"\x80\x04\x8e" + struct.pack("<Q", 1 << 40) + b"abc.",
        # a 200,000-deep persistent id, and a 200,000-deep list
        "deep_persid": b"\x80\x02)" + b"\x85" * 200_000 + b"Q.",
        "deep_list_value": b"\x80\x02}X\x07\x00\x00\x00imu_ori" + b"]" * 200_000 + b"a" * 199_999 + b"s.",
        "reduce_system": (b"\x80\x02cposix\nsystem\nX" + len(f"touch {sentinel}").to_bytes(4, "little")
                          + f"touch {sentinel}".encode() + b"\x85R."),
    }
    return cases


def test_pickles_refused_in_process(tmp_path):
    # dtype state from the file beyond the byte order (here: fields) is ignored, not applied
    data = pickle.dumps(np.dtype("<f8"), 2).replace(b"NNN", b"(X\x01\x00\x00\x00at}N")
    assert safe_pickle.load(io.BytesIO(data)) == np.dtype("<f8")
    for name, data in _pickles(tmp_path).items():
        if name == "deep_list_value":  # loads (as nested lists); the readers refuse it (see below)
            continue
        with pytest.raises(InputError, match="pickle"):
            safe_pickle.load(io.BytesIO(data), where=name)
    assert not (tmp_path / "sentinel").exists()


def test_plain_arrays_still_load():
    obj = {"be": np.arange(6, dtype=">f8").reshape(2, 3), "u": np.array(["ab", "c"]), "b": np.array([True]),
           "s": np.float32(1.5), "c": np.arange(3) + 1j}
    for protocol in (2, 4, 5):
        out = safe_pickle.load(io.BytesIO(pickle.dumps(obj, protocol=protocol)))
        for k, v in obj.items():
            np.testing.assert_array_equal(out[k], v)


def test_torch_zip_variants(tmp_path):
    def torch_zip(path, pkl, storage=b""):
        with zipfile.ZipFile(path, "w") as z:
            z.writestr("archive/data.pkl", pkl)
            z.writestr("archive/data/0", storage)

    torch_zip(tmp_path / "deep.pt", b"\x80\x02)" + b"\x85" * 200_000 + b"Q.")
    # a tensor of 2^40 elements with stride 0 over a 4-byte storage
    pkl = (b"\x80\x02ctorch._utils\n_rebuild_tensor_v2\n((X\x07\x00\x00\x00storagectorch\nFloatStorage\n"
           b"X\x01\x00\x00\x000X\x03\x00\x00\x00cpuK\x01tQK\x00\x8a\x06\x00\x00\x00\x00\x00\x01\x85K\x00\x85"
           b"\x89ccollections\nOrderedDict\n)RtR.")
    torch_zip(tmp_path / "stride0.pt", pkl, b"\x00" * 4)
    for name in ("deep.pt", "stride0.pt"):
        with pytest.raises(InputError, match="torch"):
            safe_pickle.load_torch_zip(tmp_path / name)


@pytest.mark.parametrize("fmt", ["dip", "totalcapture"])
def test_pickles_refused_by_cli(tmp_path, fmt):
    out = tmp_path / "out"
    out.mkdir()
    for name, data in _pickles(tmp_path).items():
        if fmt == "totalcapture" and name not in ("object_dtype", "deep_persid", "bytearray_count"):
            continue
        f = tmp_path / f"{name}.pkl"
        f.write_bytes(data)
        res = run_cli(["predict", "--input", f, "--format", fmt, "--out", out / "p.npz"], cwd=tmp_path)
        assert_refused(res, f.name, cmd="predict")
    assert listing(out) == []
    assert not (tmp_path / "sentinel").exists()


# ------------------------------------------------------------------------------------------------- class 4


def _deep_json(depth=100_000) -> str:
    return "[" * depth + "]" * depth


def test_json_depth_limit():
    assert limits.json_depth('{"a": "[[[[", "b": [[1], {"c": "\\"]]]"}]}') == 3
    with pytest.raises(InputError, match="IMUPOSE_JSON_MAX_DEPTH"):
        limits.loads_json(_deep_json(), "x.json")
    with pytest.raises(InputError, match="not"):
        limits.loads_json('{"a": NaN}', "x.json", allow_nan=False)
    assert limits.loads_json('{"a": [[1]]}', "x.json") == {"a": [[1]]}


@pytest.fixture(scope="module")
def shipped_copy(tmp_path_factory):
    d = tmp_path_factory.mktemp("weights") / "m"
    shutil.copytree(checkpoint.resolve("paper6"), d)
    return d


def _model_variant(base, tmp, name, **files):
    d = tmp / name
    shutil.copytree(base, d)
    for fname, content in files.items():
        fname = fname.replace("__", ".")
        if isinstance(content, bytes):
            (d / fname).write_bytes(content)
        else:
            (d / fname).write_text(content)
    return d


def _npy_bytes(arr) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


def _config_with(base, section, key, value) -> str:
    cfg = json.loads((base / "config.json").read_text())
    cfg[section][key] = value
    return json.dumps(cfg)


def test_tracebacks_become_one_line(tmp_path, shipped_copy):
    out = tmp_path / "out"
    out.mkdir()
    good = tmp_path / "rec.npz"
    T = 30
    np.savez(good, ori=np.tile(np.eye(3, dtype=np.float32), (T, 6, 1, 1)), fps=np.float64(60.0))
    deep = tmp_path / "deep.json"
    deep.write_text(_deep_json())
    deep_obj = tmp_path / "deep_obj.json"
    deep_obj.write_text('{"a":' * 50_000 + "1" + "}" * 50_000)
    npy = tmp_path / "array.npz"
    npy.write_bytes(_npy_bytes(np.zeros((T, 6, 3, 3))))
    header_lie = tmp_path / "lie.npz"
    with zipfile.ZipFile(header_lie, "w") as z:
        z.writestr("ori.npy", _npy_bytes(np.zeros((2, 6, 3, 3))).replace(b"(2, 6", b"(1000000000000, 6"))
    cal_list = tmp_path / "cal.json"
    cal_list.write_text("[1, 2]")
    models = {
        "npy_params": _model_variant(shipped_copy, tmp_path, "npy_params", params__npz=_npy_bytes(np.zeros(3))),
        "cal_list": _model_variant(shipped_copy, tmp_path, "cal_list", calibration__json="[1,2]"),
        "cal_deep": _model_variant(shipped_copy, tmp_path, "cal_deep", calibration__json=_deep_json()),
        "cfg_deep": _model_variant(shipped_copy, tmp_path, "cfg_deep", config__json=_deep_json()),
        "cfg_list": _model_variant(shipped_copy, tmp_path, "cfg_list", config__json="[1]"),
    }
    for i, v in enumerate(["abc", -1, 1e12, 10**70, None, True, 1.5]):
        models[f"hidden_{i}"] = _model_variant(shipped_copy, tmp_path, f"hidden_{i}",
                                               config__json=_config_with(shipped_copy, "model", "hidden", v))
    models["dropout"] = _model_variant(shipped_copy, tmp_path, "dropout",
                                       config__json=_config_with(shipped_copy, "model", "dropout", 7.0))
    models["unknown"] = _model_variant(shipped_copy, tmp_path, "unknown",
                                       config__json=_config_with(shipped_copy, "train", "sneaky", 1))
    predict = ["predict", "--input", good, "--out", out / "p.npz"]
    cases = [
        (["predict", "--input", npy, "--out", out / "p.npz"], [npy.name, "npz"]),
        (["predict", "--input", header_lie, "--out", out / "p.npz"], [header_lie.name]),
        (predict + ["--calibration", deep], [deep.name, "IMUPOSE_JSON_MAX_DEPTH"]),
        (predict + ["--calibration", deep_obj], [deep_obj.name]),
        (predict + ["--calibration", cal_list], [cal_list.name]),
        (["predict", "--input", good, "--format", "npz", "--out", out / "p.npz", "--sensor-map", deep], [deep.name]),
        (["prepare", good, "--out", out / "bank", "--skeleton", deep], [deep.name]),
        (["train", "--config", "tiny", "--workdir", out / "w", "--set", "train.seed=" + "9" * 70], ["train.seed"]),
        (["train", "--config", "tiny", "--workdir", out / "w", "--set", "model.hidden=100000"], ["model.hidden"]),
        (["train", "--config", "tiny", "--workdir", out / "w", "--set", "model.hidden=8192", "--set",
          "model.dense=16384", "--set", "model.num_layers=16"], ["IMUPOSE_MEMORY_BUDGET"]),
        (["train", "--config", "tiny", "--workdir", out / "w", "--set", "data.window=1000000", "--set",
          "train.batch_size=65536"], ["IMUPOSE_MEMORY_BUDGET"]),
        (["train", "--config", "tiny", "--workdir", out / "w", "--init-from", models["npy_params"]], ["params.npz"]),
    ]
    for name, m in models.items():
        cases.append((predict[:1] + ["--checkpoint", m] + predict[1:], [name]))
    for argv, needles in cases:
        assert_refused(run_cli(argv, cwd=tmp_path), *needles)
    assert listing(out) == []


def test_stream_line_depth(tmp_path):
    res = run_cli(["predict", "--stream", "--on-error", "stop"], cwd=tmp_path, stdin='{"ori": ' + _deep_json() + "}\n")
    assert_refused(res, "line 1", cmd="predict")
    res = run_cli(["predict", "--stream"], cwd=tmp_path, stdin='{"ori": ' + _deep_json() + "}\n")
    assert res["rc"] == 0 and "skipped line 1: JSON nested" in res["stderr"]  # the default: reported, skipped


def test_config_ranges_in_process():
    with pytest.raises(InputError, match="IMUPOSE_MEMORY_BUDGET"):
        configs.get_config("tiny", ["model.hidden=8192", "model.dense=16384", "model.num_layers=16"])
    for bad in ["train.seed=" + "1" * 70, "model.num_layers=17", "data.window=0", "train.seed=-1"]:
        with pytest.raises(ValueError, match=bad.split("=")[0]):
            configs.get_config("tiny", [bad])
    d = configs.to_dict(configs.get_config("tiny"))
    assert configs.from_dict(d) == configs.get_config("tiny")
    d["model"]["hidden"] = "abc"
    with pytest.raises(ValueError, match="model.hidden"):
        configs.from_dict(d)
