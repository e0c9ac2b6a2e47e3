"""Multi-process training (jax.distributed, CPU collectives over 127.0.0.1): per-process data shards, two
`imupose train` processes equal one process with two devices, checkpoints move between the two, and a process
killed during a save leaves no step a restart would take as valid (docs/scale.md)."""

import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from imupose.data import bank as bank_lib
from imupose.io.motion import Motion

# A dead peer must end the run quickly: seconds without a heartbeat before a process counts as dead.
HEARTBEAT_S = 10
RUN_TIMEOUT_S = 240  # one `imupose train` of the tiny config for a few steps takes ~30-40 s on 2 busy cores
TINY = ["--config", "tiny", "--set", "train.eval_every=2"]


# ----------------------------------------------------------------------------- data shards (no training)


class _CountingBank:
    """A MemoryBank that records which (clip, start, stop) ranges were read."""

    def __init__(self, bank):
        self._bank, self.reads = bank, []
        self.lengths = bank.lengths

    def split(self, name):
        return self._bank.split(name)

    def frames(self, i, start=0, stop=None):
        self.reads.append((int(i), int(start), int(stop)))
        return self._bank.frames(i, start, stop)


def _motions(n: int) -> list[Motion]:
    """Clips of 15-130 frames whose every frame differs (random numbers: the sampler only copies them)."""
    rng = np.random.default_rng(3)
    return [Motion(rot=rng.standard_normal((int(t), 24, 3, 3)).astype(np.float32), fps=30.0, name=f"clip{i}")
            for i, t in enumerate(rng.integers(15, 130, size=n))]


@pytest.mark.parametrize("num_shards", [2, 4])
def test_sampler_shards_are_disjoint_and_together_the_stream(num_shards):
    motions = _motions(16)
    window, batch = 40, 8
    whole = bank_lib.WindowSampler(bank_lib.MemoryBank(motions), "train", window, batch, seed=5)
    per = batch // num_shards
    banks = [_CountingBank(bank_lib.MemoryBank(motions)) for _ in range(num_shards)]
    shards = [bank_lib.WindowSampler(b, "train", window, batch, seed=5, rows=slice(k * per, (k + 1) * per))
              for k, b in enumerate(banks)]
    assert whole.num_batches() >= 2
    for epoch, start in ((0, 0), (1, 1)):
        want = list(whole.epoch_batches(epoch, start=start))
        got = [list(s.epoch_batches(epoch, start=start)) for s in shards]
        assert all(len(g) == len(want) for g in got)
        for b, w in enumerate(want):
            rot = np.concatenate([g[b].rot for g in got])
            mask = np.concatenate([g[b].mask for g in got])
            np.testing.assert_array_equal(rot, w.rot)
            np.testing.assert_array_equal(mask, w.mask)
            assert all(g[b].rot.shape[0] == per for g in got)
    # Each shard read only the windows of its own rows: disjoint positions of the plan, together all of them.
    plan = [w for epoch, start in ((0, 0), (1, 1)) for b in range(start, whole.num_batches())
            for w in whole.plan(epoch)[b * batch:(b + 1) * batch]]
    reads = [set(b.reads) for b in banks]
    for k, b in enumerate(banks):
        mine = [(i, s, s + n) for epoch, start in ((0, 0), (1, 1)) for bb in range(start, whole.num_batches())
                for i, s, n in whole.plan(epoch)[bb * batch + k * per:bb * batch + (k + 1) * per]]
        assert b.reads == mine
    assert sum(len(b.reads) for b in banks) == len(plan)
    assert set().union(*reads) == {(i, s, s + n) for i, s, n in plan}


def test_sampler_rows_must_be_a_contiguous_part_of_the_batch():
    bank = bank_lib.MemoryBank(_motions(6))
    for rows in (slice(2, 2), slice(0, 8, 2), slice(8, 10)):
        with pytest.raises(ValueError, match="rows"):
            bank_lib.WindowSampler(bank, "train", 30, 8, rows=rows)
    assert bank_lib.WindowSampler(bank, "train", 30, 8, rows=slice(6, 9)).rows == slice(6, 8)
    assert bank_lib.WindowSampler(bank, "train", 30, 8).rows == slice(0, 8)


# ----------------------------------------------------------------------------- processes


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(**extra) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu", **extra)
    for k in ("XLA_FLAGS", "IMUPOSE_DATA_PARALLEL", "IMUPOSE_DISTRIBUTED", "IMUPOSE_COORDINATOR",
              "IMUPOSE_NUM_PROCESSES", "IMUPOSE_PROCESS_ID"):
        env.pop(k, None)
    env.update(extra)
    return env


def _one_process_two_devices(argv, cwd) -> str:
    env = _env(XLA_FLAGS="--xla_force_host_platform_device_count=2")
    r = subprocess.run([sys.executable, "-m", "imupose", *argv], env=env, cwd=cwd, capture_output=True, text=True,
                       timeout=RUN_TIMEOUT_S, check=False)
    assert r.returncode == 0, r.stdout + r.stderr
    return r.stderr


def _start_two(argv, cwd, *, program=("-m", "imupose"), extra_env=None) -> list[subprocess.Popen]:
    port = _free_port()
    procs = []
    for pid in (0, 1):
        env = _env(IMUPOSE_DISTRIBUTED="1", IMUPOSE_COORDINATOR=f"127.0.0.1:{port}", IMUPOSE_NUM_PROCESSES="2",
                   IMUPOSE_PROCESS_ID=str(pid), IMUPOSE_HEARTBEAT_TIMEOUT=str(HEARTBEAT_S),
                   IMUPOSE_INIT_TIMEOUT="60", **(extra_env or {}))
        procs.append(subprocess.Popen([sys.executable, *program, *argv], env=env, cwd=cwd, text=True,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE))
    return procs


def _finish(procs, timeout=RUN_TIMEOUT_S) -> list[tuple[int, str, str]]:
    out, deadline = [], time.monotonic() + timeout
    try:
        for p in procs:
            o, e = p.communicate(timeout=max(1.0, deadline - time.monotonic()))
            out.append((p.returncode, o, e))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    return out


def _two_processes(argv, cwd) -> list[str]:
    res = _finish(_start_two(argv, cwd))
    for rc, o, e in res:
        assert rc == 0, o + e
    assert "training finished" in res[0][1] and "training finished" in res[1][1]
    return [e for _, _, e in res]


def _evals(workdir: pathlib.Path) -> list[tuple]:
    recs = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    return [(r["step"], r["val_loss"], r["train_loss"]) for r in recs if r["type"] == "eval"]


def _params(step_dir: pathlib.Path) -> list[np.ndarray]:
    import jax

    from imupose.training import checkpoint

    return [np.asarray(a) for a in jax.tree.leaves(checkpoint.load_weights(step_dir).params)]


def _assert_close(a, b, rtol=1e-6):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        scale = max(float(np.max(np.abs(x))), 1e-6)
        assert float(np.max(np.abs(x - y))) <= rtol * scale


def _assert_same_losses(a, b, rtol=1e-6):
    assert [r[0] for r in a] == [r[0] for r in b], (a, b)
    for ra, rb in zip(a, b):
        np.testing.assert_allclose(ra[1:], rb[1:], rtol=rtol)


_AGREE = textwrap.dedent(
    """
    import os, sys
    from imupose.training import parallel

    parallel.maybe_initialize_distributed()
    mine = {"0": [None, None, "max_minutes", None], "1": [None, "interrupted", "max_steps", "early_stopping"]}
    print([parallel.agreed_stop(r) for r in mine[os.environ["IMUPOSE_PROCESS_ID"]]])
    """
)


@pytest.mark.slow
@pytest.mark.xdist_group("multiprocess")  # one after the other: each starts processes of its own
def test_processes_agree_on_when_to_stop(tmp_path):
    """A signal reaches one process, a clock runs out on another: all stop at the same step, for the first
    reason in priority order (else one would wait in the next all-reduce for a peer that saved and left)."""
    res = _finish(_start_two([], tmp_path, program=("-c", _AGREE)), timeout=120)
    for rc, o, e in res:
        assert rc == 0, o + e
    # (the last line: gloo itself prints "[Gloo] Rank i is connected ..." on stdout when it connects)
    assert [o.strip().splitlines()[-1] for _, o, _ in res] == ["[None, 'interrupted', 'max_steps', 'early_stopping']"] * 2


@pytest.mark.slow
@pytest.mark.xdist_group("multiprocess")  # one after the other: each starts processes of its own
def test_two_processes_equal_one_process_two_devices_and_checkpoints_move_between_them(tmp_path):
    """The global batch of 4 split 2 + 2 over two processes equals one process sharding it over two devices;
    a two-process workdir resumes in one process and a one-process workdir in two processes, both again equal."""
    one, two = tmp_path / "one", tmp_path / "two"
    _one_process_two_devices(["train", *TINY, "--set", "train.max_steps=4", "--workdir", str(one)], tmp_path)
    _two_processes(["train", *TINY, "--set", "train.max_steps=4", "--workdir", str(two)], tmp_path)
    # Process 0 alone writes the run's files: one eval line per evaluation.
    assert [r[0] for r in _evals(two)] == [2, 4]
    _assert_same_losses(_evals(one), _evals(two))
    _assert_close(_params(one / "ckpt" / "4"), _params(two / "ckpt" / "4"))
    assert sorted(p.name for p in (two / "ckpt").iterdir() if p.name.isdigit()) == ["4"]

    # And back: each workdir continued by the other kind of run to step 6.
    _one_process_two_devices(["train", *TINY, "--set", "train.max_steps=6", "--workdir", str(two)], tmp_path)
    _two_processes(["train", *TINY, "--set", "train.max_steps=6", "--workdir", str(one)], tmp_path)
    assert [r[0] for r in _evals(one)] == [2, 4, 6]
    _assert_same_losses(_evals(one), _evals(two))
    _assert_close(_params(one / "ckpt" / "6"), _params(two / "ckpt" / "6"))


# Process 0 commits a step (Orbax: the rename of its temporary directory, after every process has written
# its part). This wrapper holds that commit of step KILL_STEP back, so the test can kill process 0 while the
# step is written but not committed: a half-written step on disk, the other process waiting for the commit.
_HOLD_COMMIT = textwrap.dedent(
    """
    import asyncio, os, pathlib, sys
    from imupose.apps import caches

    caches.use_compilation_cache()  # as the `imupose` command does, before JAX is imported
    from orbax.checkpoint._src.path import atomicity

    original = atomicity.on_commit_callback

    async def held(tmp_dir, **kw):
        final = pathlib.Path(str(tmp_dir.get_final()))
        if final.name == os.environ["KILL_STEP"]:
            pathlib.Path(os.environ["KILL_MARKER"]).write_text(str(tmp_dir.get()))
            await asyncio.sleep(600)
        return await original(tmp_dir, **kw)

    atomicity.on_commit_callback = held
    from imupose.apps import cli
    sys.exit(cli.main(sys.argv[1:]))
    """
)


@pytest.mark.slow
@pytest.mark.xdist_group("multiprocess")  # one after the other: each starts processes of its own
def test_a_process_killed_during_a_save_leaves_no_step_taken_as_valid(tmp_path):
    work, marker = tmp_path / "run", tmp_path / "saving"
    argv = ["train", *TINY, "--set", "train.max_steps=6", "--workdir", str(work)]
    procs = _start_two(argv, tmp_path, program=("-c", _HOLD_COMMIT),
                       extra_env={"KILL_STEP": "4", "KILL_MARKER": str(marker)})
    try:
        deadline = time.monotonic() + RUN_TIMEOUT_S
        while not marker.exists():
            assert time.monotonic() < deadline, "the save of step 4 never began"
            assert all(p.poll() is None for p in procs), _finish(procs, 5)
            time.sleep(0.05)
        half = pathlib.Path(marker.read_text())
        assert half.is_dir() and any(half.rglob("*")), half  # step 4 is on disk, uncommitted
        procs[0].send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        (rc0, _, _), (rc1, _, e1) = _finish(procs, timeout=HEARTBEAT_S + 60)
        # The surviving process does not hang on its dead peer: it fails within the heartbeat bound.
        took = time.monotonic() - t_kill
        assert rc0 == -signal.SIGKILL
        assert rc1 != 0, e1
        assert took < HEARTBEAT_S + 60, took
        print(f"process 1 ended {took:.1f} s after process 0 was killed (rc {rc1}): {e1.strip().splitlines()[-1]}")
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    steps = sorted(p.name for p in (work / "ckpt").iterdir() if p.name.isdigit())
    assert steps == ["2"], steps  # no step 4 to take
    killed_evals = _evals(work)
    assert [r[0] for r in killed_evals] == [2, 4]  # step 4 was evaluated, then killed while saving

    # A restart (the same command, two processes) resumes from step 2, not the half-written 4, and runs the
    # uninterrupted run's steps: its step 4 evaluation equals the killed run's.
    _two_processes(argv, tmp_path)
    evals = _evals(work)
    assert [r[0] for r in evals] == [2, 4, 4, 6]
    _assert_same_losses([evals[1]], [evals[2]])
    from imupose.training import checkpoint

    assert checkpoint.verify_step(work / "ckpt" / "6") is None
    assert (work / "ckpt" / "6" / checkpoint.MANIFEST).is_file()


def _numbers(tree, path=""):
    """{path: value} of every number in a JSON result (timings and paths left out)."""
    if isinstance(tree, dict):
        return {k: v for key, sub in tree.items() if key not in ("predict_seconds",)
                for k, v in _numbers(sub, f"{path}/{key}").items()}
    if isinstance(tree, list):
        return {k: v for i, sub in enumerate(tree) for k, v in _numbers(sub, f"{path}/{i}").items()}
    return {path: float(tree)} if isinstance(tree, (int, float)) and not isinstance(tree, bool) else {}


@pytest.mark.slow
@pytest.mark.xdist_group("multiprocess")  # one after the other: each starts processes of its own
def test_evaluate_on_two_processes_gives_the_one_process_metrics_and_process_0_writes(tmp_path):
    from helpers.banks import write_content_bank
    from helpers.models import write_untrained_model

    from imupose.core import configs

    bank = write_content_bank(tmp_path / "data")
    cfg = configs.get_config("tiny", ["data.fps=30"])
    dirs = {name: tmp_path / name for name in ("one", "p0", "p1")}
    for d in dirs.values():  # each run in its own folder, with relative paths: who wrote what shows
        (d / "model").mkdir(parents=True)
        write_untrained_model(d / "model", cfg)
    argv = ["evaluate", "--checkpoint", "model", "--data", str(bank), "--mc-samples", "2", "--json", "out.json",
            "--plots", "plots", "--recalibrate"]
    r = subprocess.run([sys.executable, "-m", "imupose", *argv], env=_env(), cwd=dirs["one"], capture_output=True,
                       text=True, timeout=RUN_TIMEOUT_S, check=False)
    assert r.returncode == 0, r.stdout + r.stderr
    port = _free_port()
    procs = []
    for pid in (0, 1):
        env = _env(IMUPOSE_DISTRIBUTED="1", IMUPOSE_COORDINATOR=f"127.0.0.1:{port}", IMUPOSE_NUM_PROCESSES="2",
                   IMUPOSE_PROCESS_ID=str(pid), IMUPOSE_HEARTBEAT_TIMEOUT=str(HEARTBEAT_S))
        procs.append(subprocess.Popen([sys.executable, "-m", "imupose", *argv], env=env, cwd=dirs[f"p{pid}"],
                                      text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE))
    (rc0, out0, err0), (rc1, out1, err1) = _finish(procs)
    assert rc0 == 0 and rc1 == 0, err0 + err1
    assert "MPJAE" in out0
    assert out1 == ""  # the table once, from process 0 (evaluation runs no collectives: gloo stays quiet)
    for name in ("one", "p0"):
        assert (dirs[name] / "out.json").is_file() and (dirs[name] / "model" / "calibration.json").is_file()
        assert any((dirs[name] / "plots").glob("*.png"))
    assert not (dirs["p1"] / "out.json").exists() and not (dirs["p1"] / "plots").exists()
    assert not (dirs["p1"] / "model" / "calibration.json").exists()
    one, two = (json.loads((dirs[n] / "out.json").read_text()) for n in ("one", "p0"))
    a, b = _numbers(one), _numbers(two)
    assert a.keys() == b.keys() and len(a) > 20
    for k in a:
        assert np.isclose(a[k], b[k], rtol=1e-6, atol=1e-9, equal_nan=True), (k, a[k], b[k])
    assert json.loads((dirs["one"] / "model" / "calibration.json").read_text()) == json.loads(
        (dirs["p0"] / "model" / "calibration.json").read_text())
