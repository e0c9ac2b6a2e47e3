"""Crash-safe training: SIGKILL / SIGINT / SIGTERM mid-run, resume equals an uninterrupted run, damaged checkpoints.

All runs use `imupose train --config tiny` on the built-in procedural data. The subprocess runs and the in-process
runs compile with the same XLA options (`jax_disable_most_optimizations`, set in both), so parameters compare
bit for bit.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from imupose.training import checkpoint
from imupose.inference import loading
from imupose.apps import cli
from imupose.core import configs
from imupose.data import pipeline as data

pytestmark = pytest.mark.slow  # every test trains or evaluates a model

N_STEPS = 100
EVERY = 5
SETS = [f"train.max_steps={N_STEPS}", f"train.eval_every={EVERY}", "train.max_epochs=1000", "train.patience=1000"]
ARGS = ["train", "--config", "tiny"] + [a for s in SETS for a in ("--set", s)]
ENV = {**os.environ, "JAX_DISABLE_MOST_OPTIMIZATIONS": "true",
       # the second subprocess reuses the first one's compiled steps (~10 s each on a busy 2-core machine)
       "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0", "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "-1"}


@pytest.fixture(scope="module", autouse=True)
def _fast_compile(tmp_path_factory):
    """The same XLA options as the subprocesses (ENV): tiny models compile several times faster."""
    ENV["JAX_COMPILATION_CACHE_DIR"] = str(tmp_path_factory.mktemp("jax-cache"))
    old = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", True)
    yield
    jax.config.update("jax_disable_most_optimizations", old)


@pytest.fixture(scope="module", autouse=True)
def _one_source():
    """In-process runs share one procedural data source (it is deterministic; building it costs seconds)."""
    real, cache = data.make_source, {}

    def make_source(cfg, d):
        if (cfg, d) not in cache:
            cache[cfg, d] = real(cfg, d)
        return cache[cfg, d]

    data.make_source = make_source
    yield
    data.make_source = real


def _cfg():
    return configs.get_config("tiny", SETS)


def _steps(workdir) -> list[int]:
    """Committed steps (Orbax committed them and the integrity manifest is written)."""
    d = checkpoint.ckpt_dir(workdir)
    if not d.is_dir():
        return []
    return sorted(int(c.name) for c in d.iterdir() if c.name.isdigit() and (c / checkpoint.MANIFEST).is_file())


def _latest_state(workdir):
    with checkpoint.open_manager(workdir, read_only=True) as mngr:
        step = mngr.latest_step()
        state, meta = checkpoint.restore(mngr, step, checkpoint._abstract_state(_cfg()))
    return step, state, meta


def _assert_same_state(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _train_in_process(workdir) -> int:
    return cli.main(ARGS + ["--workdir", str(workdir)])


def _start(workdir) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "imupose.apps.cli", *ARGS, "--workdir", str(workdir)], env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(pred, proc, what, timeout=240.0):
    t0 = time.monotonic()
    while not pred():
        if proc.poll() is not None:
            _, err = proc.communicate()
            pytest.fail(f"training exited ({proc.returncode}) before {what}:\n{err[-2000:]}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.02)


def _train_subprocess(workdir) -> int:
    p = _start(workdir)
    _, err = p.communicate(timeout=600)
    assert p.returncode == 0, err[-2000:]
    return p.returncode


@pytest.fixture(scope="module")
def reference_subprocess(tmp_path_factory):
    """An uninterrupted run in a fresh process, like the interrupted ones: (workdir, final TrainState).

    Fresh processes compile alike whatever global JAX state earlier tests in this pytest worker left.
    """
    w = tmp_path_factory.mktemp("ref-subprocess")
    _train_subprocess(w)
    step, state, _ = _latest_state(w)
    assert step == N_STEPS
    return w, state


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run: (workdir, final TrainState)."""
    w = tmp_path_factory.mktemp("ref")
    assert _train_in_process(w) == 0
    step, state, _ = _latest_state(w)
    assert step == N_STEPS
    return w, state


@pytest.mark.slow
def test_sigkill_then_sigint_then_resume_equals_uninterrupted(reference_subprocess, tmp_path, capsys):
    w = tmp_path / "w"
    # 1. SIGKILL once at least one checkpoint is committed: nothing gets a chance to clean up.
    p = _start(w)
    _wait_for(lambda: len(_steps(w)) > 0, p, "the first checkpoint")
    p.kill()
    p.communicate()
    assert p.returncode == -signal.SIGKILL
    killed_at = max(_steps(w))
    assert killed_at < N_STEPS

    # 2. Resume, then Ctrl-C (SIGINT) after a newer checkpoint: a checkpoint of the current step, exit 130,
    # a one-line message and no traceback.
    p = _start(w)
    _wait_for(lambda: max(_steps(w), default=0) > killed_at, p, "a checkpoint after resuming")
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err[-2000:]
    assert "Traceback" not in err
    lines = [s for s in err.splitlines() if "interrupted" in s]
    assert len(lines) == 1 and "SIGINT at step" in lines[0] and "resume" in lines[0], err[-2000:]
    last = json.loads((w / "metrics.jsonl").read_text().splitlines()[-1])
    assert last["type"] == "interrupted" and last["signal"] == "SIGINT"
    interrupted_at = last["step"]
    assert killed_at < interrupted_at < N_STEPS and max(_steps(w)) == interrupted_at
    _, state, meta = _latest_state(w)
    assert int(state.step) == meta["step"] == interrupted_at

    # 3. Run to completion: bit-identical to the uninterrupted run (params and optimizer state).
    _train_subprocess(w)
    step, state, _ = _latest_state(w)
    assert step == N_STEPS
    _assert_same_state(state.params, reference_subprocess[1].params)
    _assert_same_state(state.opt_state, reference_subprocess[1].opt_state)


class _SignalAfter:
    """A DataSource that sends `sig` to this process while yielding its `n`-th training batch."""

    def __init__(self, src, n, sig):
        self.src, self.n, self.sig, self.count = src, n, sig, 0

    def __getattr__(self, name):
        return getattr(self.src, name)

    def train_epoch(self, epoch, start=0):
        for raw in self.src.train_epoch(epoch, start=start):
            self.count += 1
            if self.count == self.n:
                os.kill(os.getpid(), self.sig)
            yield raw


@pytest.fixture(scope="module")
def sigterm_workdir(reference, tmp_path_factory):
    """A run stopped by SIGTERM while fetching batch 23: the handler finishes the step and checkpoints it."""
    w = tmp_path_factory.mktemp("term")
    real, before = data.make_source, signal.getsignal(signal.SIGTERM)
    data.make_source = lambda cfg, d: _SignalAfter(real(cfg, d), 23, signal.SIGTERM)
    try:
        t0 = time.monotonic()
        rc = _train_in_process(w)
    finally:
        data.make_source = real
    assert rc == 128 + signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) == before  # handlers restored
    assert _steps(w) == [20, 22]  # the best so far (the loss still falls at step 20) and the interrupted step
    return w, time.monotonic() - t0


@pytest.mark.slow
def test_sigterm_checkpoints_current_step_and_resumes_exactly(reference, sigterm_workdir, tmp_path, capsys):
    w, _ = sigterm_workdir
    step, state, meta = _latest_state(w)
    assert step == 22 and int(state.step) == 22 and meta["step"] == 22
    with checkpoint.open_manager(w, read_only=True) as mngr:
        assert mngr.best_step() == 20  # the unevaluated interrupt checkpoint is never "best"
    run = tmp_path / "run"
    shutil.copytree(w, run)
    assert _train_in_process(run) == 0
    _, state, _ = _latest_state(run)
    _assert_same_state(state.params, reference[1].params)
    _assert_same_state(state.opt_state, reference[1].opt_state)


def _truncate_a_state_file(step_dir):
    f = max((p for p in (step_dir / "state").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    return f


def test_truncated_latest_checkpoint_falls_back_with_a_warning(reference, sigterm_workdir, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(sigterm_workdir[0], run)
    ck = checkpoint.ckpt_dir(run)
    _truncate_a_state_file(ck / "22")
    assert "truncated" in checkpoint.verify_step(ck / "22")
    with pytest.warns(UserWarning, match=r"damaged checkpoint.*step 22 \(state/.*truncated.*resuming from step 20"):
        assert _train_in_process(run) == 0
    assert (ck / "corrupt-22").is_dir()  # kept for inspection, out of Orbax's way
    _, state, _ = _latest_state(run)
    _assert_same_state(state.params, reference[1].params)  # resuming from 20 is exact as well


def test_all_checkpoints_damaged_is_a_clear_error(sigterm_workdir, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(sigterm_workdir[0], run)
    ck = checkpoint.ckpt_dir(run)
    for s in ("20", "22"):
        _truncate_a_state_file(ck / s)
    before = sorted(p.name for p in ck.iterdir())
    assert _train_in_process(run) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(ck) in err and "no readable checkpoint" in err and "Traceback" not in err
    assert sorted(p.name for p in ck.iterdir()) == before  # nothing renamed or deleted
    # inference commands name the directory too and write nothing
    rec = tmp_path / "rec.npz"
    np.savez(rec, ori=np.tile(np.eye(3, dtype=np.float32), (30, 6, 1, 1)), fps=60.0)
    out = tmp_path / "pred.npz"
    assert cli.main(["predict", "--checkpoint", str(run), "--input", str(rec), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(ck) in err and "no readable checkpoint" in err
    assert not out.exists()


def test_damaged_best_checkpoint_is_never_used_silently(sigterm_workdir, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(sigterm_workdir[0], run)
    ck = checkpoint.ckpt_dir(run)
    f = next(p for p in (ck / "20" / "state").rglob("*") if p.is_file() and p.stat().st_size > 100)
    b = bytearray(f.read_bytes())
    b[len(b) // 2] ^= 0x01  # one flipped bit: Orbax itself would not notice
    f.write_bytes(bytes(b))
    with pytest.warns(UserWarning, match=r"step 20: state/.*checksum.*loaded step 22"):
        loaded = loading.load_model(run)
    assert loaded.meta["step"] == 22


def test_damaged_metrics_file_is_named(sigterm_workdir, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(sigterm_workdir[0], run)
    ck = checkpoint.ckpt_dir(run)
    bad = ck / "20" / "metrics" / "metrics"
    bad.write_text('{"val_lo')
    from imupose.core.errors import InputError

    with pytest.raises(InputError, match=f"{bad}: damaged checkpoint metrics"):  # inference: an error naming it
        loading.load_model(run)
    # training: moved aside
    with pytest.warns(UserWarning, match="damaged checkpoint metrics.*moved to"), checkpoint.open_manager(run) as mngr:
        assert mngr.all_steps() == [22]
    assert (ck / "corrupt-20").is_dir()


def test_second_ctrl_c_stops_at_once(tmp_path, capsys):
    class _Twice(_SignalAfter):
        def train_epoch(self, epoch, start=0):
            for raw in super().train_epoch(epoch, start=start):
                if self.count == self.n:
                    os.kill(os.getpid(), signal.SIGINT)  # the first came just before this batch
                yield raw

    real, before = data.make_source, signal.getsignal(signal.SIGINT)
    data.make_source = lambda cfg, d: _Twice(real(cfg, d), 15, signal.SIGINT)
    try:
        rc = _train_in_process(tmp_path / "w")
    finally:
        data.make_source = real
    assert rc == 130 and "interrupted" in capsys.readouterr().err
    assert _steps(tmp_path / "w") == [10]  # no checkpoint of the interrupted step
    assert signal.getsignal(signal.SIGINT) == before


def test_sigterm_stops_promptly(sigterm_workdir):
    # The in-process run compiled, trained 22 steps, evaluated four times and stopped: well within a minute.
    assert sigterm_workdir[1] < 120
