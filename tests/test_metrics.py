"""Hand-computed cases for the accuracy and calibration metrics."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from imupose.evaluation import metrics
from imupose.geometry import skeleton


def _rand_rot(rng, shape):
    n = int(np.prod(shape))
    return Rotation.random(n, random_state=rng).as_matrix().reshape(shape + (3, 3)).astype(np.float32)


def _axis_rot(deg, shape, axis=(1.0, 2.0, -0.5)):
    v = np.asarray(axis) / np.linalg.norm(axis) * np.radians(deg)
    R = Rotation.from_rotvec(v).as_matrix().astype(np.float32)
    return np.broadcast_to(R, shape + (3, 3))


def test_known_10_degree_error_gives_10():
    rng = np.random.default_rng(0)
    true = _rand_rot(rng, (2, 5, 15))
    pred = np.einsum("...ij,...jk->...ik", true, _axis_rot(10.0, (2, 5, 15)))
    out = metrics.mpjae(pred, true)
    for g in ("distal", "tracking", "other", "all"):
        assert out[g] == pytest.approx(10.0, abs=2e-2)
    assert set(out["per_joint"]) == {skeleton.JOINT_NAMES[j] for j in skeleton.PREDICTED_JOINTS}
    assert metrics.geodesic_deg(pred, true) == pytest.approx(np.full((2, 5, 15), 10.0), abs=2e-2)


def test_mpjae_groups_and_mask():
    true = np.broadcast_to(np.eye(3, dtype=np.float32), (1, 4, 15, 3, 3)).copy()
    pred = true.copy()
    pos = skeleton.group_positions()
    pred[..., list(pos["distal"]), :, :] = _axis_rot(20.0, (1, 4, 4))
    pred[:, 3] = _axis_rot(90.0, (15,))  # padded frame: must not count
    mask = np.array([[1, 1, 1, 0]], np.float32)
    out = metrics.mpjae(pred, true, mask)
    assert out["distal"] == pytest.approx(20.0, abs=2e-2)
    assert out["tracking"] == pytest.approx(0.0, abs=2e-2)
    assert out["other"] == pytest.approx(0.0, abs=2e-2)
    assert out["all"] == pytest.approx(20.0 * 4 / 15, abs=2e-2)
    assert out["per_joint"]["left_hip"] == pytest.approx(20.0, abs=2e-2)


def test_component_error_degrees():
    true = np.zeros((3, 15, 3))
    pred = true.copy()
    pred[..., 0] = 0.1  # one component off by 0.1 rad: mean over 3 components
    out = metrics.mpjae_component_deg(pred, true)
    assert out["all"] == pytest.approx(np.degrees(0.1) / 3, rel=1e-6)


def test_global_angle_and_sip():
    true = np.broadcast_to(np.eye(3, dtype=np.float32), (2, 24, 3, 3)).copy()
    pred = true.copy()
    pred[:, 1] = _axis_rot(10.0, (2,))  # left hip: hip, knee, ankle, foot turn globally
    pred[:, 7] = _axis_rot(50.0, (2,))  # unpredicted (ankle): ignored, as in TransPose
    out = metrics.global_angle_deg(pred, true)
    assert out["global_angle"] == pytest.approx(4 * 10.0 / 24, abs=1e-2)
    assert out["sip"] == pytest.approx(10.0 / 4, abs=1e-2)


def test_jerk_of_cubic():
    fps = 10.0
    t = np.arange(12) / fps
    angles = np.stack([t**3, -2 * t**3], axis=-1)  # third derivatives 6 and -12 rad/s^3
    assert metrics.jerk(angles, fps) == pytest.approx(np.degrees(9.0), rel=1e-6)
    mask = np.ones(12)
    mask[-1] = 0
    noisy = angles.copy()
    noisy[-1] += 100.0  # in a padded frame
    assert metrics.jerk(noisy, fps, mask) == pytest.approx(np.degrees(9.0), rel=1e-6)


@pytest.fixture(scope="module")
def calibrated():
    rng = np.random.default_rng(1)
    sigma = rng.uniform(0.05, 0.5, size=(400, 250))
    err = rng.normal(size=sigma.shape) * sigma
    return err, sigma


def test_coverage_calibrated(calibrated):
    err, sigma = calibrated
    assert metrics.coverage(err, sigma, 1.0) == pytest.approx(0.683, abs=0.01)
    assert metrics.coverage(err, sigma, 2.0) == pytest.approx(0.954, abs=0.01)
    assert metrics.ece(err, sigma) < 0.01
    assert metrics.ece(err, 2 * sigma) > 0.1
    assert metrics.spearman(sigma, np.abs(err)) > 0.2


def test_nll_standard_normal(calibrated):
    err, sigma = calibrated
    z = err / sigma
    assert metrics.gaussian_nll(z, np.ones_like(z)) == pytest.approx(0.5 * np.log(2 * np.pi) + 0.5, abs=0.01)


@pytest.mark.parametrize("objective", ["coverage", "nll"])
def test_fit_sigma_scale_recovers_miscalibration(calibrated, objective):
    err, sigma = calibrated
    s = metrics.fit_sigma_scale(1.7 * err, sigma, objective=objective)
    assert s == pytest.approx(1.7, abs=0.01)  # Gaussian errors: both objectives find the same scale
    assert metrics.coverage(1.7 * err, s * sigma) == pytest.approx(0.683, abs=0.01)
    if objective == "nll":  # s minimises the NLL: nudging it either way is worse.
        nll = [metrics.gaussian_nll(1.7 * err, f * s * sigma) for f in (0.97, 1.0, 1.03)]
        assert nll[1] < nll[0] and nll[1] < nll[2]


def test_coverage_objective_holds_the_nominal_coverage_under_heavy_tails():
    """Laplace errors with sigma = their std: the NLL scale is 1 and covers 1 - exp(-sqrt 2) = 0.757 at 1 sigma;
    the coverage scale covers the nominal 0.683 (and is smaller)."""
    rng = np.random.default_rng(5)
    sigma = rng.uniform(0.05, 0.5, size=(400, 250))
    err = rng.laplace(scale=1 / np.sqrt(2), size=sigma.shape) * sigma
    s_nll = metrics.fit_sigma_scale(err, sigma, objective="nll")
    s_cov = metrics.fit_sigma_scale(err, sigma)
    assert s_nll == pytest.approx(1.0, abs=0.01)
    assert metrics.coverage(err, s_nll * sigma) == pytest.approx(1 - np.exp(-np.sqrt(2)), abs=0.005)
    assert metrics.coverage(err, s_cov * sigma) == pytest.approx(0.6827, abs=0.001)
    assert s_cov < 0.9 * s_nll
    with pytest.raises(ValueError, match="objective"):
        metrics.fit_sigma_scale(err, sigma, objective="median")


def test_masked_entries_ignored():
    err = np.array([[0.1, 0.1], [50.0, 50.0]])
    sigma = np.ones_like(err)
    mask = np.array([1.0, 0.0])
    assert metrics.coverage(err, sigma, 1.0, mask) == 1.0
    assert metrics.fit_sigma_scale(err, sigma, mask) == pytest.approx(0.1)


def test_spearman_monotone_and_ause():
    rng = np.random.default_rng(2)
    e = rng.uniform(0, 1, size=(50, 8))
    assert metrics.spearman(np.exp(3 * e), e) == pytest.approx(1.0)
    assert metrics.ause(2 * e + 1, e) == pytest.approx(0.0, abs=1e-12)
    assert metrics.ause(rng.uniform(size=e.shape), e) > 0.05
    frac, by_sigma, oracle = metrics.sparsification_curves(e, e)
    assert by_sigma[0] == pytest.approx(e.mean()) and np.all(np.diff(oracle) <= 1e-12)
