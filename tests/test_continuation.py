"""Continuing a training in a new workdir: the full float32 state, or the schedule from exported weights."""

import dataclasses
import json

import jax
import numpy as np
import optax
import pytest

from imupose.core import configs
from imupose.inference import loading
from imupose.training import checkpoint, continuation, train
from imupose.training import state as state_lib

from helpers.fakes import FakeSource

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("fast_compile")]  # slow: every test trains or evaluates a model


def _equal(a, b):
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def _schedule_counts(opt_state):
    leaves = jax.tree.leaves(opt_state, is_leaf=lambda s: isinstance(s, (optax.ScaleByScheduleState,
                                                                           optax.ScaleByAdamState)))
    return {type(s).__name__: int(s.count) for s in leaves if hasattr(s, "count")}


@pytest.fixture(scope="module")
def cfg():
    c = configs.get_config("tiny")
    return dataclasses.replace(c, train=dataclasses.replace(c.train, max_epochs=10, max_steps=12, decay_steps=4))


def test_continued_run_equals_the_uninterrupted_one(cfg, tmp_path):
    src = FakeSource(cfg)
    full = train.train_and_evaluate(cfg, tmp_path / "full", src)
    part = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_steps=6))
    first = train.train_and_evaluate(part, tmp_path / "phase1", src)
    assert first["steps"] == 6
    second = train.train_and_evaluate(cfg, tmp_path / "phase2", src, continue_from=tmp_path / "phase1")
    assert second["steps"] == full["steps"] == 12
    assert _equal(second["state"].params, full["state"].params)
    assert _equal(second["state"].opt_state, full["state"].opt_state)  # Adam moments and schedule went on
    rec = [json.loads(line) for line in (tmp_path / "phase2" / "metrics.jsonl").read_text().splitlines()]
    assert rec[0] == {"type": "continued", "from": str(tmp_path / "phase1"), "kind": "state", "step": 6}
    lr = state_lib.learning_rate_schedule(cfg.train)
    evals = [r for r in rec if r["type"] == "eval"]
    assert evals[-1]["step"] == 12 and evals[-1]["lr"] == pytest.approx(float(lr(12)))  # 1e-3 * 0.9**3


def test_fallback_from_exported_weights_resumes_the_schedule(cfg, tmp_path):
    src = FakeSource(cfg)
    train.train_and_evaluate(cfg, tmp_path / "run", src)
    out = checkpoint.export_weights(tmp_path / "run", tmp_path / "export", dtype="float16")
    step = json.loads((out / "meta.json").read_text())["step"]
    assert step > 0
    fresh = state_lib.create_train_state(jax.random.key(0), cfg)
    c = continuation.continue_state(fresh, out)
    assert c.kind == "weights" and c.step == step and int(c.state.step) == step
    counts = _schedule_counts(c.state.opt_state)
    assert counts == {"ScaleByAdamState": 0, "ScaleByScheduleState": step}  # fresh moments, schedule at the step
    assert _equal(c.state.params, loading.load_model(out).params)
    # A workdir gives the whole state instead.
    w = continuation.continue_state(fresh, tmp_path / "run")
    assert w.kind == "state" and w.step == 12 and _schedule_counts(w.state.opt_state)["ScaleByAdamState"] == 12
    # Training on from the weights: the step counter continues.
    more = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_steps=step + 2, eval_every=2))
    res = train.train_and_evaluate(more, tmp_path / "again", src, continue_from=out)
    assert res["steps"] == step + 2


def test_continue_from_another_model_is_an_input_error(cfg, tmp_path):
    from imupose.core.errors import InputError

    train.train_and_evaluate(cfg, tmp_path / "run", FakeSource(cfg, n_train=1, n_val=1))
    other = configs.get_config("tiny", ["model.hidden=8"])
    with pytest.raises(InputError, match="different layer sizes"):
        continuation.continue_state(state_lib.create_train_state(jax.random.key(0), other), tmp_path / "run")
