"""The clips a model was trained and selected on, recorded beside it (`clips.json`), and the overlap check that
`imupose evaluate` runs against it (a test clip the model trained or selected on inflates its scores).

A record lists, per bank a training run used, the split keys (`data.splits.split_key`: archive member paths or file
names, so moving the data keeps them) of its train and val clips. A run that continues or fine-tunes another model
inherits that model's entries, so a shipped model's record covers all its phases. The fingerprint (SHA-256 of the
sorted keys, train and val) names the training data on a model card.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib

from imupose.core import errors, fileio
from imupose.data import splits as splits_lib

RECORD = "clips.json"
FORMAT = "imupose-clips-v1"


def fingerprint(keys) -> str:
    """SHA-256 (hex, first 16 digits) of the sorted, distinct clip keys."""
    return hashlib.sha256("\n".join(sorted(set(keys))).encode()).hexdigest()[:16]


def bank_entry(bank, label: str | None = None) -> dict:
    """One bank's entry: its label (path), rate, and the split keys of its train and val clips."""
    keys = {s: sorted(splits_lib.split_key(bank.names[i]) for i in bank.split(s)) for s in ("train", "val")}
    return {"bank": label or str(getattr(bank, "path", "memory")), "fps": float(bank.fps),
            "train": keys["train"], "val": keys["val"], "fingerprint": fingerprint(keys["train"] + keys["val"])}


def read(model_dir) -> dict | None:
    """The record of a model directory (workdir or exported weights), or None when it has none."""
    f = pathlib.Path(model_dir) / RECORD
    if not f.is_file():
        return None
    doc = fileio.read_json(f, "a clips record (clips.json)", expect=dict)
    entries = doc.get("entries")
    if doc.get("format") != FORMAT or not isinstance(entries, list) or not all(
            isinstance(e, dict) and isinstance(e.get("train"), list) and isinstance(e.get("val"), list)
            for e in entries):
        raise errors.InputError(f"{f}: not an {FORMAT} record")
    return doc


def write(model_dir, entries: list[dict]) -> pathlib.Path:
    """Writes the record (entries of `bank_entry`, the newest last) with the fingerprint of all of them."""
    keys = [k for e in entries for k in (*e["train"], *e["val"])]
    doc = {"format": FORMAT, "fingerprint": fingerprint(keys), "entries": entries}
    return fileio.write_text_atomic(pathlib.Path(model_dir) / RECORD, json.dumps(doc, indent=0) + "\n")


def record_training(workdir, bank, inherit_from=None) -> pathlib.Path | None:
    """Records `bank`'s train and val clips for a run in WORKDIR, after the entries of the model it starts from
    (`inherit_from`: a model directory) and those already there (a resumed run). Procedural data is not recorded."""
    if not hasattr(bank, "path"):
        return None
    entries = []
    if inherit_from is not None and os.path.isdir(inherit_from):
        rec = read(inherit_from) or read(pathlib.Path(inherit_from).parent)
        entries += rec["entries"] if rec else []
    rec = read(workdir)
    for e in rec["entries"] if rec else []:
        if e not in entries:
            entries.append(e)
    new = bank_entry(bank)
    if new not in entries:
        entries.append(new)
    return write(workdir, entries)


def used_keys(record: dict | None) -> set[str]:
    """Split keys of every clip the record's model trained or selected on."""
    return {k for e in (record or {}).get("entries", []) for k in (*e["train"], *e["val"])}


def overlap(record: dict | None, names) -> list[str]:
    """Names (as given) whose split key is among the record's train or val clips."""
    used = used_keys(record)
    return [n for n in names if splits_lib.split_key(n) in used]
