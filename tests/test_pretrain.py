"""experiments/pretrain.py, which made the shipped weights, end to end at a tiny budget: two 3-step phases on
the small content bank, export to a temporary folder, evaluation and model card; nothing goes into
imupose/weights."""

import importlib.util
import json
import pathlib
import types

import numpy as np
import pytest

from imupose.core.version import __version__
from imupose.data import bank as bank_lib
from imupose.inference import loading

REPO = pathlib.Path(__file__).resolve().parents[1]
TINY = ["--set", "model.dense=16", "--set", "model.hidden=8", "--set", "data.window=40", "--set", "data.fps=30",
        "--set", "train.batch_size=4", "--set", "train.max_steps=3", "--clean-minutes", "0",
        "--finetune-minutes", "0", "--eval-every", "3", "--mc", "2", "--val-clips", "2"]


def _pretrain():
    spec = importlib.util.spec_from_file_location("experiments_pretrain", REPO / "experiments" / "pretrain.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _weights_listing():
    root = REPO / "imupose" / "weights"
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in root.rglob("*")}


@pytest.mark.slow
def test_pretrain_tiny_budget_exports_a_loadable_model(content_bank, tmp_path, capsys):
    shipped_before = _weights_listing()
    work, out = tmp_path / "work", tmp_path / "weights" / "tinyp"
    argv = ["--bank", str(content_bank), "--config", "paper6", "--workdir", str(work), "--export", str(out), *TINY]
    pretrain = _pretrain()
    pretrain.main(argv)

    clean = json.loads((work / "clean" / "result.json").read_text())
    fine = json.loads((work / "finetune" / "result.json").read_text())
    assert clean["steps"] == fine["steps"] == 3 and clean["runs"] == fine["runs"] == 1
    assert clean["config"]["data"]["augment"]["noise_deg"] == 0.0  # sensor noise only while fine-tuning
    assert fine["config"]["data"]["augment"]["noise_deg"] == 1.0
    assert fine["config"]["train"]["learning_rate"] == pytest.approx(5e-4)

    params = np.load(out / "params.npz")
    assert {params[k].dtype for k in params.files} == {np.dtype(np.float16)}
    meta = json.loads((out / "meta.json").read_text())
    assert meta["imupose_version"] == __version__ and meta["dtype"] == "float16"
    loaded = loading.load_model(out)
    assert loaded.config.model.hidden == 8 and loaded.config.data.input_kind == "paper6"
    report = json.loads((out / "test_metrics.json").read_text())
    res = report["test_offline_mc"]
    assert res["mc_samples"] == 2 and res["sequences"] == len(bank_lib.Bank(content_bank).split("test"))
    assert loaded.meta["sigma_scale"] == pytest.approx(res["novelty"]["scale"])  # the stored calibration
    assert loaded.meta["novelty"] is not None
    # float16 weights change a 3-step model's predictions by far less than a degree
    assert max(abs(v) for v in report["fp16_minus_fp32_dropout_off_deg"].values()) < 0.5
    card = (out / "README.md").read_text()
    assert "`tinyp`" in card and "hidden **8**" in card and "CC BY-NC 4.0" in card
    assert f"{res['mpjae_deg']['distal']:.2f}" in card
    assert "docs/model_quality.md" in card, "the card links the targets page"

    # Re-running the command skips the finished phases; --recalibrate keeps the weights and the original command.
    weights = (out / "params.npz").read_bytes()
    capsys.readouterr()
    pretrain.main([*argv, "--recalibrate", "--name", "shipped6"])
    printed = capsys.readouterr().out
    assert "[clean] already done" in printed and "[finetune] already done" in printed
    assert (out / "params.npz").read_bytes() == weights
    again = json.loads((out / "test_metrics.json").read_text())
    assert again["command"] == report["command"] and "--recalibrate" in again["recalibrate_command"]
    assert f"--export {out}" in report["command"] and "--recalibrate" not in report["command"]
    assert report["test_offline_mc"]["sigma_scale_objective"] == "coverage"
    card = (out / "README.md").read_text()
    assert "# imupose shipped model `shipped6`" in card and "68.27% of their errors" in card
    assert _weights_listing() == shipped_before  # the shipped weights are untouched


@pytest.mark.slow
def test_pretrain_continues_and_lists_every_phase(content_bank, tmp_path):
    """A second pretrain run continues the first's clean phase from its float32 state (step and schedule go
    on) and lists all four phases with cumulative minutes; the 30 fps bank trains a 30 Hz model."""
    pre = _pretrain()
    tiny = ["--set", "model.dense=16", "--set", "model.hidden=8", "--set", "data.window_s=1.0",
            "--set", "train.batch_size=4", "--eval-every", "3", "--clean-minutes", "5", "--finetune-minutes", "5"]
    run1, run2 = tmp_path / "pre1", tmp_path / "pre2"
    pre.main(["--bank", str(content_bank), "--workdir", str(run1), *tiny, "--set", "train.max_steps=3"])
    pre.main(["--bank", str(content_bank), "--workdir", str(run2), *tiny, "--set", "train.max_steps=6",
              "--continue-from", str(run1 / "clean")])
    rows = json.loads((run2 / "phases.json").read_text())
    assert [r["phase"] for r in rows] == ["clean", "finetune", "clean", "finetune"]
    assert [r["start"]["kind"] for r in rows] == ["fresh", "init-from", "state", "init-from"]
    assert rows[2]["steps"] == [3, 6] and rows[0]["steps"] == [0, 3]
    cum = [r["cumulative_minutes"] for r in rows]
    assert cum == sorted(cum) and abs(cum[-1] - sum(r["minutes"] for r in rows)) < 1e-9
    assert rows[0]["data"]["fps"] == 30.0
    assert loading.load_model(run2 / "finetune").config.data.fps == 30.0
    table = pre.phases_table(rows)
    assert table.count("\n") == 5 and "state from" in table and "3 -> 6" in table
    assert all(r["machine"] for r in rows) and rows[0]["machine"] in table.splitlines()[2]  # each phase's CPU


def _report(minutes, distal, cov, sequences=(294, 13), comparison=None):
    per_set = {ds: {"sequences": n, "mpjae_deg": {"distal": distal + i, "tracking": 2.0, "other": 1.0},
                    "stored": {"coverage_1sigma": cov}}
               for i, (ds, n) in enumerate(zip(("dataset-2", "dataset-1"), sequences))}
    r = {"training": {"wall_minutes": minutes}, "bank": "runs/bank-both30", "test_offline_mc_per_set": per_set}
    if comparison is not None:
        r["comparison"] = comparison
    return r


def test_card_comparison_chains_earlier_models(tmp_path):
    """`--compare LABEL=DIR`: rows from each DIR's test_metrics.json, then the rows its own card compared against;
    other test clips give '-' instead of a number that would not compare."""
    pretrain = _pretrain()
    s7, s8 = tmp_path / "s7", tmp_path / "s8"
    s7.mkdir(), s8.mkdir()
    (s7 / "test_metrics.json").write_text(json.dumps(_report(33, 4.04, 0.733, sequences=(290, 13))))
    older = [pretrain.comparison_row("session 6", _report(56, 5.59, 0.700))]
    (s8 / "test_metrics.json").write_text(json.dumps(_report(139, 3.61, 0.741, comparison=older)))
    rows = pretrain.compared_rows([f"session 8={s8}", f"session 7={s7}"])
    assert [r["label"] for r in rows] == ["session 8", "session 6", "session 7"]
    this = pretrain.comparison_row("this one", _report(245, 3.2, 0.69))
    card = pretrain._compare_section([this, *rows], "runs/bank-both30")
    lines = {ln.split(" | ")[0]: ln for ln in card.splitlines() if ln.startswith("| ")}
    assert "**3.20 / 2.00 / 1.00**" in lines["| this one"] and "| 245 min |" in lines["| this one"]
    assert "3.61 / 2.00 / 1.00 | 0.741 | 4.61 / 2.00 / 1.00" in lines["| session 8"]
    assert lines["| session 7"].endswith("| 33 min | - | - | 5.04 / 2.00 / 1.00 | 0.733 |")  # other ds2 clips
    assert pretrain._compare_section([this], "runs/bank-both30") == ""
    with pytest.raises(SystemExit, match="LABEL=DIR"):
        pretrain.compared_rows([str(s8)])
    with pytest.raises(SystemExit, match="not found"):
        pretrain.compared_rows([f"x={tmp_path}"])


def test_lr_scale_and_the_best_step_in_the_phases_table():
    import argparse

    pretrain = _pretrain()
    a = argparse.Namespace(config="paper6", precision=None, batch_size=None, lr_rule="sqrt", lr_scale=0.3)
    assert pretrain._with_recipe(a, []).train.learning_rate == pytest.approx(3e-4)
    assert pretrain._with_recipe(a, ["train.learning_rate=0.0005"]).train.learning_rate == pytest.approx(1.5e-4)
    a.batch_size = 64  # the batch rule first (sqrt: x2), then the scale
    assert pretrain._with_recipe(a, []).train.learning_rate == pytest.approx(6e-4)
    rows = pretrain.phase_rows([
        pretrain._entry("clean", {"workdir": "w/clean", "wall_minutes_total": 85.0, "steps": 15025,
                                  "best_step": 4000, "start": {"kind": "state", "from": "x", "step": 2846}}),
        {"phase": "finetune", "workdir": "w/finetune", "minutes": 20.0, "steps": [0, 2900]},  # older record
    ])
    table = pretrain.phases_table(rows)
    assert "| 2846 -> 15025 (best 4000) | 85 | 85 |" in table and "| 0 -> 2900 | 20 | 105 |" in table


def test_an_interrupted_phase_resumes_with_what_is_left_of_its_minutes(tmp_path, monkeypatch, capsys):
    from imupose.core import configs
    from imupose.training import train

    pretrain = _pretrain()
    cfg = configs.get_config("tiny", ["train.max_minutes=95"])
    bank = types.SimpleNamespace(path="runs/bank", summary=lambda: {"fps": 30.0, "sequences": 1, "frames": 300})
    seen = []

    class Source:
        def __init__(self, c, b):
            self.c = c

        def num_train_batches(self):
            return 1

    def fake_train(c, out, source, **kw):
        seen.append(c.train.max_minutes)
        if len(seen) == 1:
            raise train.Interrupted(15, 2000, out)
        return {"best_step": 3000, "best_val_loss": -1.0, "steps": 3000, "epochs": 1, "stop_reason": "max_minutes"}

    monkeypatch.setattr(pretrain.data, "DataSource", Source)
    monkeypatch.setattr(pretrain.train, "train_and_evaluate", fake_train)
    clock = iter([0.0, 40 * 60.0, 40 * 60.0, 95 * 60.0, 95 * 60.0])  # 40 minutes, interrupted, then 55
    monkeypatch.setattr(pretrain.time, "time", lambda: next(clock))
    with pytest.raises(train.Interrupted):
        pretrain._phase("clean", cfg, tmp_path, bank)
    r = pretrain._phase("clean", cfg, tmp_path, bank)  # the same command again
    assert seen == [95.0, pytest.approx(55.0)]
    assert r["wall_minutes_total"] == pytest.approx(95.0) and r["runs"] == 2
    assert r["config"]["train"]["max_minutes"] == 95.0, "the phase records the budget it was given"
    assert "40.0 of its 95 minutes spent before the interruption, 55.0 left" in capsys.readouterr().out
    runs = [json.loads(line) for line in (tmp_path / "clean" / "runs.jsonl").read_text().splitlines()]
    assert runs[0] == {"steps": 2000, "wall_minutes": 40.0, "interrupted": True} and "interrupted" not in runs[1]


def test_card_lists_models_measured_on_other_clips_below_the_table():
    pretrain = _pretrain()
    this = pretrain.comparison_row("this one", _report(121, 4.64, 0.695))
    old = {"training": {"wall_minutes": 45.0}, "bank": "runs/bank-ds2",  # before per-set tables existed
           "test_offline_mc": {"sequences": 290, "fps": 60.0, "novelty": {"coverage_1sigma": 0.7213},
                               "mpjae_deg": {"distal": 10.34, "tracking": 8.23, "other": 2.93}}}
    card = pretrain._compare_section([this, pretrain.comparison_row("session 5", old)], "runs/bank-both30")
    assert "| this one" not in card, "no table of one row"
    assert ("session 5 (45 min; bank `runs/bank-ds2`, 290 test clips at 60 Hz): 10.34 / 8.23 / 2.93, coverage 0.721"
            in card)
    s7 = pretrain.comparison_row("session 7", _report(33, 4.04, 0.733))
    card = pretrain._compare_section([this, s7, pretrain.comparison_row("session 5", old)], "runs/bank-both30")
    assert "| session 7 | 33 min | 4.04" in card and "| session 5" not in card and "session 5 (45 min" in card
    # a report with the `stored` block: its coverage is the stored calibration's, as in the per-set cells
    newer = {**old, "test_offline_mc": {**old["test_offline_mc"], "stored": {"coverage_1sigma": 0.6895}}}
    assert pretrain.comparison_row("newer", newer)["whole"]["coverage_1sigma"] == 0.6895
