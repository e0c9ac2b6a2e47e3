"""The weights shipped in imupose/weights/: load by name, carry a model card and licence, predict sanely."""

import json
import pathlib

import jax
import numpy as np
import pytest

from imupose.data import bank as bank_lib
from imupose.training import checkpoint
from imupose.inference import loading
from imupose.core import configs
from imupose.data import pipeline as data
from imupose.inference import mc_dropout as infer
from imupose.simulation import synth

SHIPPED = checkpoint.available_models()
pytestmark = pytest.mark.skipif(not SHIPPED, reason="no weights shipped in imupose/weights/")


@pytest.mark.parametrize("name", SHIPPED)
def test_card_states_licence_data_and_measured_metrics(name):
    d = checkpoint.WEIGHTS_DIR / name
    card = (d / "README.md").read_text()
    assert "CC BY-NC 4.0" in card and "non-commercial" in card
    assert "Bandai Namco Research Motiondataset" in card and "arXiv:2306.08861" in card
    assert "TODO" not in card, "the model card stub was never filled in"
    metrics = json.loads((d / "test_metrics.json").read_text())
    mpjae = metrics["test_offline_mc"]["mpjae_deg"]
    assert all(np.isfinite(mpjae[g]) and mpjae[g] > 0 for g in ("distal", "tracking", "other"))
    assert f"{mpjae['distal']:.2f}" in card, "the card must show the measured numbers"
    assert max(abs(v) for v in metrics["fp16_minus_fp32_dropout_off_deg"].values()) <= 0.1
    assert (d / "params.npz").stat().st_size < 20e6, "shipped weight files stay small"


@pytest.mark.parametrize("name", SHIPPED)
def test_targets_page_quotes_the_shipped_numbers(name):
    """docs/model_quality.md (linked from every card) states each shipped model's ds2 test MPJAE: replacing the
    weights without updating that page fails here."""
    page = pathlib.Path(__file__).resolve().parents[1] / "docs" / "model_quality.md"
    assert "docs/model_quality.md" in (checkpoint.WEIGHTS_DIR / name / "README.md").read_text()
    metrics = json.loads((checkpoint.WEIGHTS_DIR / name / "test_metrics.json").read_text())
    ds2 = metrics["test_offline_mc_per_set"]["dataset-2"]["mpjae_deg"]
    text = page.read_text()
    for g in ("distal", "tracking", "other"):
        assert f"{ds2[g]:.2f}" in text, f"{name} ds2 test {g} {ds2[g]:.2f} is not on {page.name}"


@pytest.mark.slow
@pytest.mark.parametrize("name", SHIPPED)
def test_loads_by_name_and_predicts_finite_pose_and_sigma(name):
    loaded = loading.load_model(name)
    assert loaded.meta["sigma_scale"] > 0 and loaded.meta["sigma_scale"] != 1.0, "scale fitted and stored"
    cfg = loaded.config
    motion = synth.generate(0, "walk", 2.0, cfg.data.fps)
    bank = bank_lib.MemoryBank([motion], split=(0, 0, 100), seed=0)
    batch, _ = next(iter(data.make_eval_batches(cfg, bank, "test")))
    pred = infer.predict_offline(loaded, batch.x, batch.mask, key=jax.random.key(0), num_samples=4)
    mean, sigma = np.asarray(pred.mean), np.asarray(pred.sigma)
    assert mean.shape[-1] == cfg.model.output_dim and np.all(np.isfinite(mean))
    assert np.all(np.isfinite(sigma)) and np.all(sigma > 0)
    # The stored calibration has the input-novelty term; it reports a distance per frame and only widens.
    nov = loaded.meta["novelty"]
    assert nov is not None and nov.mean.shape == (cfg.model.input_dim,) and 0 < float(nov.alpha) < 3
    d = np.asarray(pred.input_distance)
    assert d.shape == batch.mask.shape and np.all(np.isfinite(d)) and np.all(d >= 0)
    g = loaded.meta.get("joint_scales")
    g = 1.0 if g is None else np.repeat(np.asarray(g), cfg.model.output_dim // 15)
    ratio = sigma / (loaded.meta["sigma_scale"] * g * np.asarray(pred.sigma_unscaled))
    assert np.all(ratio >= 1 - 1e-5)
    cal_file = checkpoint.WEIGHTS_DIR / name / "calibration_metrics.json"
    metrics = json.loads((checkpoint.WEIGHTS_DIR / name / "test_metrics.json").read_text())["test_offline_mc"]
    coverage = metrics["novelty"]["coverage_1sigma"]
    if cal_file.is_file():
        # Issue 32: calibrated for new people (CMU subjects kept out of training), measured leave-one-person-out;
        # wider on the people the model knows (the ds2 test clips), within the in-domain band.
        rec = json.loads(cal_file.read_text())
        held, ind = rec["held_out_leave_one_person_out"]["pooled"], rec["in_domain_ds2_test"]
        assert rec["calibration"]["scale"] == pytest.approx(loaded.meta["sigma_scale"])
        np.testing.assert_allclose(rec["calibration"]["joint_scales"], loaded.meta["joint_scales"])
        assert held["coverage_1sigma"] >= 0.60 and held["worst_joint_coverage"] >= 0.55
        assert 0.65 <= ind["coverage_1sigma"] <= 0.85 and ind["coverage_2sigma"] >= 0.90
    elif metrics.get("sigma_scale_objective", "nll") == "coverage":
        # The scale fitted for the nominal 1-sigma coverage on val: the test split lands in issue 18's band.
        assert 0.65 <= coverage <= 0.71, "in-domain calibration kept"
    else:
        # Gaussian-NLL scales (models calibrated before session 9) over-cover: the errors are heavier-tailed than
        # a Gaussian, and the cross-content exponent (experiments 6d, 6x) widens sigma on seen motion too.
        assert 0.653 <= coverage <= 0.75, "in-domain calibration kept"


def test_paper6_is_the_default_for_predict_and_demo():
    assert "paper6" in SHIPPED
    assert configs.get_config("paper6").data.input_kind == loading.load_model("paper6").config.data.input_kind
