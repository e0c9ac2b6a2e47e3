"""The data glue: bank -> virtual IMUs -> batches."""

import jax
import numpy as np
import pytest

from imupose.data import bank, pipeline as data
from imupose.core import configs
from imupose.simulation import synth


@pytest.fixture(scope="module")
def small_bank():
    motions = synth.generate_set(3, 10, 2.0, 60.0)
    return bank.MemoryBank(motions, seed=0)


def test_train_batches_have_model_shapes(small_bank):
    cfg = configs.get_config("tiny")
    src = data.DataSource(cfg, small_bank)
    raw = next(iter(src.train_epoch(0)))
    b = src.make_batch(jax.random.key(0), raw, augment=True)
    B, T = cfg.train.batch_size, cfg.data.window
    assert b.x.shape == (B, T, cfg.model.input_dim)
    assert b.y.shape == (B, T, cfg.model.output_dim)
    assert b.mask.shape == (B, T) and b.aux.shape == (B, T, 0)
    assert np.all(np.isfinite(b.x))


@pytest.mark.slow
def test_padded_frames_are_zero(small_bank):
    cfg = configs.get_config("tiny", ["data.window=300"])
    src = data.DataSource(cfg, small_bank)
    raw = next(iter(src.train_epoch(0)))
    b = src.make_batch(jax.random.key(0), raw, augment=False)
    pad = np.asarray(b.mask) == 0
    assert pad.any(), "2 s clips in 300-frame windows must be padded"
    assert np.all(np.asarray(b.x)[pad] == 0) and np.all(np.asarray(b.y)[pad] == 0)


def _first_batch(bank, overrides, *augment):
    """The first training batch of the tiny config with `overrides`, made once per `augment` flag (key 0)."""
    src = data.DataSource(configs.get_config("tiny", overrides), bank)
    raw = next(iter(src.train_epoch(0)))
    return [src.make_batch(jax.random.key(0), raw, augment=a) for a in augment]


@pytest.mark.slow
def test_sensor_augmentation_changes_inputs_not_targets(small_bank):
    clean, noisy, again = _first_batch(small_bank, ["data.augment.noise_deg=3"], False, True, True)
    assert not np.allclose(clean.x, noisy.x)
    np.testing.assert_array_equal(noisy.x, again.x)  # seeded
    np.testing.assert_array_equal(clean.y, noisy.y)


@pytest.mark.slow
def test_time_warp_changes_targets_and_masks_frames_past_the_clip(small_bank):
    plain, warped = _first_batch(small_bank, ["data.augment.time_warp=0.3"], False, True)
    assert warped.y.shape == plain.y.shape
    assert not np.allclose(np.asarray(warped.y), np.asarray(plain.y)), "warping must change the motion"
    assert np.all(np.asarray(warped.mask) <= np.asarray(plain.mask)), "warping never adds valid frames"
    pad = np.asarray(warped.mask) == 0
    assert np.all(np.asarray(warped.y)[pad] == 0)


@pytest.mark.slow
def test_rate_config_has_aux_targets(small_bank):
    cfg = configs.get_config("tiny", ["data.input_kind=pitchroll3", "data.use_rate=true"])
    src = data.DataSource(cfg, small_bank)
    b = src.make_batch(jax.random.key(0), next(iter(src.train_epoch(0))), augment=False)
    assert b.aux.shape[-1] == 15 == cfg.model.aux_dim


@pytest.mark.slow
def test_eval_batches_cover_the_split_once(small_bank):
    cfg = configs.get_config("tiny")
    pairs = list(data.make_eval_batches(cfg, small_bank, "test", batch_size=2))
    seen = sorted(i for _, ev in pairs for i in ev.indices)
    assert seen == sorted(small_bank.split("test"))
    for b, ev in pairs:
        np.testing.assert_array_equal(np.asarray(b.mask), ev.mask)
    assert len({b.x.shape for b, _ in pairs}) <= 2, "bucketed shapes"


@pytest.mark.slow
def test_eval_resampling_changes_length(small_bank):
    cfg = configs.get_config("tiny")
    (b60, ev60), *_ = data.make_eval_batches(cfg, small_bank, "test", batch_size=1)
    (b15, ev15), *_ = data.make_eval_batches(cfg, small_bank, "test", batch_size=1, fps=15.0)
    assert ev15.mask.sum() == pytest.approx((ev60.mask.sum() - 1) / 4 + 1, abs=1)


@pytest.mark.slow
def test_magnetic_perturbation_spares_pitchroll3(small_bank):
    """Heading errors move paper6 inputs; pitchroll3 only through the pelvis' small tilt (eq. 1)."""

    def change(kind):
        cfg = configs.get_config("tiny", [f"data.input_kind={kind}"])
        (clean, _), *_ = data.make_eval_batches(cfg, small_bank, "test", batch_size=1)
        (mag, _), *_ = data.make_eval_batches(cfg, small_bank, "test", batch_size=1, perturb="magnetic")
        return float(np.mean(np.abs(np.asarray(clean.x) - np.asarray(mag.x))))

    p6, pr3 = change("paper6"), change("pitchroll3")
    assert p6 > 0.02, (p6, pr3)
    assert pr3 < 0.2 * p6, (p6, pr3)


def test_bank_fps_mismatch_is_a_clear_error(tmp_path, small_bank, monkeypatch):
    cfg = configs.get_config("tiny", ["data.fps=30"])
    monkeypatch.setattr(data, "open_bank", lambda p: small_bank)
    with pytest.raises(ValueError, match="fps"):
        data.make_source(cfg, str(tmp_path))


def test_missing_bank_names_the_path(tmp_path):
    with pytest.raises(ValueError, match="no such motion bank"):
        data.make_source(configs.get_config("tiny"), str(tmp_path / "nope"))
