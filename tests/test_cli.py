"""Command-line surface: help, argument errors, one-line errors with exit status 2."""

import subprocess
import sys

import pytest

from imupose.apps import cli


def test_help_lists_every_command(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for cmd in ("demo", "prepare", "info", "train", "evaluate", "predict", "calibrate", "bench"):
        assert cmd in out


def test_unknown_set_key_is_a_one_line_error(tmp_path, capsys):
    rc = cli.main(["train", "--config", "tiny", "--workdir", str(tmp_path / "w"), "--set", "model.nope=1"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and "nope" in err
    assert "Traceback" not in err
    assert not (tmp_path / "w").exists()


def test_bad_window_argument_is_rejected(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["evaluate", "--checkpoint", "x", "--data", "y", "--window", "130"])
    assert e.value.code == 2
    assert "--window" in capsys.readouterr().err


def test_console_script_entry_point_runs():
    out = subprocess.run([sys.executable, "-m", "imupose.apps.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "imupose" in out.stdout
