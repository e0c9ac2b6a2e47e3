"""The huge-page re-exec decision (imupose.apps.hugepages) and the re-exec itself."""

import os
import platform
import subprocess
import sys

import pytest

from imupose.apps import hugepages

GLIBC = ("glibc", "2.36")


def test_reexec_env_adds_the_tunable_once():
    env = hugepages.reexec_env({"PATH": "/bin"}, "madvise", GLIBC)
    assert env == {"PATH": "/bin", "GLIBC_TUNABLES": hugepages.TUNABLE}
    assert hugepages.reexec_env(env, "madvise", GLIBC) is None  # the re-executed process does not loop


def test_reexec_env_keeps_other_tunables():
    env = hugepages.reexec_env({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}, "madvise", GLIBC)
    assert env["GLIBC_TUNABLES"] == f"glibc.malloc.arena_max=2:{hugepages.TUNABLE}"


@pytest.mark.parametrize(
    "environ, thp, libc",
    [
        ({hugepages.OPT_OUT: "0"}, "madvise", GLIBC),  # opted out
        ({}, "always", GLIBC),  # huge pages without asking
        ({}, "never", GLIBC),  # none to be had
        ({}, "", GLIBC),  # THP mode unknown
        ({}, "madvise", ("glibc", "2.34")),  # tunable not there yet
        ({}, "madvise", ("", "")),  # not glibc (musl, macOS)
        ({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}, "madvise", GLIBC),  # the user's own choice wins
    ],
)
def test_reexec_env_leaves_the_process_alone(environ, thp, libc):
    assert hugepages.reexec_env(environ, thp, libc) is None


def test_thp_mode_reads_the_bracketed_choice(tmp_path):
    f = tmp_path / "enabled"
    f.write_text("always [madvise] never\n")
    assert hugepages.thp_mode(f) == "madvise"
    assert hugepages.thp_mode(tmp_path / "missing") == ""


@pytest.mark.parametrize("opt_out", [False, True])
def test_maybe_reexec_restarts_with_the_tunable(opt_out):
    code = "import os; from imupose.apps import hugepages; hugepages.maybe_reexec(); print(os.environ.get('GLIBC_TUNABLES', ''))"
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", hugepages.OPT_OUT)}
    if opt_out:
        env[hugepages.OPT_OUT] = "0"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    expected = None if opt_out else hugepages.reexec_env(env, hugepages.thp_mode(), platform.libc_ver())
    want = expected["GLIBC_TUNABLES"] if expected and sys.platform.startswith("linux") else ""
    assert out.strip() == want
