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


def write_model_manifest(root, *, also: dict | None = None) -> pathlib.Path:
    """Records size and sha256 of the `MODEL_FILES` present in `root`; returns the record's path.

    `also` ({rel: {"size", "sha256"}}, for `replace_recorded`) makes the record accept that content of `rel` as
    well as the current one (or its absence): the record of a replacement in progress.
    """
    root = pathlib.Path(root)
    files = {rel: {"size": (root / rel).stat().st_size, "sha256": sha256(root / rel)}
             for rel in MODEL_FILES if (root / rel).is_file()}
    for rel, new in (also or {}).items():
        files[rel] = {"any_of": [files.get(rel, {"missing": True}), new]}
    return fileio.write_text_atomic(root / MODEL_MANIFEST,
                                    json.dumps({"format": FORMAT, "files": files}, indent=1, sort_keys=True) + "\n")


def replace_recorded(root, path, text: str) -> pathlib.Path:
    """Writes `text` to `path` (a `MODEL_FILES` file of model directory `root`) and updates `root`'s record so that
    a kill at any moment leaves the old pair or the new pair, never a file its record refuses: the record first
    accepts the old and the new content, then the file is replaced (atomically), then the record names only the
    new one. Without a record (older directories), only the file is written. Returns `path`.
    """
    root, path = pathlib.Path(root), pathlib.Path(path)
    rel = path.relative_to(root).as_posix() if path.is_relative_to(root) else None
    if rel in MODEL_FILES and (root / MODEL_MANIFEST).is_file():
        data = text.encode("utf-8")
        write_model_manifest(root, also={rel: {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}})
    fileio.write_text_atomic(path, text)
    write_model_manifest(root)
    return path


def _matches(f: pathlib.Path, info: dict) -> bool:
    """Whether `f` is what the record entry `info` allows (a size and checksum; during a `replace_recorded`,
    {"any_of": [...]} of those or {"missing": true})."""
    options = info.get("any_of") if isinstance(info.get("any_of"), list) else [info]
    for opt in options:
        if not isinstance(opt, dict):
            continue
        if opt.get("missing") is True:
            if not f.is_file():
                return True
        elif f.is_file() and f.stat().st_size == opt.get("size") and sha256(f) == opt.get("sha256"):
            return True
    return False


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
        if _matches(f, info):
            continue
        if not f.is_file():
            raise InputError(f"{f}: missing (recorded in {MODEL_MANIFEST}); {hint}")
        raise InputError(f"{f}: does not match its record in {MODEL_MANIFEST} (edited, truncated or corrupt); "
                         f"{hint}")
