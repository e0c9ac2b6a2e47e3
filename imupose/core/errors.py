"""The one exception type the CLI turns into a one-line message and exit status 2, and file readers
that raise it."""

import json
import os


class InputError(ValueError):
    """A problem with user input (file, argument, shape); the message names it and the problem."""


def read_bytes(path) -> bytes:
    """The bytes of a file, or an `InputError` naming it."""
    where = os.fspath(path)
    try:
        with open(where, "rb") as f:
            return f.read()
    except OSError as e:
        raise InputError(f"{where}: cannot read ({e.strerror or e})") from None


def read_json(path, what: str = "a JSON file"):
    """A parsed JSON file, or an `InputError` naming it and saying what it should have been
    (`what` reads after "not": e.g. "a calibration JSON file")."""
    where = os.fspath(path)
    try:
        with open(where, encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        raise InputError(f"{where}: file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{where}: not {what} ({e})") from None
