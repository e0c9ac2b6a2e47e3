"""Makes the real-motion sample shipped in the package (`imupose/samples/bandai_ds2_test.npz`).

One clip per content of the **test split** of a Bandai ds2 bank made with the default settings
(`imupose prepare ../shared/data/bandai-namco-ds2/ds2_bvh.tar.xz --out runs/bank-ds2`, 60 Hz), the one whose
length is nearest `--frames`, cut to at most `--frames` frames: SMPL-24 local rotations as float16
quaternions and the root translation. The BVH files are not copied. Licence: CC BY-NC 4.0 (derived data, like
the shipped weights; see imupose/samples/README.md).

    python experiments/make_samples.py --bank runs/bank-ds2
"""

from __future__ import annotations

import argparse
import pathlib
import re

import numpy as np

from imupose.apps import hugepages
from imupose.data import pipeline as data
from imupose.geometry import rotations
from imupose.io import samples

CONTENTS = ("walk", "walk-turn-left", "run", "wave-both-hands", "raise-up-right-hand", "walk-turn-right")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bank", required=True)
    p.add_argument("--out", default=str(samples.BANDAI_SAMPLE))
    p.add_argument("--frames", type=int, default=300, help="longest clip kept (frames at the bank's rate)")
    a = p.parse_args(argv)
    bank = data.open_bank(a.bank)
    test = bank.split("test")
    names, quats, trans, lengths = [], [], [], []
    for content in CONTENTS:
        clips = [i for i in test if re.search(rf"dataset-2_{re.escape(content)}_[^_]+_\d+\.bvh$", bank.names[i])]
        if not clips:
            raise SystemExit(f"no test clip of content {content!r} in {a.bank}")
        i = min(clips, key=lambda k: (abs(int(bank.lengths[k]) - a.frames), bank.names[k]))
        m = bank.motion(i)
        n = min(m.num_frames, a.frames)
        q = np.asarray(rotations.matrix_to_quat(m.rot[:n]), np.float32)
        names.append(m.name.rsplit("/", 1)[-1])
        quats.append(q.astype(np.float16))
        trans.append(np.asarray(m.trans[:n], np.float32))
        lengths.append(n)
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, names=np.array(names), fps=np.float64(bank.fps), lengths=np.array(lengths, np.int64),
                        quat=np.concatenate(quats), trans=np.concatenate(trans))
    print(f"{out}: {len(names)} clips, {sum(lengths)} frames @ {bank.fps:g} Hz, {out.stat().st_size / 1e3:.0f} kB")
    for n, k in zip(names, lengths):
        print(f"  {n}  {k} frames")


if __name__ == "__main__":
    hugepages.maybe_reexec()  # huge pages for XLA's CPU buffers, as the `imupose` command (imupose/apps/hugepages.py)
    main()
