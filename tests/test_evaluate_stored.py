"""The `stored` block of `imupose evaluate --json`: sigma exactly as `imupose predict` outputs it, on every path."""

import dataclasses
import json
import shutil

import jax
import numpy as np
import pytest

from imupose.apps import cli
from imupose.core import configs
from imupose.data import bank as bank_lib, pipeline as data
from imupose.evaluation import evaluate, metrics
from imupose.inference import loading
from imupose.inference import mc_dropout as infer
from imupose.training import checkpoint

from helpers.models import write_untrained_model

pytestmark = pytest.mark.slow  # every test trains or evaluates a model

TINY = configs.get_config("tiny")
TINY = dataclasses.replace(TINY, model=dataclasses.replace(TINY.model, dense=8, hidden=4))
STORED_KEYS = {"scale", "novelty", "alpha", "distance_median", "distance_p90", "sigma_mean_deg",
               "coverage_1sigma", "coverage_2sigma", "nll", "ece", "spearman_sigma_error", "ause"}


def _no_nan(text: str) -> dict:
    def bad(c):
        raise AssertionError(f"{c} in the JSON")
    return json.loads(text, parse_constant=bad)


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """An untrained tiny model with a stored calibration: scale 1.7 and an input-novelty term (alpha 0.5)."""
    d = write_untrained_model(tmp_path_factory.mktemp("model"), TINY)
    bank = data.synthetic_bank(TINY, seed=3, n=10)
    seqs = evaluate.predict_split(loading.load_model(d), data.make_eval_batches(TINY, bank, "val"),
                                  mode="offline", mc_samples=1, key=jax.random.key(0))
    _, nov = evaluate.fit_novelty(seqs, 0.5)
    checkpoint.save_sigma_scale(d, 1.7, novelty=nov)
    return d


@pytest.fixture
def bank(monkeypatch):
    b = data.synthetic_bank(TINY, seed=3, n=10)
    monkeypatch.setattr(data, "open_bank", lambda path: b)
    return b


def test_stored_block_is_the_sigma_predict_outputs(calibrated, bank):
    """stored_metrics == the metrics of `predict_offline` with the model's stored calibration (what
    `imupose predict` calls), on the same inputs."""
    loaded = loading.load_model(calibrated)
    pairs = list(data.make_eval_batches(TINY, bank, "test"))
    seqs = evaluate.predict_split(loaded, pairs, mode="offline", mc_samples=1, key=jax.random.key(0))
    errs, sigs = [], []
    for b, ev in pairs:
        p = infer.predict_offline(loaded, np.asarray(b.x), np.asarray(b.mask), num_samples=1)  # stored calibration
        for r, n in enumerate(np.asarray(b.mask).sum(1).astype(int)[: len(ev.names)]):
            errs.append(np.asarray(p.mean)[r, :n] - np.asarray(b.y)[r, :n])
            sigs.append(np.asarray(p.sigma)[r, :n])
    want = metrics.uncertainty_metrics(np.concatenate(errs), np.concatenate(sigs))
    got = evaluate.stored_metrics(seqs, loaded)
    assert got["scale"] == pytest.approx(1.7) and got["novelty"] and got["alpha"] == pytest.approx(0.5)
    for k, v in want.items():
        assert got[k] == pytest.approx(v, rel=1e-4, abs=1e-6), k


@pytest.mark.parametrize("mode,extra", [("offline", []), ("online", ["--window", "5,2"]),
                                        ("offline", ["--perturb", "noise", "--fps", "30"])])
def test_stored_block_in_every_evaluate_json(calibrated, bank, tmp_path, mode, extra):
    out, model_dir = tmp_path / "res.json", shutil.copytree(calibrated, tmp_path / "m")  # evaluate stores a new one
    assert cli.main(["evaluate", "--checkpoint", str(model_dir), "--data", "BANK", "--mode", mode,
                     "--mc-samples", "2", "--json", str(out), *extra]) == 0
    res = _no_nan(out.read_text())
    assert "stored_scale" not in res and STORED_KEYS <= set(res["stored"])
    assert res["stored"]["scale"] == pytest.approx(1.7) and 0 <= res["stored"]["coverage_1sigma"] <= 1
    assert res["uncertainty_headline"] == "fitted on val"
    assert set(res["posture_split"]) == {"component_deg", "offset_deg", "residual_deg", "clips"}
    for path in res.get("nulls", {}):  # every null says why
        node = res
        for part in path.split("."):
            node = node[int(part)] if isinstance(node, list) else node[part]
        assert node is None


def test_without_a_val_split_the_headline_is_the_stored_one(calibrated, monkeypatch, tmp_path):
    motions = [data.synthetic_bank(TINY, seed=4, n=4).motion(i) for i in range(4)]
    b = bank_lib.MemoryBank(motions, split=(0, 0, 100))
    assert not b.split("val") and b.split("test")
    monkeypatch.setattr(data, "open_bank", lambda path: b)
    out = tmp_path / "res.json"
    assert cli.main(["evaluate", "--checkpoint", str(calibrated), "--data", "BANK", "--mc-samples", "2",
                     "--json", str(out)]) == 0
    res = _no_nan(out.read_text())
    assert res["uncertainty_headline"].startswith("stored calibration (no val split)")
    for k in ("coverage_1sigma", "nll", "ece"):
        assert res[k] == pytest.approx(res["stored"][k])
    assert "novelty" not in res and res["sigma_scale_source"] == "stored"


def test_studies_evaluate_model_reports_stored(calibrated, bank):
    res, _ = evaluate.evaluate_model(loading.load_model(calibrated), bank, "test", mc_samples=1, fit_scale=False)
    assert STORED_KEYS <= set(res["stored"]) and res["stored"]["scale"] == pytest.approx(1.7)
    null = evaluate.null_reasons({"a": {"spearman_sigma_error": float("nan"), "x": float("inf"), "ok": 1.0}})
    assert set(null) == {"a.spearman_sigma_error", "a.x"} and "constant" in null["a.spearman_sigma_error"]


def test_posture_split_separates_a_constant_offset():
    """A prediction that is the truth plus a constant per clip: all error is offset, the residual is zero; a
    zero-mean wiggle is all residual."""
    rng = np.random.default_rng(0)
    ys = [0.3 * rng.standard_normal((50, 45)).astype(np.float32) for _ in range(3)]
    offs = [np.full((1, 45), 0.02 * (i + 1), np.float32) for i in range(3)]
    seqs = evaluate.Sequences(["a", "b", "c"], [y + o for y, o in zip(ys, offs)], [], [], [], ys, [], [])
    split = evaluate.posture_split(seqs, "expmap")
    assert split["residual_deg"]["all"] == pytest.approx(0.0, abs=1e-4)
    assert split["offset_deg"]["all"] == pytest.approx(split["component_deg"]["all"], rel=1e-5)
    assert split["offset_deg"]["all"] == pytest.approx(np.degrees(0.04), rel=1e-4)  # frame-weighted mean
    wiggle = np.sin(np.linspace(0, 2 * np.pi, 50, endpoint=False))[:, None].astype(np.float32) * 0.01
    seqs2 = seqs._replace(mean=[y + wiggle for y in ys])
    split2 = evaluate.posture_split(seqs2, "expmap")
    assert split2["offset_deg"]["all"] == pytest.approx(0.0, abs=1e-4) and split2["residual_deg"]["all"] > 0.3


def test_sigma_calibration_stored_skips_the_val_pass(calibrated, bank, monkeypatch, tmp_path):
    """`--sigma-calibration stored`: only the evaluated split is predicted, the headline is the stored block,
    and nothing is written into the model folder."""
    model_dir = shutil.copytree(calibrated, tmp_path / "m")
    before = {p.name: p.read_bytes() for p in model_dir.iterdir() if p.is_file()}
    splits = []
    real = data.make_eval_batches
    monkeypatch.setattr(data, "make_eval_batches", lambda cfg, b, split, **kw: splits.append(split) or
                        real(cfg, b, split, **kw))
    out = tmp_path / "res.json"
    assert cli.main(["evaluate", "--checkpoint", str(model_dir), "--data", "BANK", "--mc-samples", "2",
                     "--mode", "online", "--window", "5,2", "--stride", "3", "--sigma-calibration", "stored",
                     "--json", str(out)]) == 0
    assert splits == ["test"]  # no val pass
    res = _no_nan(out.read_text())
    assert res["uncertainty_headline"].startswith("stored calibration (--sigma-calibration stored)")
    assert res["sigma_calibration"] == "stored" and res["sigma_scale_source"] == "stored"
    for k in ("coverage_1sigma", "nll", "ece"):
        assert res[k] == pytest.approx(res["stored"][k])
    assert {p.name: p.read_bytes() for p in model_dir.iterdir() if p.is_file()} == before


def test_precision_bfloat16_is_close_to_float32(calibrated, bank, tmp_path):
    """`--precision bfloat16` runs the bf16 matmuls (recorded in the JSON) and stays within bf16 rounding of
    float32; an unknown precision is one line, exit 2."""
    res = {}
    for prec in ("float32", "bfloat16"):
        out = tmp_path / f"{prec}.json"
        assert cli.main(["evaluate", "--checkpoint", str(calibrated), "--data", "BANK", "--mc-samples", "1",
                         "--sigma-calibration", "stored", "--precision", prec, "--json", str(out)]) == 0
        res[prec] = _no_nan(out.read_text())
    assert res["bfloat16"]["precision"] == "bfloat16" and res["float32"]["precision"] == "float32"
    a, b = res["float32"]["mpjae_deg"]["all"], res["bfloat16"]["mpjae_deg"]["all"]
    assert a != b and b == pytest.approx(a, rel=2e-2)
    assert loading.load_model(calibrated, precision="bfloat16").config.model.matmul_dtype == "bfloat16"
    with pytest.raises(SystemExit) as e:
        cli.main(["evaluate", "--checkpoint", str(calibrated), "--data", "BANK", "--precision", "float16"])
    assert e.value.code == 2


def test_demo_plots_show_the_sigma_the_console_reports(calibrated, bank, tmp_path):
    """The demo's plots, metrics.json and console line all use the stored calibration (scale x novelty), and
    each case keeps one coverage under one name."""
    from imupose.apps import demo

    loaded = loading.load_model(calibrated)
    res, seqs = demo._evaluate(loaded, bank, mode="offline", mc=1, seed=0, perturb="noise", out=tmp_path / "p")
    cov, sig, what = demo._stored_coverage(res)
    ref = evaluate.stored_metrics(seqs, loaded)
    assert cov == res["coverage_1sigma"] == pytest.approx(ref["coverage_1sigma"])
    assert res["plot_sigma"]["coverage_1sigma"] == pytest.approx(cov)  # the plotted sigma is the reported one
    assert "novelty" in res["plot_sigma"]["what"] and "1.70" in res["plot_sigma"]["what"] and "novelty" in what
    assert sig == pytest.approx(ref["sigma_mean_deg"])
    assert not {"stored", "stored_calibration", "unscaled", "novelty"} & set(res)
    for png in ("reliability", "sigma_bands", "sigma_vs_error", "per_joint_error"):
        assert (tmp_path / "p" / f"{png}.png").stat().st_size > 1000
    # without the novelty term the plot would show another coverage: the test can tell them apart
    err, raw = evaluate.sequence_errors(seqs)
    assert abs(float(np.mean(np.abs(err) <= 1.7 * raw)) - cov) > 1e-3
