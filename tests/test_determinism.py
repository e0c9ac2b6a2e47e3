"""Same seed, same machine: bit-identical training; bank preparation is reproducible byte for byte."""

import json

import jax
import numpy as np
import pytest

from imupose.data import bank
from imupose.core import configs
from imupose.simulation import synth
from imupose.training import train
from imupose.io import bvh


pytestmark = pytest.mark.usefixtures("fast_compile")


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def _losses(workdir):
    lines = [json.loads(s) for s in (workdir / "metrics.jsonl").read_text().splitlines()]
    return [(r["step"], r["val_loss"], r["train_loss"]) for r in lines if r["type"] == "eval"]


@pytest.mark.slow
def test_two_tiny_trainings_are_bit_identical(tmp_path):
    cfg = configs.get_config("tiny")
    a = train.run_training(cfg, tmp_path / "a")
    b = train.run_training(cfg, tmp_path / "b")
    assert a["steps"] == b["steps"] == cfg.train.max_steps
    for x, y in zip(_leaves(a["state"].params), _leaves(b["state"].params), strict=True):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(_leaves(a["state"].opt_state), _leaves(b["state"].opt_state), strict=True):
        np.testing.assert_array_equal(x, y)
    assert _losses(tmp_path / "a") == _losses(tmp_path / "b")
    assert a["best_step"] == b["best_step"] and a["best_val_loss"] == b["best_val_loss"]
    # the seed matters: another seed gives other weights
    c = train.run_training(configs.get_config("tiny", ["train.seed=1", "train.max_steps=1"]), tmp_path / "c")
    assert any(not np.array_equal(x, y) for x, y in zip(_leaves(a["state"].params), _leaves(c["state"].params)))


def test_prepare_is_reproducible(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for i, kind in enumerate(("walk", "wave", "turn")):
        bvh.write_smpl_bvh(synth.generate(i, kind, 0.5, 30.0), src / f"{kind}.bvh")
    bank.prepare([src], tmp_path / "b1", fps=60.0, workers=1, progress=False)
    bank.prepare([src], tmp_path / "b2", fps=60.0, workers=1, progress=False)
    for f in ("quat.npy", "trans.npy", "index.npy", "split.npy", "max_angle.npy"):
        assert (tmp_path / "b1" / f).read_bytes() == (tmp_path / "b2" / f).read_bytes(), f
