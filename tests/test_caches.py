"""The `imupose` command's caches (`apps/caches.py`): JAX's persistent compilation cache unless the user chose."""

import pathlib
import subprocess
import sys

import pytest

from imupose.apps import caches


def test_compilation_cache_under_imupose_cache(tmp_path):
    env = {"IMUPOSE_CACHE": str(tmp_path)}
    assert caches.use_compilation_cache(env) == tmp_path / "jax"
    assert env["JAX_COMPILATION_CACHE_DIR"] == str(tmp_path / "jax")
    assert env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] == caches.MIN_COMPILE_SECONDS


def test_users_setting_and_opt_out_win(tmp_path):
    mine = {"IMUPOSE_CACHE": str(tmp_path), "JAX_COMPILATION_CACHE_DIR": "/elsewhere"}
    assert caches.use_compilation_cache(mine) is None and mine["JAX_COMPILATION_CACHE_DIR"] == "/elsewhere"
    off = {"IMUPOSE_CACHE": str(tmp_path), caches.OPT_OUT: "0"}
    assert caches.use_compilation_cache(off) is None and "JAX_COMPILATION_CACHE_DIR" not in off
    assert caches.cache_dir({}) == pathlib.Path.home() / ".cache" / "imupose"


@pytest.mark.slow
def test_console_entry_point_fills_the_cache(tmp_path):
    """A real `python -m imupose` process that compiles something leaves programs in IMUPOSE_CACHE/jax."""
    code = ("import sys; from imupose import __main__ as m; import imupose.apps.cli as cli; "
            "cli.main = lambda: (__import__('jax').jit(lambda x: (x @ x.T).sum())("
            "__import__('jax').numpy.ones((512, 512))).block_until_ready(), 0)[1]; sys.exit(m.console_main())")
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path), "IMUPOSE_CACHE": str(tmp_path / "c"),
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0", "IMUPOSE_HUGEPAGES": "0"}
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=120)
    assert any((tmp_path / "c" / "jax").iterdir())
