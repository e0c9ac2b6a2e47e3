"""imupose.core.fileio: the atomic writer leaves the old file or the whole new one; read_json's one-line errors."""

import json
import os

import pytest

from imupose.core import fileio
from imupose.core.errors import InputError


def test_atomic_write_replaces_whole_file_and_creates_folder(tmp_path):
    p = tmp_path / "new" / "out.json"
    assert fileio.write_text_atomic(p, '{"a": 1}\n') == p
    assert fileio.read_json(p) == {"a": 1}
    fileio.write_text_atomic(p, '{"a": 2}\n')
    assert json.loads(p.read_text()) == {"a": 2}
    assert os.listdir(p.parent) == ["out.json"]


def test_atomic_write_failure_keeps_old_file_and_no_temp(tmp_path):
    p = tmp_path / "out.npz"
    p.write_text("old")
    seen = []

    def write(tmp):
        seen.append(tmp)
        with open(tmp, "w") as f:
            f.write("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        fileio.atomic_write(p, write)
    assert p.read_text() == "old"
    assert seen[0].endswith(".npz") and os.path.dirname(seen[0]) == str(tmp_path)
    assert sorted(os.listdir(tmp_path)) == ["out.npz"]


def test_read_json_errors_name_the_file(tmp_path):
    with pytest.raises(InputError, match="missing.json: file not found"):
        fileio.read_json(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="bad.json: not a calibration JSON file"):
        fileio.read_json(bad, "a calibration JSON file")
    with pytest.raises(InputError, match="nothing.bin: cannot read"):
        fileio.read_bytes(tmp_path / "nothing.bin")
