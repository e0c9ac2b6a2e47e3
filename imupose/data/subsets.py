"""Bank views: splits re-drawn by motion content (leave-one-content-out) or cut to a few clips."""

from __future__ import annotations

import collections
import os
import re

import numpy as np

from imupose.data import bank as bank_lib
from imupose.core.errors import InputError

_DATASET_PREFIX = re.compile(r"^dataset-\d+_")


def content_of(name: str) -> str:
    """The motion content of a sequence name: Bandai `dataset-2_walk-turn-left_active_001` -> `walk-turn-left`.

    The member path inside an archive or the file's base name is used (`bank.split_key`), its extension
    and a `dataset-N_` prefix are dropped, and the content is what comes before the next underscore
    (Bandai contents use hyphens, styles and take numbers follow after underscores). Names without an
    underscore are their own content.
    """
    base = os.path.basename(bank_lib.split_key(name))
    base = os.path.splitext(base)[0]
    base = _DATASET_PREFIX.sub("", base)
    return base.split("_", 1)[0]


def dataset_of(name: str) -> str:
    """The Bandai set of a sequence name: `dataset-1_bow_angry_001` -> `dataset-1`; other names give ''."""
    m = _DATASET_PREFIX.match(os.path.splitext(os.path.basename(bank_lib.split_key(name)))[0])
    return m.group(0)[:-1] if m else ""


def datasets_in(names) -> list[str]:
    """The Bandai sets (`dataset_of`) among sequence names, `dataset-2` first, then by name; [] for other data."""
    found = {dataset_of(n) for n in names} - {""}
    return sorted(found, key=lambda d: (d != "dataset-2", d))


def of_dataset(bank, dataset: str) -> BankView:
    """The bank's own splits restricted to one set's sequences (`dataset_of`), e.g. to report the test split of
    each set of a bank prepared from both Bandai archives separately."""
    keep = {s: [i for i in bank.split(s) if dataset_of(bank.names[i]) == dataset] for s in bank_lib.SPLITS}
    return BankView(getattr(bank, "base", bank), keep, f"sequences of {dataset}")


def contents(bank) -> dict[str, int]:
    """{content: number of sequences} over the whole bank, most frequent first."""
    return dict(collections.Counter(content_of(n) for n in bank.names).most_common())


class BankView:
    """Another bank's sequences under new train/val/test index lists (the `Bank` interface).

    Indices stay those of the underlying bank, so `frames`, `motion`, `lengths` and `names` pass
    straight through; only `split` changes. Works with `data.DataSource`, `data.make_eval_batches`
    and `bank.WindowSampler`.
    """

    def __init__(self, base, splits: dict[str, list[int]], description: str = ""):
        unknown = set(splits) - set(bank_lib.SPLITS)
        if unknown:
            raise InputError(f"BankView: unknown split(s) {sorted(unknown)}")
        self.base = base
        self.fps = float(base.fps)
        self.names = base.names
        self.lengths = base.lengths
        self.skipped = getattr(base, "skipped", [])
        self._splits = {s: [int(i) for i in splits.get(s, [])] for s in bank_lib.SPLITS}
        self.description = description

    def __len__(self) -> int:
        return len(self.names)

    def split(self, name: str) -> list[int]:
        if name not in bank_lib.SPLITS:
            raise InputError(f"unknown split {name!r}; choose train, val or test")
        return list(self._splits[name])

    def frames(self, i, start=0, stop=None):
        return self.base.frames(i, start, stop)

    def motion(self, i):
        return self.base.motion(i)

    def summary(self) -> dict:
        return {"sequences": sum(len(v) for v in self._splits.values()), "fps": self.fps,
                "frames": int(sum(int(self.lengths[i]) for v in self._splits.values() for i in v)),
                "split": {s: len(v) for s, v in self._splits.items()}, "description": self.description}


def spread(ids, n: int) -> list[int]:
    """`n` of `ids` evenly spaced over the list (all of them when n >= len), in their order.

    Splits list clips by name, so the first N would all be one motion content; a spread keeps every
    content in proportion.
    """
    ids = list(ids)
    if n >= len(ids):
        return ids
    if n <= 0:
        return []
    return [ids[int(i)] for i in np.unique(np.round(np.linspace(0, len(ids) - 1, int(n))).astype(int))]


def limit(bank, max_clips: int | None = None, splits=bank_lib.SPLITS) -> BankView:
    """`max_clips` sequences of each named split, evenly spread over it (others unchanged); None = all."""
    if max_clips is None:
        return bank if isinstance(bank, BankView) else BankView(bank, {s: bank.split(s) for s in bank_lib.SPLITS})
    lists = {s: (spread(bank.split(s), int(max_clips)) if s in splits else bank.split(s)) for s in bank_lib.SPLITS}
    return BankView(getattr(bank, "base", bank), lists, f"{max_clips} clips per split, evenly spread")


def exclude_content(bank, content: str) -> BankView:
    """The bank's own splits without any sequence of `content` (the "seen" training data)."""
    return exclude_contents(bank, [content])


def exclude_contents(bank, names) -> BankView:
    """The bank's own splits without any sequence whose content is in `names`."""
    names = set(names)
    keep = {s: [i for i in bank.split(s) if content_of(bank.names[i]) not in names] for s in bank_lib.SPLITS}
    what = ", ".join(repr(n) for n in sorted(names))
    return BankView(getattr(bank, "base", bank), keep, f"all contents except {what}")


def content_clips(bank, names, max_clips: int | None = None) -> BankView:
    """Every sequence of the contents `names`, from all of the bank's splits, as a view's test split.

    For a model trained on `exclude_contents(bank, names)` none of them was seen in training.
    max_clips: keep this many, evenly spread (None = all).
    """
    names = set(names)
    ids = sorted(i for s in bank_lib.SPLITS for i in bank.split(s) if content_of(bank.names[i]) in names)
    if max_clips is not None:
        ids = spread(ids, int(max_clips))
    what = ", ".join(repr(n) for n in sorted(names))
    return BankView(getattr(bank, "base", bank), {"test": ids}, f"clips of {what}")


def family(bank, prefix: str) -> list[str]:
    """The bank's contents equal to `prefix` or starting with `prefix-`, e.g. "wave" -> wave-left-hand, ...

    Raises:
      InputError: no content matches.
    """
    found = [c for c in contents(bank) if c == prefix or c.startswith(prefix + "-")]
    if not found:
        raise InputError(f"no content {prefix!r} or {prefix}-* in the bank; it has {', '.join(contents(bank)) or 'none'}")
    return sorted(found)


def content_names(content: str) -> list[str]:
    """The contents of a comma-separated `--content`: "run, dash" -> ["run", "dash"]."""
    return [c.strip() for c in content.split(",") if c.strip()]


def hold_out(bank, content: str, finetune_fraction: float = 0.2, val_fraction: float = 0.1,
             seed: int = 0) -> tuple[BankView, BankView]:
    """Leave-one-content-out views of a bank.

    Args:
      bank: a `Bank`, `MemoryBank` or `BankView`.
      content: the content to hold out (see `content_of`), e.g. "run", or several, comma-separated, held out
        together ("run,dash": on a bank of both Bandai sets, `run` of both and `dash` of Motiondataset-1).
      finetune_fraction, val_fraction: shares of the held-out clips (seeded shuffle, at least one clip
        each when there are >= 3 and the fraction is > 0) used to fine-tune on it and to early-stop that fine-tuning; the rest
        are its test clips.
      seed: shuffle seed.

    Returns:
      (seen, unseen): `seen` has the bank's splits minus every clip of `content`; `unseen` has only
      clips of `content`: train = the fine-tuning part, val = its early-stopping part, test = the rest
      (the same test clips before and after fine-tuning).

    Raises:
      InputError: the content is absent, or nothing else is left to train on.
    """
    names = content_names(content)
    have = contents(bank)
    for c in names or [content]:
        if c not in have:
            raise InputError(f"content {c!r} not in the bank; it has {', '.join(have) or 'none'}")
    idx = [i for i in range(len(bank.names)) if content_of(bank.names[i]) in names]
    seen = exclude_contents(bank, names)
    if not seen.split("train"):
        raise InputError(f"holding out {content!r} leaves no training sequences")
    rng = np.random.default_rng([int(seed), 4242])
    order = [idx[k] for k in rng.permutation(len(idx))]
    n = len(order)
    def share(f):
        return 0 if f <= 0 or n < 3 else max(1, round(f * n))

    n_ft, n_val = share(finetune_fraction), share(val_fraction)
    unseen = BankView(getattr(bank, "base", bank),
                      {"train": order[:n_ft], "val": order[n_ft:n_ft + n_val], "test": order[n_ft + n_val:]},
                      f"only {content!r}: fine-tune / early-stop / test")
    return seen, unseen
