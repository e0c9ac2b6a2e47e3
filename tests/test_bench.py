"""Smoke test of the benchmark suite (not a timed test): `run_bench(quick=True)` writes the documented keys."""

import json

from imupose.apps import bench

KEYS = [
    "train_step_s", "forward_s", "mc_vmapped_s", "mc_loop_s", "train_step_bf16_s", "reference_train_step_s",
    "reference_forward_s", "matmul_peak_gflops", "train_step_gflop", "train_step_gflops", "machine",
    "loadavg_start", "targets", "ratio_mc_loop_vs_vmapped",
]


def test_run_bench_quick(tmp_path, capsys):
    out = tmp_path / "bench.json"
    r = bench.run_bench(json_out=out, quick=True)
    saved = json.loads(out.read_text())
    assert set(KEYS) <= set(saved), set(KEYS) - set(saved)
    assert saved["quick"] is True and saved["machine"]["cores"] >= 1
    assert all(saved[k] > 0 for k in ("train_step_s", "forward_s", "mc_vmapped_s", "mc_loop_s"))
    # Optional parts either report numbers or say why they were skipped.
    assert ("stream_poses_per_s" in saved) or ("stream_note" in saved)
    assert ("prepare_s" in saved) or ("prepare_note" in saved)
    assert ("ratio_train" in saved) or ("torch_note" in saved)
    # Without PyTorch the PyTorch-relative targets are "not measured" (null), never "not met".
    torch_targets = ("train_ratio>=1.0", "forward_ratio>=1.0", "bf16_train_ratio>=1.25")
    assert all((saved["targets"][k] is None) == ("ratio_train" not in saved) for k in torch_targets)
    assert r["train_step_s"] == saved["train_step_s"]
    table = capsys.readouterr().out
    assert "train step float32" in table
    assert ("PyTorch 1 thread" in table) == ("torch_1thread_train_step_s" in saved)  # no empty PyTorch rows


def test_flops_paper_shapes():
    from imupose.core import configs

    f = bench.train_step_flops(configs.get_config("paper6").model, 16, 300)
    assert abs(f["train_step_gflop"] - 306) < 5  # the figure
