"""Motion banks: `prepare` (mocap files -> memory-mapped SMPL-24 bank), splits and samplers.

On-disk layout of a bank directory (all arrays `.npy`, opened with mmap_mode="r"):

  quat.npy     (N, 24, 4) float32  local joint rotations as unit quaternions wxyz (joint 0 =
                                   global pelvis orientation), all sequences concatenated
  trans.npy    (N, 3) float32      root translation, metres (SMPL `trans` semantics)
  index.npy    (S, 2) int64        per sequence: first frame in quat/trans, number of frames
  split.npy    (S,) int8           0 train, 1 val, 2 test
  max_angle.npy (S, 24) float32    per sequence and joint: largest local rotation angle (deg)
  meta.json                        format version, fps, settings, cache key, per-sequence name /
                                   source file / source fps / skeleton, skipped files, joint-angle
                                   report and flagged sequences

`prepare` streams: members are parsed in a process pool and appended to the arrays as they
arrive, so memory is bounded by a few sequences, not the data set. The bank is written into a
temporary sibling directory and renamed into place, so a failed run never leaves half a bank.
"""

from __future__ import annotations

import collections
import hashlib
import json
import math
import multiprocessing
import os
import shutil
import sys
import tempfile
import time
import warnings
from collections.abc import Iterator, Sequence

import numpy as np

from imupose.core import errors, fileio, limits, smpl
from imupose.data import splits as splits_lib
from imupose.data.batch import RawBatch
from imupose.data.splits import SPLITS, assign_splits, split_key  # noqa: F401 (re-exported)
from imupose.geometry import rotations_np
from imupose.io import archives, mocap, retarget_check
from imupose.io.motion import Motion

FORMAT_VERSION = 1
FLAG_ANGLE_DEG = 150.0  # exp-map outputs want joint angles well inside +-180 deg (Appendix B)


# --- per-file work (runs in worker processes; NumPy only) --------------------------------------


def _max_angles(q: np.ndarray) -> np.ndarray:
    """(T, 24, 4) unit quaternions -> (24,) largest rotation angle per joint, degrees."""
    w = np.clip(np.abs(q[..., 0]), 0.0, 1.0)
    return np.rad2deg(2.0 * np.arccos(w.min(axis=0))).astype(np.float32)


def _work(args):
    name, data, skeleton, fps, *more = args  # + (companion, on_check_fail) from `_results`
    companion, on_check_fail = (list(more) + [None, "auto"][len(more):])[:2]
    try:
        q, trans, src_fps, skel, check = mocap.convert_checked(name, data, skeleton, fps, companion)
        if check is not None and not check.ok and retarget_check.skips(on_check_fail, skel):
            return name, check.reason(), None
        q = q.astype(np.float32)
        return name, None, (q, trans.astype(np.float32), src_fps, skel, _max_angles(q),
                            None if check is None else check.summary())
    except errors.InputError as e:
        msg = str(e)
        prefix = f"{name}: "
        return name, (msg.removeprefix(prefix)), None
    except Exception as e:  # a bug or an odd file: skip it with the reason, never crash the run
        return name, f"{type(e).__name__}: {e}", None


# --- streaming .npy writer ---------------------------------------------------------------------

_HEADER_LEN = 128


class _NpyAppender:
    """Appends rows to a .npy file whose final length is unknown; the header is fixed at close."""

    def __init__(self, path: str, dtype, tail: tuple[int, ...]):
        self.path, self.dtype, self.tail, self.rows = path, np.dtype(dtype), tail, 0
        self.f = open(path, "wb")
        self.f.write(b"\0" * _HEADER_LEN)

    def append(self, arr: np.ndarray):
        arr = np.ascontiguousarray(arr, dtype=self.dtype)
        assert arr.shape[1:] == self.tail, (arr.shape, self.tail)
        self.f.write(arr.tobytes())
        self.rows += arr.shape[0]

    def close(self):
        shape = (self.rows,) + self.tail
        d = f"{{'descr': '{self.dtype.str}', 'fortran_order': False, 'shape': {shape!r}, }}"
        head = d.encode("latin1")
        pad = _HEADER_LEN - 10 - len(head) - 1
        assert pad >= 0
        self.f.seek(0)
        self.f.write(b"\x93NUMPY\x01\x00" + (_HEADER_LEN - 10).to_bytes(2, "little")
                     + head + b" " * pad + b"\n")
        self.f.close()


# --- prepare -----------------------------------------------------------------------------------


DEFAULT_SPLITS = "default"


def _recorded_splits(splits_from, split, seed) -> dict[str, str]:
    """{split key: split} that `prepare` keeps (see its `splits_from`)."""
    if splits_from is None or (isinstance(splits_from, str) and splits_from.lower() == "none"):
        return {}
    default = (np.allclose(splits_lib.split_weights(split), splits_lib.split_weights(splits_lib.DEFAULT_WEIGHTS))
               and int(seed) == 0)
    rec = splits_lib.shipped_splits() if default else {}
    if not (isinstance(splits_from, str) and splits_from == DEFAULT_SPLITS):
        rec.update(splits_lib.read_splits(splits_from))
    return rec


def source_label(name: str) -> str:
    """A sequence's source, from its bank name: the archive's file name, else the folder holding the file."""
    head, sep, _ = name.rpartition(":")
    if sep and archives.is_archive(head):
        return os.path.basename(head)
    return os.path.basename(os.path.dirname(name)) or "."


def _cache_key(paths: list[str], fps, skeleton, split, seed, recorded=None, on_check_fail="auto") -> str:
    h = hashlib.sha256()
    files = []
    for p in paths:
        st = os.stat(p)
        files.append([os.path.abspath(p), st.st_size, st.st_mtime_ns])
    skel = os.fspath(skeleton) if isinstance(skeleton, os.PathLike) else skeleton
    if not isinstance(skel, (str, type(None))):
        skel = repr(skel)  # a JointMap object
    elif isinstance(skel, str) and os.path.isfile(skel):
        with open(skel, "rb") as f:
            skel = ["file", hashlib.sha256(f.read()).hexdigest()]
    settings = {"v": FORMAT_VERSION, "files": files, "fps": "source" if fps is None else float(fps), "skeleton": skel,
                "split": [float(x) for x in split], "seed": int(seed), "flag": FLAG_ANGLE_DEG}
    if recorded:  # banks built before recorded splits keep their key when nothing was recorded
        settings["recorded_splits"] = hashlib.sha256(json.dumps(recorded, sort_keys=True).encode()).hexdigest()
    if on_check_fail != "auto":  # the default leaves the keys of existing banks as they were
        settings["on_check_fail"] = on_check_fail
    h.update(json.dumps(settings, sort_keys=True).encode())
    return h.hexdigest()


def _progress(total_hint: int | None, enabled: bool):
    if not enabled or not sys.stderr.isatty():
        return None
    from tqdm import tqdm  # on use: the worker processes import this module

    return tqdm(total=total_hint, unit="file", desc="prepare", file=sys.stderr, leave=False)


def prepare(sources, out, *, fps: float | str = 60.0, skeleton="auto", split=(70, 20, 10), seed: int = 0,
            workers: int = 0, progress: bool = True, splits_from=DEFAULT_SPLITS, on_check_fail: str = "auto") -> dict:
    """Reads mocap files, retargets to SMPL-24, resamples to `fps` and writes a bank to `out`.

    Args:
      sources: files, directories, or .tar/.tar.gz/.tar.xz/.zip archives of .bvh/.npz.
      out: bank directory (replaced if it exists and the inputs changed).
      fps: target frame rate (slerp resampling, also downsampling), or "source": keep the files' own rate (the
        capture rate; 30 Hz for the Bandai sets), which all files must then share. The default stays 60 Hz
        so that existing banks and commands keep their meaning.
      skeleton: "auto" | "bandai" | "xsens" | "cmu" | "smpl" | joint map JSON path.
      split: train/val/test weights (by sequence; see `imupose.data.splits`).
      seed: split seed.
      splits_from: recorded splits that clips keep (`imupose.data.splits`): "default" (the shipped models' training
        bank, at the default split and seed; none otherwise), "none", or a bank / splits file (used together with
        the default record). New clips get the per-name rule, which never moves a clip when others are added.
      workers: parser processes; 0 = one per CPU, 1 = in this process.
      progress: show a progress bar on a terminal.
      on_check_fail: what to do with a file that fails the retargeting self-check (`io.retarget_check`): "skip",
        "keep", or "auto" (skip it when its joint map was detected by structure or given by the user, keep it
        when a built-in map retargeted it, so the banks of built-in skeletons stay as they were); either way it is
        reported (meta.json "retarget_check"). Skipping happens before the split is assigned.

    Returns:
      {"sequences", "frames", "fps", "split": {"train", "val", "test"}, "skipped": [{"file",
      "reason"}]}; when the inputs and settings match an existing bank, that bank is reused.

    Raises:
      InputError: no source exists or no file could be read (no bank is written).
    """
    if isinstance(fps, str) and fps.strip().lower() == "source":
        fps = None
    elif not (isinstance(fps, (int, float)) and math.isfinite(fps) and 0 < fps <= 10000):
        raise errors.InputError(f"--fps: must be > 0 and <= 10000 or 'source', got {fps}")
    splits_lib.split_weights(split)
    recorded = _recorded_splits(splits_from, split, seed)
    out = os.fspath(out)
    if os.path.isdir(os.path.dirname(os.path.abspath(out))):
        # First: a replacement of this bank that was killed half-way is undone (the old bank moved back).
        _remove_stale_temporaries(os.path.dirname(os.path.abspath(out)))
    paths = archives.list_sources(sources)
    if not paths:
        raise errors.InputError("no motion files found in " + ", ".join(map(str, sources)))
    skel = mocap.check_skeleton(skeleton)
    if on_check_fail not in retarget_check.POLICIES:
        raise errors.InputError(f"--on-check-fail: one of {', '.join(retarget_check.POLICIES)}, got {on_check_fail!r}")
    key = _cache_key(paths, fps, skeleton, split, seed, recorded, on_check_fail)
    meta_path = os.path.join(out, "meta.json")
    if os.path.isfile(meta_path):
        try:
            with open(meta_path) as f:
                if limits.loads_json(f.read(), meta_path).get("cache_key") == key:
                    return Bank(out).summary()
        except (OSError, ValueError, AttributeError, errors.InputError):
            pass
    if os.path.exists(out) and not _replaceable(out):
        raise errors.InputError(f"{out}: exists and is not a motion bank; refusing to replace it")
    parent = os.path.dirname(os.path.abspath(out)) or "."
    os.makedirs(parent, exist_ok=True)
    _remove_stale_temporaries(parent)
    tmp = tempfile.mkdtemp(prefix=f".bank-tmp-{os.getpid()}-", dir=parent)
    try:
        meta = _write_bank(tmp, paths, fps, skel, split, seed, workers, progress, recorded, on_check_fail)
        meta["settings"]["splits_from"] = str(os.fspath(splits_from)) if splits_from is not None else "none"
        meta["cache_key"] = key
        meta["settings"]["skeleton"] = (os.fspath(skeleton) if isinstance(skeleton, (str, os.PathLike))
                                        else getattr(skeleton, "name", str(skeleton)))
        with open(os.path.join(tmp, "meta.json"), "w") as f:
            f.write(fileio.dumps_json(meta, indent=1))
        if os.path.isdir(out):
            # Two renames: the old bank aside, the new one in. OLD_TARGET names where the old one belongs, so a kill
            # between them is recovered by the next prepare (`_remove_stale_temporaries` moves it back).
            old = tempfile.mkdtemp(prefix=f".bank-old-{os.getpid()}-", dir=parent)
            with open(os.path.join(old, OLD_TARGET), "w", encoding="utf-8") as f:
                f.write(os.path.basename(os.path.abspath(out)))
            os.rename(out, os.path.join(old, "bank"))
            try:
                os.rename(tmp, out)
            except BaseException:
                os.rename(os.path.join(old, "bank"), out)  # put the old bank back
                shutil.rmtree(old, ignore_errors=True)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, out)
        os.chmod(out, 0o777 & ~fileio.current_umask())  # mkdtemp made it 0700; the files inside follow the umask already
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    summary = Bank(out).summary()
    kept = meta["retarget_check"]["failed_kept"]
    if progress and kept:
        print(f"imupose prepare: warning: {len(kept)} sequence(s) failed the retargeting self-check and were kept "
              f"(listed in {meta_path})", file=sys.stderr)
    if progress and meta["flagged"]:
        print(f"imupose prepare: {len(meta['flagged'])} sequence(s) have a joint rotated beyond "
              f"{FLAG_ANGLE_DEG:.0f} deg (listed in {meta_path})", file=sys.stderr)
    return summary


STALE_AGE_S = 24 * 3600  # temporaries without a process id in their name (older imupose) count as stale after this


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


OLD_TARGET = "target"  # in a .bank-old-* folder: the name of the bank folder its bank/ came from


def _recover_old(path: str, parent: str) -> bool:
    """For a stale `.bank-old-*` folder: moves its bank back to where it came from when that place is empty (a
    kill between the two renames of a replacement) and returns True when the folder may go (nothing in it is
    the last copy of a bank); else False (it is kept, with a warning)."""
    held = os.path.join(path, "bank")
    if not os.path.isdir(held):
        return True  # killed before the first rename: the bank never moved
    try:
        with open(os.path.join(path, OLD_TARGET), encoding="utf-8") as f:
            name = f.read(4096).strip()
    except OSError:
        name = ""
    if not name or os.sep in name or name in (".", ".."):
        warnings.warn(f"{path}: kept the bank of an interrupted `imupose prepare` (it does not say where it belongs; "
                      f"move {held} back by hand)", stacklevel=4)
        return False
    target = os.path.join(parent, name)
    if os.path.isfile(os.path.join(target, "meta.json")):
        return True  # the replacement finished: the new bank is in place, the old one is obsolete
    if os.path.lexists(target):
        if not (os.path.isdir(target) and not os.path.islink(target) and not os.listdir(target)):
            warnings.warn(f"{path}: kept the bank of an interrupted `imupose prepare` ({target} is occupied; "
                          f"move {held} back by hand)", stacklevel=4)
            return False
        os.rmdir(target)
    os.rename(held, target)
    warnings.warn(f"{target}: restored the bank that an interrupted `imupose prepare` was replacing", stacklevel=4)
    return True


def _remove_stale_temporaries(parent: str) -> None:
    """Removes `.bank-tmp-PID-*` / `.bank-old-PID-*` folders in `parent` whose process is no longer running (a
    killed `prepare`), with a warning naming each. Only real directories of that name pattern are touched; ones
    without a PID (older imupose versions) only when older than `STALE_AGE_S`. A `.bank-old-*` folder still
    holding a bank whose place is empty (killed between the two renames of a replacement) is moved back first
    (`_recover_old`); its bank is never deleted unless the replacement finished."""
    try:
        entries = list(os.scandir(parent))
    except OSError:
        return
    for e in entries:
        if not e.name.startswith((".bank-tmp-", ".bank-old-")) or not e.is_dir(follow_symlinks=False):
            continue
        part = e.name.split("-")[2]
        if part.isdigit() and len(part) < 10:
            stale = int(part) != os.getpid() and not _pid_alive(int(part))
        else:
            try:
                stale = time.time() - e.stat(follow_symlinks=False).st_mtime > STALE_AGE_S
            except OSError:
                stale = False
        if stale and e.name.startswith(".bank-old-") and not _recover_old(e.path, parent):
            continue
        if stale:
            shutil.rmtree(e.path, ignore_errors=True)
            warnings.warn(f"{e.path}: removed the temporary folder of an interrupted `imupose prepare`", stacklevel=3)


def _replaceable(out: str) -> bool:
    """An existing `out` may be replaced only if it is an empty directory or an imupose bank."""
    if not os.path.isdir(out):
        return False
    if not os.listdir(out):
        return True
    try:
        with open(os.path.join(out, "meta.json")) as f:
            return limits.loads_json(f.read(), out).get("format") == "imupose-bank"
    except (OSError, ValueError, AttributeError):
        return False


def _results(members, skel, fps, workers: int, on_check_fail: str = "auto") -> Iterator[tuple]:
    """Yields (name, reason|None, payload|None) in input order, parsing in a process pool."""
    if workers == 0:
        workers = os.cpu_count() or 1
    if workers <= 1:
        for m in members:
            if isinstance(m, archives.Skipped):
                yield m.name, m.reason, None
            else:
                yield _work((m.name, m.data, skel, fps, m.companion, on_check_fail))
        return
    # 'spawn': the caller may have initialised JAX (threads), which must never be forked.
    ctx = multiprocessing.get_context("spawn")
    max_inflight = 8 * workers  # bounds memory: at most this many members' bytes in flight
    with ctx.Pool(workers) as pool:
        pending: collections.deque = collections.deque()
        for m in members:
            if isinstance(m, archives.Skipped):
                pending.append(m)
            else:
                pending.append(pool.apply_async(_work, ((m.name, m.data, skel, fps, m.companion, on_check_fail),)))
            while len(pending) > max_inflight or (pending and isinstance(pending[0], archives.Skipped)):
                yield _resolve(pending.popleft())
        while pending:
            yield _resolve(pending.popleft())


def _resolve(item):
    if isinstance(item, archives.Skipped):
        return item.name, item.reason, None
    return item.get()


def _write_bank(tmp, paths, fps, skel, split, seed, workers, progress, recorded=None, on_check_fail="auto") -> dict:
    qw = _NpyAppender(os.path.join(tmp, "quat.npy"), np.float32, (24, 4))
    tw = _NpyAppender(os.path.join(tmp, "trans.npy"), np.float32, (3,))
    seqs, skipped, index, maxang = [], [], [], []
    bar = _progress(None, progress)
    try:
        for name, reason, payload in _results(archives.iter_members(paths), skel, fps, workers, on_check_fail):
            if bar is not None:
                bar.update(1)
            if payload is None:
                skipped.append({"file": name, "reason": reason})
                continue
            q, trans, src_fps, skel_name, ang, check = payload
            index.append((qw.rows, q.shape[0]))
            qw.append(q)
            tw.append(trans)
            maxang.append(ang)
            seqs.append({"name": name, "source": source_label(name), "source_fps": src_fps, "skeleton": skel_name})
            if check is not None:
                seqs[-1]["retarget_check"] = check
    finally:
        if bar is not None:
            bar.close()
        qw.close()
        tw.close()
    if not seqs:
        detail = "; ".join(f"{s['file']}: {s['reason']}" for s in skipped[:3])
        raise errors.InputError(f"no usable motion in the sources ({len(skipped)} file(s) failed"
                                + (f": {detail}" if detail else "") + ")")
    if fps is None:  # --fps source: one bank, one rate
        rates = sorted({round(float(s["source_fps"]), 6) for s in seqs})
        if len(rates) > 1:
            raise errors.InputError(f"--fps source: the files have different rates ({', '.join(f'{r:g}' for r in rates)} "
                                    "Hz); give one with --fps")
        fps = rates[0]
    names = [s["name"] for s in seqs]
    split_ids, n_recorded = splits_lib.resolve_splits(names, split, seed, recorded)
    np.save(os.path.join(tmp, "index.npy"), np.asarray(index, np.int64).reshape(-1, 2))
    np.save(os.path.join(tmp, "split.npy"), split_ids)
    ang = np.stack(maxang).astype(np.float32)
    np.save(os.path.join(tmp, "max_angle.npy"), ang)
    flagged = []
    for i in np.nonzero(ang[:, 1:].max(axis=1) > FLAG_ANGLE_DEG)[0]:
        j = 1 + int(np.argmax(ang[i, 1:]))
        flagged.append({"sequence": int(i), "name": names[i], "joint": smpl.JOINT_NAMES[j],
                        "angle_deg": round(float(ang[i, j]), 1)})
    for s, sid in zip(seqs, split_ids):
        s["split"] = SPLITS[int(sid)]
    return {
        "format": "imupose-bank", "version": FORMAT_VERSION, "fps": float(fps),
        "settings": {"split": [float(x) for x in split], "seed": int(seed), "fps": float(fps),
                     "sources": [os.path.abspath(p) for p in paths], "recorded_splits_used": n_recorded},
        "sequences": seqs, "skipped": skipped,
        "joint_max_angle_deg": {n: round(float(a), 2) for n, a in zip(smpl.JOINT_NAMES, ang.max(axis=0))},
        "flag_threshold_deg": FLAG_ANGLE_DEG, "flagged": flagged,
        "retarget_check": _check_report(seqs, skipped, on_check_fail),
    }


def _check_report(seqs, skipped, on_check_fail) -> dict:
    """The self-check's per-file outcome for meta.json (the per-sequence details sit in "sequences")."""
    return {"on_fail": on_check_fail, "position_tol": retarget_check.POSITION_TOL,
            "hinge_tol": retarget_check.HINGE_TOL,
            "checked": sum("retarget_check" in s for s in seqs),
            "failed_kept": [s["name"] for s in seqs if not s.get("retarget_check", {}).get("ok", True)],
            "failed_skipped": [s["file"] for s in skipped
                               if str(s["reason"]).startswith("retarget self-check failed")]}


# --- reading banks -----------------------------------------------------------------------------


class _BankBase:
    """Shared interface of `Bank` and `MemoryBank`."""

    fps: float
    names: list[str]
    lengths: np.ndarray
    split_ids: np.ndarray
    skipped: list

    def __len__(self) -> int:
        return len(self.names)

    def split(self, name: str) -> list[int]:
        """Sequence indices of split `name` ("train", "val", "test")."""
        if name not in SPLITS:
            raise errors.InputError(f"unknown split {name!r}; choose train, val or test")
        return [int(i) for i in np.nonzero(self.split_ids == SPLITS.index(name))[0]]

    def summary(self) -> dict:
        return {
            "sequences": len(self),
            "frames": int(np.sum(self.lengths)),
            "fps": float(self.fps),
            "split": {s: int(np.sum(self.split_ids == k)) for k, s in enumerate(SPLITS)},
            "skipped": list(self.skipped),
        }

    def frames(self, i: int, start: int = 0, stop: int | None = None) -> np.ndarray:
        """(n, 24, 3, 3) float32 local rotations of frames [start, stop) of sequence i."""
        raise NotImplementedError

    def motion(self, i: int) -> Motion:
        raise NotImplementedError


class Bank(_BankBase):
    """A prepared bank directory (memory-mapped; see the module docstring for the layout)."""

    def __init__(self, path):
        self.path = os.fspath(path)
        meta_path = os.path.join(self.path, "meta.json")
        if not os.path.exists(self.path):
            raise errors.InputError(f"{self.path}: no such motion bank (make one with `imupose prepare SRC --out {self.path}`)")
        try:
            with open(meta_path) as f:
                self.meta = limits.loads_json(f.read(), meta_path, "a bank meta.json")
        except FileNotFoundError:
            raise errors.InputError(f"{self.path}: not a motion bank (no meta.json)") from None
        except (OSError, ValueError) as e:
            raise errors.InputError(f"{self.path}: unreadable bank meta.json ({e})") from None
        if not isinstance(self.meta, dict) or self.meta.get("format") != "imupose-bank":
            raise errors.InputError(f"{self.path}: not an imupose motion bank")
        try:
            self.quat = np.load(os.path.join(self.path, "quat.npy"), mmap_mode="r", allow_pickle=False)
            self.trans = np.load(os.path.join(self.path, "trans.npy"), mmap_mode="r", allow_pickle=False)
            self.index = np.load(os.path.join(self.path, "index.npy"), allow_pickle=False)
            self.split_ids = np.load(os.path.join(self.path, "split.npy"), allow_pickle=False)
        except (OSError, ValueError, EOFError) as e:
            raise errors.InputError(f"{self.path}: damaged bank ({e})") from None
        try:
            self.fps = float(self.meta["fps"])
            self.names = [str(s["name"]) for s in self.meta["sequences"]]
        except (KeyError, TypeError, ValueError) as e:
            raise errors.InputError(f"{self.path}: damaged bank meta.json (bad or missing {e})") from None
        self._check_arrays()
        self.lengths = self.index[:, 1].copy()
        self.skipped = self.meta.get("skipped", [])

    def _check_arrays(self) -> None:
        """The arrays agree with each other and with meta.json (a truncated or mixed-up bank fails here)."""
        q, t, idx, sp, S = self.quat, self.trans, self.index, self.split_ids, len(self.names)
        problem = None
        if q.ndim != 3 or q.shape[1:] != (24, 4):
            problem = f"quat.npy is {q.shape}, expected (N, 24, 4)"
        elif t.shape != (q.shape[0], 3):
            problem = f"trans.npy is {t.shape}, expected ({q.shape[0]}, 3)"
        elif idx.shape != (S, 2) or not np.issubdtype(idx.dtype, np.integer):
            problem = f"index.npy is {idx.shape} {idx.dtype}, expected ({S}, 2) integers for {S} sequences"
        elif sp.shape != (S,) or not np.all((sp >= 0) & (sp < len(SPLITS))):
            problem = f"split.npy is {sp.shape} or has ids outside 0..2, expected ({S},)"
        elif S and (np.any(idx[:, 0] < 0) or np.any(idx[:, 1] <= 0) or np.any(idx.sum(axis=1) > q.shape[0])):
            problem = f"index.npy points outside the {q.shape[0]} frames of quat.npy"
        elif not (np.isfinite(self.fps) and self.fps > 0):
            problem = f"meta.json fps is {self.fps}"
        if problem:
            raise errors.InputError(f"{self.path}: damaged bank ({problem}); re-run `imupose prepare`")

    def max_angles(self) -> np.ndarray:
        """(S, 24) float32 largest rotation angle per sequence and joint (degrees)."""
        return np.load(os.path.join(self.path, "max_angle.npy"), allow_pickle=False)

    def _range(self, i, start, stop):
        off, n = (int(v) for v in self.index[i])
        stop = n if stop is None else min(stop, n)
        return off + start, off + stop

    def frames(self, i, start=0, stop=None):
        a, b = self._range(i, start, stop)
        return rotations_np.quat_to_matrix(self.quat[a:b]).astype(np.float32)

    def motion(self, i: int) -> Motion:
        a, b = self._range(i, 0, None)
        s = self.meta["sequences"][i]
        return Motion(rot=self.frames(i), fps=self.fps, name=s["name"],
                      trans=np.array(self.trans[a:b], np.float32), source_fps=s.get("source_fps"))


class MemoryBank(_BankBase):
    """In-memory motions with the `Bank` interface (procedural data, tests)."""

    def __init__(self, motions: Sequence[Motion], split=(70, 20, 10), seed: int = 0):
        if not motions:
            raise errors.InputError("MemoryBank needs at least one motion")
        self.motions = list(motions)
        fpss = {float(m.fps) for m in self.motions}
        if len(fpss) != 1:
            raise errors.InputError(f"MemoryBank motions must share one fps, got {sorted(fpss)}")
        self.fps = fpss.pop()
        self.names = [m.name or f"motion_{i}" for i, m in enumerate(self.motions)]
        if len(set(self.names)) != len(self.names):
            self.names = [f"{i}:{n}" for i, n in enumerate(self.names)]
        self.lengths = np.array([m.num_frames for m in self.motions], np.int64)
        self.split_ids = splits_lib.cut_splits(self.names, split, seed)
        self.skipped = []

    def frames(self, i, start=0, stop=None):
        return np.asarray(self.motions[i].rot[start:stop], np.float32)

    def motion(self, i: int) -> Motion:
        return self.motions[i]


# --- samplers ----------------------------------------------------------------------------------


class WindowSampler:
    """Seeded, resumable training windows from one split of a bank.

    Per epoch (rng = np.random.default_rng([seed, epoch])):
      - a clip of L <= window frames gives one window: the whole clip, padded to `window` frames
        and masked; clips with L < min_length are dropped (min_length=200 with window=300 is the
        paper's rule; the default 0 keeps everything);
      - a clip of L > window frames gives ceil(L / window) full windows whose start frames are
        drawn uniformly from [0, L - window] afresh each epoch (random offsets, not fixed tiling,
        so every frame is seen across epochs without padding long clips);
      - windows are shuffled and cut into batches of `batch_size`; the last batch is filled up by
        wrapping around to the epoch's first windows, so all batches have the same shape.
    The number of batches is the same every epoch, and `epoch_batches(epoch, start)` recomputes
    the epoch's plan and skips straight to batch `start` (a resumed run sees identical data).

    `rows` (a slice of range(batch_size), default all) makes this one shard of the stream: every batch holds
    only those rows of the global batch, and only their frames are read. Shards with disjoint `rows` (one per
    process of a multi-process run, `sharding.process_rows`) are disjoint and together, row-wise, the stream
    without `rows`: the plan is computed whole by every shard (cheap: bank lengths and the seed), the frames
    only for its own rows.
    """

    def __init__(self, bank, split: str, window: int, batch_size: int, seed: int = 0,
                 min_length: int = 0, rows: slice | None = None):
        if window <= 0 or batch_size <= 0:
            raise ValueError(f"window and batch_size must be positive, got {window}, {batch_size}")
        self.bank, self.window, self.batch_size, self.seed = bank, int(window), int(batch_size), int(seed)
        self.min_length = int(min_length)
        start, stop, step = (rows or slice(None)).indices(self.batch_size)
        if step != 1 or stop <= start:
            raise ValueError(f"rows must be a non-empty contiguous slice of range({batch_size}), got {rows}")
        self.rows = slice(start, stop)
        idx = bank.split(split) if isinstance(split, str) else [int(i) for i in split]
        self.sequences = [i for i in idx if bank.lengths[i] >= max(self.min_length, 1)]
        self._counts = [int(-(-int(bank.lengths[i]) // self.window)) for i in self.sequences]
        self.num_windows = int(sum(self._counts))

    def num_batches(self, epoch: int = 0) -> int:
        return -(-self.num_windows // self.batch_size)

    def plan(self, epoch: int) -> list[tuple[int, int, int]]:
        """The epoch's windows in order: (sequence, start, length)."""
        rng = np.random.default_rng([self.seed, int(epoch)])
        wins = []
        for i, c in zip(self.sequences, self._counts):
            L = int(self.bank.lengths[i])
            if L <= self.window:
                wins.append((i, 0, L))
            else:
                for s in rng.integers(0, L - self.window + 1, size=c):
                    wins.append((i, int(s), self.window))
        order = rng.permutation(len(wins))
        wins = [wins[k] for k in order]
        n = self.num_batches() * self.batch_size
        if wins and len(wins) < n:
            wins = wins + [wins[k % len(wins)] for k in range(n - len(wins))]
        return wins

    def epoch_batches(self, epoch: int, start: int = 0) -> Iterator[RawBatch]:
        """The epoch's batches from batch `start` on: RawBatch of this shard's rows (all by default)."""
        wins = self.plan(epoch)
        B, W = self.batch_size, self.window
        lo, hi = self.rows.start, self.rows.stop
        for b in range(start, self.num_batches()):
            rot = np.broadcast_to(np.eye(3, dtype=np.float32), (hi - lo, W, 24, 3, 3)).copy()
            mask = np.zeros((hi - lo, W), np.float32)
            for r, (i, s, n) in enumerate(wins[b * B + lo:b * B + hi]):
                rot[r, :n] = self.bank.frames(i, s, s + n)
                mask[r, :n] = 1.0
            yield RawBatch(rot=rot, mask=mask)

    def __iter__(self):
        return self.epoch_batches(0)


def format_summary(summary: dict) -> str:
    """A short human-readable table of a bank summary."""
    sp = summary.get("split", {})
    fps = float(summary.get("fps", 0.0))
    frames = int(summary.get("frames", 0))
    hours = frames / fps / 3600 if fps else 0.0
    lines = [
        f"{'sequences':<10} {summary.get('sequences', 0):>10,}",
        f"{'frames':<10} {frames:>10,}   ({hours:.2f} h at {fps:g} fps)",
        f"{'split':<10} " + "  ".join(f"{k} {sp.get(k, 0):,}" for k in SPLITS),
    ]
    skipped = summary.get("skipped", [])
    lines.append(f"{'skipped':<10} {len(skipped):>10,}")
    for s in skipped[:20]:
        lines.append(f"  {s['file']}: {s['reason']}")
    if len(skipped) > 20:
        lines.append(f"  ... and {len(skipped) - 20} more")
    return "\n".join(lines)
