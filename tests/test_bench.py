"""Smoke test of the benchmark suite (not a timed test): `run_bench(quick=True)` writes the documented keys."""

import json
import math

import pytest

from imupose.apps import bench, bench_torch

KEYS = [
    "train_step_s", "forward_s", "mc_vmapped_s", "mc_loop_s", "train_step_bf16_s", "reference_train_step_s",
    "reference_forward_s", "matmul_peak_gflops", "train_step_gflop", "train_step_gflops", "machine",
    "loadavg_start", "targets", "ratio_mc_loop_vs_vmapped",
]
TORCH_TARGETS = ("train_ratio>=1.0", "forward_ratio>=1.0", "bf16_train_ratio>=1.25", "bf16_train>=1.0x_torch_best",
                 "bf16_forward>=1.0x_torch_best")
AMX_TARGETS = ("bf16_train>=2x_torch_fp32_amx", "bf16_forward>=2x_torch_fp32_amx")
TORCH_BF16_KEYS = ("torch_bf16_train_step_s", "torch_bf16_forward_s", "ratio_train_bf16_vs_torch_bf16",
                   "ratio_forward_bf16_vs_torch_bf16", "ratio_train_bf16_vs_torch_best",
                   "ratio_forward_bf16_vs_torch_best")


def _run_quick(tmp_path):
    out = tmp_path / "bench.json"
    r = bench.run_bench(json_out=out, quick=True)
    saved = json.loads(out.read_text())
    assert r["train_step_s"] == saved["train_step_s"]
    return saved


@pytest.mark.slow
def test_run_bench_quick(tmp_path, capsys):
    saved = _run_quick(tmp_path)
    assert set(KEYS) <= set(saved), set(KEYS) - set(saved)
    assert saved["quick"] is True and saved["machine"]["cores"] >= 1
    assert all(saved[k] > 0 for k in ("train_step_s", "forward_s", "mc_vmapped_s", "mc_loop_s"))
    # Optional parts either report numbers or say why they were skipped.
    assert saved["stream_poses_per_s"] > 0
    assert ("prepare_s" in saved) or ("prepare_note" in saved)
    assert ("ratio_train" in saved) or ("torch_note" in saved)
    # Without PyTorch the PyTorch-relative targets are "not measured" (null), never "not met".
    assert all((saved["targets"][k] is None) == ("ratio_train" not in saved) for k in TORCH_TARGETS)
    table = capsys.readouterr().out
    assert "train step float32" in table
    assert ("PyTorch 1 thread" in table) == ("torch_1thread_train_step_s" in saved)  # no empty PyTorch rows
    if "torch_note" in saved:  # no PyTorch here: test_run_bench_quick_without_torch covers that case
        return
    # With PyTorch: bf16 autocast rows beside float32, ratios, and the issue-17 targets evaluated.
    assert all(saved[k] > 0 for k in TORCH_BF16_KEYS), [k for k in TORCH_BF16_KEYS if k not in saved]
    assert saved["torch_best_train_step_s"] <= min(saved["torch_train_step_s"], saved["torch_bf16_train_step_s"])
    assert all(isinstance(saved["targets"][k], bool) for k in TORCH_TARGETS)
    for k in AMX_TARGETS:  # evaluated only on CPUs with AMX
        assert isinstance(saved["targets"][k], bool) == saved["machine"]["amx_bf16"], k
    assert "train step, PyTorch bf16 autocast" in table and "forward, PyTorch bf16 autocast" in table


@pytest.mark.slow
def test_run_bench_quick_without_torch(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(bench_torch, "available", lambda: False)
    saved = _run_quick(tmp_path)
    assert "torch_note" in saved and not any(k.startswith("torch_") and k != "torch_note" for k in saved)
    assert all(saved["targets"][k] is None for k in TORCH_TARGETS + AMX_TARGETS)
    table = capsys.readouterr().out
    assert "PyTorch bf16 autocast" not in table and "not measured" in table


def _fake(amx: bool, bf16_train: float) -> dict:
    """A results dict as `bench` fills it, with PyTorch float32 2.0 s / bf16 autocast 1.0 s train steps."""
    r = {"machine": {"amx_bf16": amx}, "train_step_gflop": 300.0, "forward_gflop": 100.0, "matmul_peak_gflops": 200.0,
         "train_step_s": 2.5, "forward_s": 0.6, "train_step_bf16_s": bf16_train, "forward_bf16_s": 0.2,
         "mc_vmapped_s": 1.0, "mc_loop_s": 2.0, "torch_train_step_s": 2.0, "torch_forward_s": 0.5,
         "torch_1thread_train_step_s": 2.2, "torch_1thread_forward_s": 0.55, "torch_bf16_train_step_s": 1.0,
         "torch_bf16_forward_s": 0.3, "torch_bf16_1thread_train_step_s": 1.2, "torch_bf16_1thread_forward_s": 0.25}
    bench._derive(r)
    return r


def test_targets_against_the_fastest_pytorch_setting():
    r = _fake(amx=True, bf16_train=0.9)
    assert r["torch_best_train_step_s"] == 1.0 and r["torch_best_forward_s"] == 0.25
    assert math.isclose(r["ratio_train_bf16_vs_torch_best"], 1.0 / 0.9)
    assert math.isclose(r["ratio_forward_bf16_vs_torch_best"], 0.25 / 0.2)
    assert math.isclose(r["ratio_train_bf16_vs_torch_bf16"], 1.0 / 0.9)
    t = r["targets"]
    assert t["bf16_train>=1.0x_torch_best"] and t["bf16_forward>=1.0x_torch_best"]
    assert t["bf16_train>=2x_torch_fp32_amx"] and t["bf16_forward>=2x_torch_fp32_amx"]  # 2.0/0.9, 0.5/0.2
    assert t["train_ratio>=1.0"] is False  # 2.0 / 2.5
    slow = _fake(amx=True, bf16_train=1.1)["targets"]
    assert slow["bf16_train>=1.0x_torch_best"] is False and slow["bf16_train>=2x_torch_fp32_amx"] is False
    no_amx = _fake(amx=False, bf16_train=0.9)["targets"]
    assert no_amx["bf16_train>=2x_torch_fp32_amx"] is None and no_amx["bf16_train>=1.0x_torch_best"] is True


def test_flops_paper_shapes():
    from imupose.core import configs

    f = bench.train_step_flops(configs.get_config("paper6").model, 16, 300)
    assert abs(f["train_step_gflop"] - 306) < 5  # the figure
