"""Tests for loading trained models, the shipped-weights format, sigma scale and damaged checkpoints."""

import dataclasses
import json
import shutil

import jax
import numpy as np
import pytest
from helpers.fakes import FakeSource

from imupose.training import checkpoint, train
from imupose.inference import loading
from imupose.core import configs
from imupose.network import model
from imupose.inference import novelty
from imupose.core.errors import InputError


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    old = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", True)
    cfg = configs.get_config("tiny")
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_steps=4, eval_every=2))
    wd = tmp_path_factory.mktemp("run")
    res = train.train_and_evaluate(cfg, wd, FakeSource(cfg, n_train=3))
    yield cfg, wd, res
    jax.config.update("jax_disable_most_optimizations", old)


def _close(a, b, atol=0.0):
    return all(np.allclose(np.asarray(x), np.asarray(y), atol=atol, rtol=0)
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


@pytest.mark.slow
def test_load_workdir_gives_best(trained):
    cfg, wd, res = trained
    loaded = loading.load_model(wd)
    assert loaded.config == cfg
    assert loaded.meta["step"] == res["best_step"]
    assert loaded.meta["sigma_scale"] == 1.0 and loaded.meta["format"] == "orbax"
    assert loaded.meta["output_kind"] == "expmap"
    with checkpoint.open_manager(wd, read_only=True) as mngr:
        state, _ = checkpoint.restore(mngr, res["best_step"], res["state"])
    assert _close(loaded.params, state.params)
    # the ckpt/ dir and a step dir load too
    assert loading.load_model(wd / "ckpt").meta["step"] == res["best_step"]
    latest = max(int(p.name) for p in (wd / "ckpt").iterdir() if p.name.isdigit())
    assert loading.load_model(wd / "ckpt" / str(latest)).meta["step"] == latest
    out = model.apply(loaded.params, np.zeros((1, 5, cfg.model.input_dim), np.float32),
                      config=loaded.config.model, deterministic=True)
    assert out.mean.shape == (1, 5, cfg.model.output_dim)


@pytest.mark.slow
def test_sigma_scale_roundtrip(trained, tmp_path):
    _, wd, _ = trained
    copy = tmp_path / "run"
    shutil.copytree(wd, copy)
    f = checkpoint.save_sigma_scale(copy, 1.7)
    assert f == copy / "calibration.json"
    assert loading.load_model(copy).meta["sigma_scale"] == pytest.approx(1.7)
    with pytest.raises(ValueError):
        checkpoint.save_sigma_scale(copy, -1.0)


@pytest.mark.slow
def test_novelty_calibration_roundtrip(trained, tmp_path):
    """The novelty term is stored with its scale, loaded into meta, and dropped when a plain scale replaces it."""
    cfg, wd, _ = trained
    copy = tmp_path / "run"
    shutil.copytree(wd, copy)
    assert loading.load_model(copy).meta["novelty"] is None
    x = np.random.default_rng(0).normal(size=(300, cfg.model.input_dim))
    _, nov = novelty.calibrate(x, np.ones((300, 2)), np.ones((300, 2)))
    checkpoint.save_sigma_scale(copy, 1.3, novelty=nov)
    meta = loading.load_model(copy).meta
    assert meta["sigma_scale"] == pytest.approx(1.3)
    np.testing.assert_allclose(meta["novelty"].precision, nov.precision, rtol=1e-6)
    checkpoint.save_sigma_scale(copy, 1.1)
    assert loading.load_model(copy).meta["novelty"] is None
    cal = json.loads((copy / "calibration.json").read_text())
    cal["novelty"] = {"mean": [0.0], "precision": [[1.0], [2.0]], "median": 1.0, "alpha": 0.1}
    (copy / "calibration.json").write_text(json.dumps(cal))
    with pytest.raises(InputError, match="novelty"):
        loading.load_model(copy)


@pytest.mark.slow
def test_export_and_load_shipped(trained, tmp_path):
    cfg, wd, _ = trained
    out = checkpoint.export_weights(wd, tmp_path / "w")
    assert {p.name for p in out.iterdir()} >= {"params.npz", "config.json", "meta.json", "README.md"}
    shipped = loading.load_model(out)
    full = loading.load_model(wd)
    assert shipped.config == cfg and shipped.meta["format"] == "npz"
    assert shipped.meta["step"] == full.meta["step"]
    assert all(np.asarray(a).dtype == np.float32 for a in jax.tree.leaves(shipped.params))
    assert _close(shipped.params, full.params, atol=2e-3)  # float16 storage
    assert json.loads((out / "meta.json").read_text())["num_params"] == model.num_params(full.params)


@pytest.mark.slow
def test_shipped_name_resolution(trained, tmp_path, monkeypatch):
    _, wd, _ = trained
    monkeypatch.setattr(checkpoint, "WEIGHTS_DIR", tmp_path / "weights")
    with pytest.raises(InputError, match="none shipped"):
        loading.load_model("paper6")
    checkpoint.export_weights(wd, tmp_path / "weights" / "tinyw")
    assert checkpoint.available_models() == ["tinyw"]
    assert loading.load_model("tinyw").meta["format"] == "npz"
    with pytest.raises(InputError, match="tinyw"):
        loading.load_model("nosuch")


def _corrupt(step_dir):
    for f in (step_dir / "state").rglob("*"):
        if f.is_file() and f.stat().st_size > 0 and "commit_success" not in f.name:
            f.write_bytes(b"garbage")


@pytest.mark.slow
def test_corrupt_best_falls_back_with_warning(trained, tmp_path):
    _, wd, res = trained
    ck = tmp_path / "run" / "ckpt"
    shutil.copytree(wd, tmp_path / "run")
    best = res["best_step"]
    # a second, worse checkpoint (a copy with a higher val_loss) to fall back to
    shutil.copytree(ck / str(best), ck / str(best + 1000))
    (ck / str(best + 1000) / "metrics" / "metrics").write_text(json.dumps({"val_loss": 1e9}))
    checkpoint.write_manifest(ck / str(best + 1000))  # the metrics are recorded: an edit without this is refused
    assert loading.load_model(tmp_path / "run").meta["step"] == best
    _corrupt(ck / str(best))
    with pytest.warns(UserWarning, match="unreadable"):
        loaded = loading.load_model(tmp_path / "run")
    assert loaded.meta["step"] == best + 1000
    _corrupt(ck / str(best + 1000))
    with pytest.raises(InputError, match="no readable checkpoint"):
        loading.load_model(tmp_path / "run")


def test_no_checkpoint_is_a_clear_error(tmp_path):
    (tmp_path / "ckpt").mkdir()
    with pytest.raises(InputError, match="config.json"):
        loading.load_model(tmp_path)
    with pytest.raises(InputError, match="not an imupose checkpoint"):
        loading.load_model(tmp_path / "ckpt" / ".." / "ckpt")
    bad = tmp_path / "ship"
    bad.mkdir()
    (bad / "config.json").write_text(configs.to_json(configs.get_config("tiny")))
    (bad / "params.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="params.npz"):
        loading.load_model(bad)
