"""The package root's lazy public API (imupose/__init__.py) and the README's Python example."""

import importlib
import pathlib
import re
import subprocess
import sys

import pytest

import imupose

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)


def test_every_export_is_the_object_its_module_defines():
    assert set(imupose.__all__) == {"__version__", *imupose._EXPORTS}
    for name, (module, attr) in imupose._EXPORTS.items():
        assert getattr(imupose, name) is getattr(importlib.import_module(module), attr), name
        assert name in dir(imupose)
    assert imupose.geometry is importlib.import_module("imupose.geometry")
    with pytest.raises(AttributeError, match="no attribute 'predict'"):
        imupose.predict  # noqa: B018 (a typo must not import anything or return None)


def test_import_is_lazy_until_a_name_is_used():
    out = _run("import sys, imupose\n"
               "print(imupose.__version__, 'jax' in sys.modules)\n"
               "imupose.encode\n"
               "print('jax' in sys.modules, 'imupose.geometry.encodings' in sys.modules)")
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == [imupose.__version__, "False", "True", "True"]


def test_help_imports_no_jax():
    """`python -m imupose --help` (the console script's path, huge-pages re-exec included) imports no JAX:
    `-X importtime` lists every module imported, in the re-executed process too (sys.orig_argv keeps -X)."""
    out = subprocess.run([sys.executable, "-X", "importtime", "-m", "imupose", "--help"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "usage: imupose" in out.stdout
    imported = [line.rsplit("|", 1)[-1].strip() for line in out.stderr.splitlines() if line.startswith("import time:")]
    assert "imupose.apps.cli" in imported  # the listing is real
    assert not [m for m in imported if m.split(".")[0] in ("jax", "jaxlib", "flax", "optax")]


def _readme_example() -> tuple[str, list[str]]:
    """The README's Python example (the first python block under '## Python API') and its commented output."""
    section = README.read_text().split("## Python API", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    printed = re.search(r"^print\(.*\)\s+# (\(.*\)) (\(.*\)):", code, re.M)
    return code, [printed.group(1), printed.group(2)]


@pytest.mark.slow
def test_readme_example_runs_and_prints_what_it_says():
    code, expected = _readme_example()
    assert len(code.strip().splitlines()) <= 6
    out = _run(code)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == " ".join(expected)
