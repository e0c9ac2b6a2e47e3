"""Fuzz: 1,000 seeded random mutations of a small SMPL BVH file; the reader (and the retargeting `prepare` runs on
each file) may only fail with `InputError`, and whatever they accept is finite and well-shaped."""

import re
import warnings

import numpy as np
import pytest

from imupose.simulation import synth
from imupose.core.errors import InputError
from imupose.io import bvh, mocap

N_MUTATIONS = 1000
_NUMBER = re.compile(rb"-?\d+(?:\.\d+)?(?:e[+-]?\d+)?")
_JUNK_NUMBERS = [b"nan", b"-nan", b"inf", b"-inf", b"1e999", b"1e308", b"-1e308", b"1e-320", b"0x1F", b"1.2.3",
                 b"--1", b"+", b"", b"\x00", b"\xff", b"12abc", b"\xe2\x80\x93" + b"3", b"1,5", b"99999999999999999999"]
_TOKENS = [b"{", b"}", b"ROOT pelvis", b"JOINT", b"End Site", b"OFFSET", b"CHANNELS", b"MOTION", b"HIERARCHY",
           b"Frames:", b"Frame Time:", b"Xrotation", b"Wrotation", b"\n", b"\t", b"\r\n"]


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> bytes:
    p = tmp_path_factory.mktemp("bvh") / "base.bvh"
    bvh.write_smpl_bvh(synth.generate(0, "walk", 0.1, 30.0), p)  # 3 frames
    return p.read_bytes()


def _mutate(rng: np.random.Generator, data: bytes) -> bytes:
    b = bytes(data)
    for _ in range(int(rng.integers(1, 4))):
        op = int(rng.integers(0, 9))
        n = len(b)
        if n == 0:
            break
        i = int(rng.integers(0, n))
        if op == 0:  # flip bytes
            ba = bytearray(b)
            for _ in range(int(rng.integers(1, 6))):
                ba[int(rng.integers(0, n))] = int(rng.integers(0, 256))
            b = bytes(ba)
        elif op == 1:  # truncate
            b = b[:i]
        elif op in (2, 3):  # delete or duplicate a line
            lines = b.split(b"\n")
            k = int(rng.integers(0, len(lines)))
            lines[k:k + 1] = [] if op == 2 else [lines[k], lines[k]]
            b = b"\n".join(lines)
        elif op == 4:  # replace a number by junk
            nums = list(_NUMBER.finditer(b))
            if nums:
                m = nums[int(rng.integers(0, len(nums)))]
                b = b[:m.start()] + _JUNK_NUMBERS[int(rng.integers(0, len(_JUNK_NUMBERS)))] + b[m.end():]
        elif op == 5:  # change a channel count
            cs = list(re.finditer(rb"CHANNELS (\d+)", b))
            m = cs[int(rng.integers(0, len(cs)))] if cs else None
            if m:
                b = b[:m.start(1)] + str(int(rng.integers(-1, 8))).encode() + b[m.end(1):]
        elif op == 6:  # change the frame count or frame time
            key = (rb"Frames: (\S+)", rb"Frame Time: (\S+)")[int(rng.integers(0, 2))]
            m = re.search(key, b)
            if m:
                new = [b"0", b"-1", b"2", b"4", b"1000000", b"0.0", b"1e-30", b"nan", b"x"][int(rng.integers(0, 9))]
                b = b[:m.start(1)] + new + b[m.end(1):]
        elif op == 7:  # insert a structural token
            b = b[:i] + b" " + _TOKENS[int(rng.integers(0, len(_TOKENS)))] + b" " + b[i:]
        else:  # delete a span
            b = b[:i] + b[i + int(rng.integers(1, 300)):]
    return b


@pytest.mark.slow
def test_bvh_fuzz(base):
    d = bvh.parse_bvh(base, name="base.bvh")
    assert d.num_frames == 3 and len(d.skeleton.names) == 24
    m = mocap.load_motion("base.bvh", base, skeleton="auto", fps=60.0)
    assert m.rot.shape[1:] == (24, 3, 3)
    rng = np.random.default_rng(20261213)
    outcomes = {"ok": 0, "InputError": 0}
    for k in range(N_MUTATIONS):
        data = _mutate(rng, base)
        name = f"m{k}.bvh"
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                d = bvh.parse_bvh(data, name=name)
                rot = d.local_rotations()
                # what `imupose prepare` does with each file: retarget to SMPL-24 and resample
                motion = mocap.load_motion(name, data, skeleton="auto", fps=60.0)
        except InputError as e:
            msg = str(e)
            assert msg.startswith(name) and msg.strip() != name, f"mutation {k}: message {msg!r}"
            assert "\n" not in msg.strip(), f"mutation {k}: multi-line message {msg!r}"
            outcomes["InputError"] += 1
            continue
        except Exception as e:  # noqa: BLE001 -- the point of the test
            pytest.fail(f"mutation {k}: {type(e).__name__}: {e}\n{data[:3000]!r}")
        assert np.all(np.isfinite(d.values)) and d.values.shape == (d.num_frames, d.skeleton.num_channels)
        assert np.all(np.isfinite(rot))
        assert motion.rot.shape[1:] == (24, 3, 3) and np.all(np.isfinite(motion.rot))
        assert motion.trans.shape == (motion.rot.shape[0], 3) and np.all(np.isfinite(motion.trans))
        outcomes["ok"] += 1
    print(outcomes)
    # Both outcomes occur: the mutations are neither all fatal nor all harmless.
    assert outcomes["ok"] > 20 and outcomes["InputError"] > 300, outcomes
