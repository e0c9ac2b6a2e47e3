"""Train/val/test splits of motion banks that never move a clip when others are added.

A clip's split is decided by its *split key* (`split_key`: the member path inside an archive, or the file's base
name) and, in this order:

1. a recorded split: `prepare --splits-from BANK_OR_FILE` (a bank's meta.json, or a splits file written by
   `write_splits`), and by default the splits of the bank the shipped models were trained on
   (`SHIPPED_SPLITS`, Bandai ds1 + ds2 at 30 Hz, made by the rule of imupose <= 0.1 from the sorted list), so a
   new bank that holds those clips gives them the split the shipped models saw;
2. otherwise the per-name rule `assign_splits`: a seeded hash of the key, read as a number in [0, 1), compared with
   the cumulative split weights. It depends only on (key, seed, weights), so adding names never moves one.

Only for a bank so small that the rule leaves a split of nonzero weight empty is the clip whose hash lies nearest
that split's interval moved into it (so a 5-clip bank still has a val clip); its split is then recorded like any
other, and `--splits-from` keeps it when the bank grows.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence

import numpy as np

from imupose.core import errors, fileio
from imupose.io import archives

SPLITS = ("train", "val", "test")
SPLITS_FORMAT = "imupose-splits-v1"
SHIPPED_SPLITS = os.path.join(os.path.dirname(__file__), "splits_shipped.json")
DEFAULT_WEIGHTS = (70.0, 20.0, 10.0)


def split_weights(split) -> np.ndarray:
    """(3,) train/val/test weights normalised to sum 1; `InputError` unless three finite non-negative numbers."""
    try:
        w = np.asarray(split, np.float64)
    except (TypeError, ValueError):
        w = np.zeros(0)
    if w.shape != (3,) or not np.all(np.isfinite(w)) or np.any(w < 0) or w.max() <= 0:
        raise errors.InputError(f"split must be three finite non-negative weights, got {split!r}")
    w = w / w.max()  # first, so that 1e308s do not overflow the sum
    return w / w.sum()


def split_key(name: str) -> str:
    """The part of a sequence name that decides its split: the member path inside an archive, or the file's base
    name, so moving the data elsewhere keeps the split."""
    head, sep, tail = name.rpartition(":")
    if sep and archives.is_archive(head):
        return tail
    return os.path.basename(name)


def name_hash(key: str, seed: int = 0) -> float:
    """A number in [0, 1) from (seed, key): the per-name rule's draw."""
    h = hashlib.sha1(f"{seed}\0{key}".encode()).hexdigest()
    return int(h[:15], 16) / float(16**15)


def assign_splits(names: Sequence[str], split=DEFAULT_WEIGHTS, seed: int = 0) -> np.ndarray:
    """(S,) int8 split ids (0 train, 1 val, 2 test) by the per-name rule (module docstring).

    A name's split depends only on (name, seed, split), except in a bank so small that a split of nonzero weight
    would be empty: then the name whose hash lies nearest that split's interval is moved into it.
    """
    return _assign(list(names), split, seed, {})


def cut_splits(names: Sequence[str], split=DEFAULT_WEIGHTS, seed: int = 0) -> np.ndarray:
    """(S,) int8 split ids in exact proportion: names ordered by their seeded hash and cut (imupose <= 0.1's rule for
    every bank). Adding names moves others, so only in-memory sets use it (`bank.MemoryBank`: procedural motion,
    tests), where the proportions of a few clips matter more than stability."""
    w = split_weights(split)
    S = len(names)
    order = np.argsort([name_hash(n, seed) for n in names], kind="stable")
    n_train = int(round(S * w[0]))
    n_val = int(round(S * (w[0] + w[1]))) - n_train
    out = np.full(S, 2, np.int8)
    out[order[:n_train]] = 0
    out[order[n_train:n_train + n_val]] = 1
    return out


def _assign(keys: list[str], split, seed: int, recorded: Mapping[str, str]) -> np.ndarray:
    w = split_weights(split)
    u = np.array([name_hash(k, seed) for k in keys], np.float64)
    out = np.searchsorted(np.cumsum(w)[:2], u, side="right").astype(np.int8)  # u < w0: 0, < w0 + w1: 1, else 2
    movable = np.ones(len(keys), bool)
    for i, k in enumerate(keys):
        if k in recorded:
            out[i], movable[i] = SPLITS.index(recorded[k]), False
    return _fill_empty(out, u, w, movable)


def _fill_empty(out: np.ndarray, u: np.ndarray, w: np.ndarray, movable: np.ndarray) -> np.ndarray:
    """Moves, into each empty split of nonzero weight, the movable clip whose hash lies nearest its interval
    (never emptying another split)."""
    lo = np.concatenate([[0.0], np.cumsum(w)[:2]])
    hi = np.cumsum(w)
    for k in np.argsort(-w, kind="stable"):  # the heaviest split first
        if w[k] <= 0 or np.any(out == k):
            continue
        counts = np.bincount(out, minlength=3)
        donors = np.nonzero(movable & (counts[out] > 1))[0]
        if donors.size == 0:
            continue
        dist = np.maximum(lo[k] - u[donors], 0) + np.maximum(u[donors] - hi[k], 0)
        out[donors[int(np.argmin(dist))]] = k
    return out


def read_splits(path) -> dict[str, str]:
    """{split key: "train" | "val" | "test"} recorded in a bank (its directory or meta.json) or a splits file."""
    path = os.fspath(path)
    meta_path = os.path.join(path, "meta.json") if os.path.isdir(path) else path
    doc = fileio.read_json(meta_path, "a motion bank's meta.json or a splits file")
    if isinstance(doc, dict) and doc.get("format") == "imupose-bank":
        seqs = doc.get("sequences")
        if not isinstance(seqs, list):
            raise errors.InputError(f"{meta_path}: bank meta.json without a sequence list")
        pairs = [(s.get("name"), s.get("split")) for s in seqs if isinstance(s, dict)]
        rec = {split_key(str(n)): sp for n, sp in pairs if isinstance(n, str)}
    elif isinstance(doc, dict) and doc.get("format") == SPLITS_FORMAT:
        rec = doc.get("splits")
    else:
        raise errors.InputError(f"{meta_path}: neither a motion bank nor an {SPLITS_FORMAT} file")
    if not isinstance(rec, dict) or not all(isinstance(k, str) and v in SPLITS for k, v in rec.items()):
        raise errors.InputError(f"{meta_path}: splits must map clip names to train, val or test")
    return rec


def write_splits(path, record: Mapping[str, str], note: str = "") -> None:
    """Writes {split key: split} as an `imupose-splits-v1` file (sorted, one clip a line)."""
    body = {"format": SPLITS_FORMAT, "note": note, "splits": dict(sorted(record.items()))}
    fileio.write_text_atomic(path, json.dumps(body, indent=0) + "\n")


def shipped_splits() -> dict[str, str]:
    """The recorded splits of the shipped models' training bank (`SHIPPED_SPLITS`)."""
    return read_splits(SHIPPED_SPLITS)


def resolve_splits(names: Sequence[str], split=DEFAULT_WEIGHTS, seed: int = 0,
                   recorded: Mapping[str, str] | None = None) -> tuple[np.ndarray, int]:
    """(S,) int8 split ids for sequence names, and how many came from `recorded` ({split key: split}).

    Recorded clips keep their split; the others get `assign_splits` (over the new names only, so a recorded bank's
    size never moves them).
    """
    keys = [split_key(n) for n in names]
    recorded = recorded or {}
    return _assign(keys, split, seed, recorded), sum(k in recorded for k in keys)
