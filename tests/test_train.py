"""Tests for the loss, the train/eval steps and the resumable training loop (tiny config, fake data)."""

import dataclasses
import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imupose.training import checkpoint, losses, train
from imupose.training import state as state_lib
from imupose.training import step as step_lib
from imupose.inference import loading
from imupose.core import configs
from imupose.data.batch import Batch

from helpers.fakes import FakeSource


pytestmark = pytest.mark.usefixtures("fast_compile")


@pytest.fixture(scope="module")
def cfg():
    return configs.get_config("tiny")


def _params_equal(a, b):
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_gaussian_nll_matches_formula():
    rng = np.random.default_rng(0)
    mean, y = rng.normal(size=(2, 3, 4)), rng.normal(size=(2, 3, 4))
    sigma = rng.uniform(0.5, 2.0, size=(2, 3, 4))
    mask = np.array([[1, 1, 0], [1, 0, 0]], np.float32)
    want = np.mean([
        sum(np.sum((y[b, t] - mean[b, t]) ** 2 / sigma[b, t] ** 2 + np.log(sigma[b, t] ** 2))
            for t in range(3) if mask[b, t]) for b in range(2)
    ])
    got = losses.gaussian_nll(*(jnp.asarray(a, jnp.float32) for a in (mean, sigma, y)), jnp.asarray(mask))
    np.testing.assert_allclose(got, want, rtol=1e-5)


def test_train_one_step_and_retrace_guard(cfg):
    src = FakeSource(cfg)
    batch = src.make_batch(jax.random.key(0), src.train[0], augment=True)
    state = state_lib.create_train_state(jax.random.key(0), cfg)
    step = jax.jit(chex.assert_max_traces(step_lib.train_step, n=1), donate_argnums=0)
    key = jax.random.key(1)
    losses = []
    for _ in range(6):
        state, m = step(state, batch, key)
        losses.append(float(m["loss"]))
    assert all(np.isfinite(losses))
    assert losses[-1] < losses[0]
    assert int(state.step) == 6
    assert set(m) >= {"loss", "nll", "mse", "grad_norm"}


@pytest.mark.slow
def test_aux_loss_enters_the_loss():
    cfg = configs.get_config("tiny", ["data.input_kind=pitchroll3", "data.use_rate=true"])
    state = state_lib.create_train_state(jax.random.key(0), cfg)
    b, t = 2, 5
    x = jax.random.normal(jax.random.key(1), (b, t, cfg.model.input_dim))
    batch = Batch(x=x, y=jnp.zeros((b, t, 45)), mask=jnp.ones((b, t)), aux=x[..., -15:])
    _, m = jax.jit(step_lib.train_step)(state, batch, jax.random.key(2))
    np.testing.assert_allclose(m["loss"], m["nll"] + cfg.train.aux_weight * m["aux_loss"], rtol=1e-5)


def test_eval_step_aggregates_exactly(cfg):
    src = FakeSource(cfg)
    params = state_lib.create_train_state(jax.random.key(0), cfg).params
    whole = src.val[0]
    halves = [Batch(*(a[i : i + 2] for a in whole)) for i in (0, 2)]
    fn = jax.jit(step_lib.eval_step, static_argnames="config")
    a = step_lib.evaluate(fn, params, [whole], cfg)
    b = step_lib.evaluate(fn, params, halves, cfg)
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=1e-5)
    assert set(a) == {"val_loss", "nll", "mse", "mpjae_deg"}  # tiny has no auxiliary output
    assert 1.0 < a["mpjae_deg"] < 180.0  # an untrained model is far from the targets


@pytest.mark.slow
def test_train_and_evaluate_end_to_end(cfg, tmp_path):
    src = FakeSource(cfg, n_train=7)
    res = train.train_and_evaluate(cfg, tmp_path, src)
    assert res["steps"] == cfg.train.max_steps == 12
    assert res["stop_reason"] == "max_steps"
    assert res["best_step"] in (6, 12)
    assert (tmp_path / "config.json").is_file() and (tmp_path / "ckpt" / "config.json").is_file()
    assert configs.from_dict(json.loads((tmp_path / "ckpt" / "config.json").read_text())) == cfg
    lines = [json.loads(s) for s in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in lines if r["type"] == "eval"]
    assert [r["step"] for r in evals] == [6, 12]
    assert all(np.isfinite(r["val_loss"]) for r in evals)
    with checkpoint.open_manager(tmp_path, read_only=True) as mngr:
        assert mngr.best_step() == res["best_step"]
        restored, meta = checkpoint.restore(mngr, mngr.best_step(), res["state"])
    assert int(restored.step) == res["best_step"]
    assert meta["step"] == res["best_step"] and meta["input_kind"] == "paper6"
    # 7 batches per epoch: step 12 = epoch 1, batch 5
    with checkpoint.open_manager(tmp_path, read_only=True) as mngr:
        _, meta = checkpoint.restore(mngr, 12, res["state"])
    assert (meta["epoch"], meta["batch_in_epoch"]) == (1, 5)


@pytest.mark.slow
def test_resume_equals_uninterrupted(cfg, tmp_path):
    full_cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_epochs=10))
    src = FakeSource(full_cfg)
    full = train.train_and_evaluate(full_cfg, tmp_path / "full", src)
    part_cfg = dataclasses.replace(full_cfg, train=dataclasses.replace(full_cfg.train, max_steps=6))
    first = train.train_and_evaluate(part_cfg, tmp_path / "resumed", src)
    assert first["steps"] == 6
    resumed = train.train_and_evaluate(full_cfg, tmp_path / "resumed", src)
    assert resumed["steps"] == full["steps"] == 12
    assert _params_equal(resumed["state"].params, full["state"].params)
    assert _params_equal(resumed["state"].opt_state, full["state"].opt_state)
    assert resumed["best_step"] == full["best_step"]
    # a finished run resumes to nothing new
    again = train.train_and_evaluate(full_cfg, tmp_path / "resumed", src)
    assert again["steps"] == 12 and _params_equal(again["state"].params, full["state"].params)


def test_per_epoch_eval_and_early_stopping(cfg, tmp_path, capsys):
    c = dataclasses.replace(cfg, train=dataclasses.replace(
        cfg.train, eval_every=0, max_steps=0, max_epochs=50, patience=1, learning_rate=0.0))
    res = train.train_and_evaluate(c, tmp_path, FakeSource(c, n_train=2))
    # lr 0: the loss never improves after the first evaluation, so patience 1 stops at the second epoch
    assert res["stop_reason"] == "early_stopping"
    assert res["steps"] == 4 and res["epochs"] == 2
    assert res["best_step"] in (2, 4)  # equal losses: Orbax keeps the later checkpoint as the best
    # Without a terminal (no progress bar) each evaluation still prints one progress line to stderr.
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("[train] ")]
    assert [ln.split(" (")[0] for ln in lines] == ["[train] step 2", "[train] step 4"]
    assert all("val loss" in ln and ln.endswith("best step 2 (on val MPJAE)") for ln in lines)


@pytest.mark.parametrize("select_on", ["val_mpjae", "val_loss"])
def test_best_step_follows_select_on(cfg, tmp_path, monkeypatch, select_on):
    """Val loss keeps falling (sigma shrinks) while val MPJAE turns up after step 4: the best step, the kept
    checkpoint follow `train.select_on`; the log has both measures."""
    script = iter([{"val_loss": -1.0, "mpjae_deg": 9.0}, {"val_loss": -2.0, "mpjae_deg": 5.0},
                   {"val_loss": -3.0, "mpjae_deg": 6.0}, {"val_loss": -4.0, "mpjae_deg": 7.0}])
    monkeypatch.setattr(step_lib, "evaluate", lambda *a, **k: dict(next(script)))
    c = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, eval_every=2, max_steps=8, select_on=select_on))
    res = train.train_and_evaluate(c, tmp_path, FakeSource(c, n_train=7))
    want = 4 if select_on == "val_mpjae" else 8
    assert res["best_step"] == want and res["select_on"] == select_on
    assert res["best_val_loss"] == (-2.0 if want == 4 else -4.0)
    with checkpoint.open_manager(tmp_path, read_only=True) as mngr:
        assert mngr.best_step() == want
    evals = [json.loads(s) for s in (tmp_path / "metrics.jsonl").read_text().splitlines() if '"eval"' in s]
    assert [r["val_mpjae_deg"] for r in evals] == [9.0, 5.0, 6.0, 7.0]
    with pytest.raises(ValueError, match="select_on"):
        configs.get_config("tiny", ["train.select_on=val_accuracy"])


def test_eval_line_says_budget_speed_and_accuracy():
    record = {"step": 1000, "epoch": 5, "time_s": 768.0, "steps_per_s": 2.434, "val_loss": -28481.3,
              "val_mpjae_deg": 6.8012}
    assert train.eval_line(record, 1000, 95) == (
        "[train] step 1000 (epoch 5) 12.8 of 95 min, 2.43 steps/s: val loss -2.848e+04, val MPJAE 6.80 deg; "
        "best step 1000 (on val MPJAE)")
    del record["val_mpjae_deg"]
    assert train.eval_line(record, 0).startswith("[train] step 1000 (epoch 5) 12.8 min, 2.43 steps/s: val loss")


def test_init_from_loads_params(cfg, tmp_path):
    c = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_steps=2, eval_every=2))
    src = FakeSource(c, n_train=2)
    base = train.train_and_evaluate(c, tmp_path / "base", src)
    c0 = dataclasses.replace(c, train=dataclasses.replace(c.train, learning_rate=0.0, seed=7))
    tuned = train.train_and_evaluate(c0, tmp_path / "tuned", src, init_from=tmp_path / "base")
    best = loading.load_model(tmp_path / "base").params
    assert _params_equal(tuned["state"].params, best)  # lr 0 keeps the loaded weights
    assert base["best_step"] == 2


def test_resume_with_a_different_model_is_an_input_error(cfg, tmp_path):
    from imupose.core.errors import InputError

    c = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_steps=1, eval_every=1))
    train.train_and_evaluate(c, tmp_path, FakeSource(c, n_train=1, n_val=1))
    other = dataclasses.replace(c, model=dataclasses.replace(c.model, hidden=8))
    with pytest.raises(InputError, match="different model"):
        train.train_and_evaluate(other, tmp_path, FakeSource(other, n_train=1, n_val=1))
