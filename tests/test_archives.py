"""Archive iteration: tar, tar.gz, tar.xz, zip, directories; unsafe member names."""

import io
import os
import tarfile
import zipfile

import pytest

from imupose.core import errors
from imupose.io import archives

FILES = {"a/one.bvh": b"one", "a/b/two.npz": b"two", "readme.txt": b"skip me",
         "a/shape.npz": b"AMASS betas only"}


def _tar(path, mode, files):
    with tarfile.open(path, mode) as tf:
        for name, data in files.items():
            ti = tarfile.TarInfo(name)
            ti.size = len(data)
            tf.addfile(ti, io.BytesIO(data))
    return path


def _zip(path, files):
    with zipfile.ZipFile(path, "w") as zf:
        for name, data in files.items():
            zf.writestr(name, data)
    return path


@pytest.mark.parametrize("suffix, mode", [(".tar", "w"), (".tar.gz", "w:gz"), (".tar.xz", "w:xz"), (".zip", None)])
def test_archive_members(tmp_path, suffix, mode):
    p = tmp_path / f"x{suffix}"
    _zip(p, FILES) if mode is None else _tar(p, mode, FILES)
    got = list(archives.iter_members([p]))
    assert all(isinstance(m, archives.Member) for m in got)
    assert {m.name: m.data for m in got} == {f"{p}:a/one.bvh": b"one", f"{p}:a/b/two.npz": b"two"}
    assert [m.kind for m in got] == ["bvh", "npz"]
    assert list(tmp_path.iterdir()) == [p]  # nothing unpacked


@pytest.mark.parametrize("bad", ["../evil.bvh", "/abs/evil.bvh", "a/../../evil.bvh"])
def test_unsafe_names_rejected(tmp_path, bad):
    for p in (_tar(tmp_path / "x.tar", "w", {bad: b"x", "ok.bvh": b"y"}), _zip(tmp_path / "x.zip", {bad: b"x", "ok.bvh": b"y"})):
        got = list(archives.iter_members([p]))
        skipped = [m for m in got if isinstance(m, archives.Skipped)]
        assert len(skipped) == 1 and "unsafe" in skipped[0].reason
        assert [m.name for m in got if isinstance(m, archives.Member)] == [f"{p}:ok.bvh"]


def test_directory_and_files(tmp_path):
    (tmp_path / "d" / "e").mkdir(parents=True)
    (tmp_path / "d" / "z.bvh").write_bytes(b"z")
    (tmp_path / "d" / "e" / "y.npz").write_bytes(b"y")
    (tmp_path / "d" / "notes.txt").write_bytes(b"n")
    _tar(tmp_path / "d" / "e" / "in.tar.gz", "w:gz", {"m.bvh": b"m"})
    got = list(archives.iter_members([tmp_path / "d"]))
    names = [m.name.replace(str(tmp_path), "") for m in got]
    assert names == ["/d/z.bvh", "/d/e/in.tar.gz:m.bvh", "/d/e/y.npz"]
    with pytest.raises(errors.InputError, match="no such file"):
        list(archives.iter_members([tmp_path / "missing"]))


def test_corrupt_archive_is_skipped(tmp_path):
    p = tmp_path / "broken.tar.xz"
    _tar(p, "w:xz", {f"f{i}.bvh": os.urandom(20000) for i in range(3)})
    p.write_bytes(p.read_bytes()[:30000])
    got = list(archives.iter_members([p]))
    assert isinstance(got[-1], archives.Skipped) and "cannot read archive" in got[-1].reason
