"""Small on-disk motion banks for the tests that run the experiment scripts."""

import pathlib

from imupose.data import bank as bank_lib
from imupose.io import bvh
from imupose.simulation import synth

# (content, procedural kind, clips): Bandai-style names, so the scripts' content parsing works.
CONTENT_PLAN = (("walk", "walk", 5), ("run", "turn", 4), ("wave-left-hand", "wave", 3))


def write_content_bank(root) -> pathlib.Path:
    """Procedural 2.5 s clips written as BVH files named like Bandai's (dataset-2_CONTENT_x_NNN.bvh), prepared
    into root/bank at 30 fps with a 50/25/25 split; returns the bank directory."""
    root = pathlib.Path(root)
    src = root / "bvh"
    src.mkdir(parents=True)
    for content, kind, n in CONTENT_PLAN:
        for i in range(n):
            m = synth.generate(100 * len(content) + i, kind, 2.5, 30.0)
            bvh.write_smpl_bvh(m, src / f"dataset-2_{content}_x_{i:03d}.bvh")
    out = root / "bank"
    bank_lib.prepare([str(src)], str(out), fps=30.0, split=(50, 25, 25), workers=1, progress=False)
    return out
