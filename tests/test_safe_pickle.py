"""Restricted unpickler: numpy arrays load, code-running pickles are refused before anything runs."""

import io
import os
import pickle
import zipfile

import numpy as np
import pytest

from imupose.core.errors import InputError
from imupose.io import safe_pickle

from helpers.torch_zip import write_torch_zip as _torch_zip


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class _EvilEval:
    def __reduce__(self):
        return (eval, ("__import__('os').getcwd()",))


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_numpy_containers_round_trip(protocol):
    obj = {"a": np.arange(12, dtype=np.float32).reshape(3, 4).T, "b": [np.float64(2.5), "s", b"raw", (1, 2)],
           "c": np.array(["x", "yz"]), "d": np.zeros((0, 3), np.int16), "e": {1: None, "k": True}}
    out = safe_pickle.load(io.BytesIO(pickle.dumps(obj, protocol=protocol)))
    np.testing.assert_array_equal(out["a"], obj["a"])
    assert out["b"] == obj["b"] and out["e"] == obj["e"]
    np.testing.assert_array_equal(out["c"], obj["c"])
    assert out["d"].shape == (0, 3) and out["d"].dtype == np.int16


def test_malicious_reduce_is_refused_and_nothing_runs(tmp_path):
    marker = tmp_path / "pwned"
    payload = pickle.dumps({"imu_ori": np.eye(3), "x": _Evil(marker)}, protocol=2)
    path = tmp_path / "evil.pkl"
    path.write_bytes(payload)
    with pytest.raises(InputError, match="refusing to load global .*system"):
        safe_pickle.load_path(path)
    assert not marker.exists()
    with pytest.raises(InputError, match="builtins.eval"):
        safe_pickle.load(io.BytesIO(pickle.dumps(_EvilEval())))


def test_other_disallowed_globals():
    for mod, name in [("subprocess", "Popen"), ("builtins", "getattr"), ("numpy", "load"), ("torch", "load")]:
        data = b"\x80\x02c" + f"{mod}\n{name}\n".encode() + b")R."
        with pytest.raises(InputError, match="refusing"):
            safe_pickle.load(io.BytesIO(data))


def test_corrupt_pickles():
    good = pickle.dumps({"a": np.arange(100.0)}, protocol=2)
    for bad in (b"", good[: len(good) // 2], b"not a pickle at all", b"\x80\x02K\x01K\x02\x86."[:-1]):
        with pytest.raises(InputError):
            safe_pickle.load(io.BytesIO(bad))


def test_torch_zip_tensor(tmp_path):
    a = np.random.default_rng(0).normal(size=(5, 6, 3)).astype(np.float32)
    _torch_zip(tmp_path / "a.pt", a)
    np.testing.assert_array_equal(safe_pickle.load_torch_zip(tmp_path / "a.pt"), a)
    d = np.arange(24, dtype=np.float64).reshape(4, 6)
    _torch_zip(tmp_path / "d.pt", d, storage="DoubleStorage", stride=(1, 4))  # a transposed view
    np.testing.assert_array_equal(safe_pickle.load_torch_zip(tmp_path / "d.pt"),
                                  np.lib.stride_tricks.as_strided(d.ravel(), (4, 6), (8, 32)))


def test_torch_zip_refuses_code_and_bad_files(tmp_path):
    a = np.zeros((2, 3), np.float32)
    _torch_zip(tmp_path / "evil.pt", a, extra_global=b"os\nsystem\n")
    with pytest.raises(InputError, match="os.system"):
        safe_pickle.load_torch_zip(tmp_path / "evil.pt")
    (tmp_path / "legacy.pt").write_bytes(pickle.dumps(a))
    with pytest.raises(InputError, match="not a torch zip"):
        safe_pickle.load_torch_zip(tmp_path / "legacy.pt")
    _torch_zip(tmp_path / "big.pt", a)
    with zipfile.ZipFile(tmp_path / "big.pt") as z, zipfile.ZipFile(tmp_path / "trunc.pt", "w") as w:
        w.writestr("archive/data.pkl", z.read("archive/data.pkl").replace(b"J\x06\x00\x00\x00t", b"J\x60\x00\x00\x00t"))
        w.writestr("archive/data/0", z.read("archive/data/0"))
    with pytest.raises(InputError):
        safe_pickle.load_torch_zip(tmp_path / "trunc.pt")


def test_shared_transpose_pt(shared_data):
    folder = shared_data / "real-imu" / "transpose_example"
    ori = safe_pickle.load_torch_zip(folder / "ori.pt")
    with np.load(folder / "transpose_example_6imu.npz", allow_pickle=False) as d:
        np.testing.assert_array_equal(ori, d["ori"])
        np.testing.assert_array_equal(safe_pickle.load_torch_zip(folder / "acc.pt"), d["acc"])
