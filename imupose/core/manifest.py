"""Size and SHA-256 records of the files that change a model's predictions, checked before they are used.

A model directory (a training workdir, or a shipped/exported weights folder) holds `MODEL_MANIFEST`, which
records every file of `MODEL_FILES` present when it was written: the config (dropout, sizes), the sigma
calibration (scale, novelty term) and the weights. Loading refuses a directory where one of them was edited,
truncated, removed or added after the record was made. The writers that legitimately change them (training,
`save_sigma_scale`, `export_weights`) rewrite the record. Directories without a record (older versions) are not
checked. After an edit on purpose, delete the record (or re-export) to accept the new files.
"""

from __future__ import annotations

import hashlib
import json
import pathlib

from imupose.core import fileio
from imupose.core.errors import InputError

MODEL_MANIFEST = "imupose_model_files.json"
FORMAT = "imupose-model-files-v1"
# Relative to the model directory: what load_model reads to make a prediction.
MODEL_FILES = ("config.json", "calibration.json", "params.npz", "ckpt/config.json", "ckpt/model.json",
               "ckpt/calibration.json")


def sha256(path: pathlib.Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def write_model_manifest(root) -> pathlib.Path:
    """Records size and sha256 of the `MODEL_FILES` present in `root`; returns the record's path."""
    root = pathlib.Path(root)
    files = {rel: {"size": (root / rel).stat().st_size, "sha256": sha256(root / rel)}
             for rel in MODEL_FILES if (root / rel).is_file()}
    return fileio.write_text_atomic(root / MODEL_MANIFEST,
                                    json.dumps({"format": FORMAT, "files": files}, indent=1, sort_keys=True) + "\n")


def verify_model_files(root) -> None:
    """Checks the `MODEL_FILES` of `root` against its record (no record: nothing is checked).

    Raises:
      InputError: a recorded file is missing, has another size or checksum, a prediction-changing file was
        added after the record, or the record is unreadable; the message names the file.
    """
    root = pathlib.Path(root)
    m = root / MODEL_MANIFEST
    if not m.is_file():
        return
    rec = fileio.read_json(m, "a model files record", expect=dict)
    files = rec.get("files")
    if rec.get("format") != FORMAT or not isinstance(files, dict):
        raise InputError(f"{m}: not an imupose model files record")
    hint = f"restore it, or delete {m} to accept the current files"
    for rel in MODEL_FILES:
        f, info = root / rel, files.get(rel)
        if info is None:
            if f.is_file():
                raise InputError(f"{f}: added after the model's files were recorded in {MODEL_MANIFEST}; "
                                 f"remove it, or delete {m} to accept it")
            continue
        if not isinstance(info, dict):
            raise InputError(f"{m}: unreadable record for {rel}")
        if not f.is_file():
            raise InputError(f"{f}: missing (recorded in {MODEL_MANIFEST}); {hint}")
        if f.stat().st_size != info.get("size") or sha256(f) != info.get("sha256"):
            raise InputError(f"{f}: does not match its record in {MODEL_MANIFEST} (edited, truncated or corrupt); "
                             f"{hint}")
