"""benchmarks/throughput.py on the tiny config at a tiny budget (a smoke test: says nothing about speed),
and the batch-size learning-rate rule it uses."""

import importlib.util
import json
import math
import pathlib

import pytest

from imupose.core import configs
from imupose.training import batch_scaling

SCRIPT = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "throughput.py"


def _script():
    spec = importlib.util.spec_from_file_location("benchmarks_throughput", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_sqrt_rule():
    base = configs.get_config("paper6").train  # batch 16, lr 1e-3, decay 5000 steps
    cfg = configs.get_config("paper6", batch_scaling.scaled_train_overrides(base, 64))
    assert cfg.train.batch_size == 64
    assert math.isclose(cfg.train.learning_rate, 2e-3, rel_tol=1e-5)  # sqrt(64 / 16) = 2
    assert cfg.train.decay_steps == 1250  # same decay per sample seen
    same = configs.get_config("paper6", batch_scaling.scaled_train_overrides(base, 16))
    assert same.train == base
    lin = configs.get_config("paper6", batch_scaling.scaled_train_overrides(base, 32, "linear")).train
    assert math.isclose(lin.learning_rate, 2e-3, rel_tol=1e-5) and lin.decay_steps == 2500
    assert batch_scaling.scaled_train_overrides(base, 32, "none") == ["train.batch_size=32"]
    with pytest.raises(ValueError):
        batch_scaling.scaled_train_overrides(base, 32, "cube")


def test_steady_window_between_synchronized_fetches():
    mod = _script()
    times = [0.0, 5.0] + [5.0 + i for i in range(1, 400)]  # a slow first step, then one step per second
    frames = [10.0] * 350  # 350 batches trained, the 351st fetched when the limit stopped the loop
    rate, steps, window, (a, b) = mod.steady_rate(times[:351], frames, 10.0, 100)
    assert window == "synchronized" and (a, b) == (100, 300)
    assert steps == 1.0 and rate == 1.0  # 200 batches of 10 frames at 10 Hz in 200 s
    rate, steps, window, (a, b) = mod.steady_rate(times[:8], frames[:7], 10.0, 100)
    assert window == "approximate" and (a, b) == (3, 7) and steps == 1.0
    assert mod.steady_rate(times[:7], frames[:7], 10.0, 100)[0] is None  # no fetch after the last batch


@pytest.mark.slow
def test_throughput_smoke_and_resume(tmp_path):
    mod = _script()
    argv = ["--config", "tiny", "--minutes", "30", "--max-steps", "6", "--batch", "4", "--precision", "float32",
            "bfloat16", "--out", str(tmp_path)]
    r = mod.main(argv)
    saved = json.loads((tmp_path / "throughput.json").read_text())
    assert set(saved["settings"]) == {"b4-float32", "b4-bfloat16"}
    assert saved["machine"]["cores"] >= 1
    for name, s in saved["settings"].items():
        assert s["steps"] == 6 and s["stop_reason"] == "max_steps", s
        # 6 training windows of 60 frames at 60 Hz: 4 rows x 1 s each (tiny windows are fully valid)
        assert math.isclose(s["motion_s_trained"], 6 * 4 * 60 / 60.0), s
        assert s["motion_s_per_s"] > 0 and s["motion_s_per_s_overall"] > 0 and s["steps_per_s"] > 0
        assert s["steady_window"] == "approximate" and s["steady_batches"] == [3, 6]  # 6 steps < 2 x LOG_EVERY
        assert s["motion_s_per_s_overall"] < s["motion_s_per_s"]  # overall includes compilation and evaluation
        assert s["val_mpjae_deg"] > 0 and s["cpu_s"] > 0
        assert (tmp_path / name / "result.json").is_file()
    assert saved["settings"]["b4-bfloat16"]["precision"] == "bfloat16"
    # A re-run skips finished settings (same results); an unfinished one is measured again from scratch.
    (tmp_path / "b4-float32" / "result.json").unlink()
    again = mod.main(argv)
    assert again["settings"]["b4-bfloat16"] == r["settings"]["b4-bfloat16"]
    assert again["settings"]["b4-float32"]["steps"] == 6
    assert again["settings"]["b4-float32"]["wall_s"] != r["settings"]["b4-float32"]["wall_s"]
