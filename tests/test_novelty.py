"""Input-novelty calibration: distances, the joint (s, alpha) fit, and its effect off-domain."""

import json

import numpy as np
import pytest

from imupose.inference import novelty


def _frames(n=4000, d=6, seed=0):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(d, d))
    return rng.normal(size=(n, d)) @ a.T + 3.0  # correlated, off-centre


def test_distance_is_mahalanobis_normalised_to_the_median():
    x = _frames()
    stats = novelty.fit_stats(x, shrinkage=0.0)
    d = np.asarray(novelty.distance(stats, x))
    assert np.median(d) == pytest.approx(1.0, abs=1e-3)
    # independent reference: whitened Euclidean norm
    mu, cov = x.mean(0), np.cov(x, rowvar=False)
    z = np.linalg.solve(np.linalg.cholesky(cov), (x - mu).T).T
    ref = np.linalg.norm(z, axis=1) / np.sqrt(x.shape[1])
    np.testing.assert_allclose(d, ref / np.median(ref), rtol=2e-3)
    # the mean is the least novel point; far points are far
    assert float(novelty.distance(stats, x.mean(0))) < 0.05
    assert float(novelty.distance(stats, x.mean(0) + 50 * x.std(0))) > 10


def test_constant_input_component_does_not_break_the_fit():
    x = _frames()
    x[:, 2] = 1.0  # e.g. a root sensor expressed in its own frame
    stats = novelty.fit_stats(x)
    d = np.asarray(novelty.distance(stats, x))
    assert np.all(np.isfinite(d)) and np.median(d) == pytest.approx(1.0, abs=1e-2)


def test_fit_recovers_scale_and_exponent():
    rng = np.random.default_rng(1)
    n = 20000
    d = np.exp(rng.normal(0.2, 0.4, size=n))
    sigma = rng.uniform(0.5, 2.0, size=(n, 3))
    true_s, true_alpha = 1.7, 0.8
    err = rng.normal(size=(n, 3)) * true_s * sigma * np.maximum(d, 1.0)[:, None] ** true_alpha
    s, alpha = novelty.fit_calibration(err, sigma, d)
    assert s == pytest.approx(true_s, rel=0.03)
    assert alpha == pytest.approx(true_alpha, abs=0.05)
    # no dependence on d -> alpha 0 and plain sigma scaling
    err0 = rng.normal(size=(n, 3)) * 0.5 * sigma
    s0, a0 = novelty.fit_calibration(err0, sigma, d)
    assert a0 <= 0.03 and s0 == pytest.approx(0.5, rel=0.03)


def test_coverage_objective_keeps_the_nll_exponent_and_covers_the_nominal_fraction():
    rng = np.random.default_rng(6)
    n = 20000
    d = np.exp(rng.normal(0.2, 0.4, size=n))
    sigma = rng.uniform(0.5, 2.0, size=(n, 3))
    f = np.maximum(d, 1.0)[:, None] ** 0.8
    err = rng.laplace(scale=1.0, size=(n, 3)) * sigma * f  # heavy-tailed
    s_nll, a_nll = novelty.fit_calibration(err, sigma, d, objective="nll")
    s_cov, a_cov = novelty.fit_calibration(err, sigma, d)
    assert a_cov == a_nll == pytest.approx(0.8, abs=0.06)
    fa = np.maximum(d, 1.0)[:, None] ** a_cov
    assert np.mean(np.abs(err) <= s_cov * sigma * fa) == pytest.approx(0.6827, abs=0.001)
    assert np.mean(np.abs(err) <= s_nll * sigma * fa) > 0.74
    assert novelty.scale_for_alpha(err, sigma, d, a_cov, "nll") == pytest.approx(s_nll, rel=1e-9)


def test_transfer_alpha_learns_the_off_domain_growth_the_val_split_cannot_show():
    """In-domain errors independent of d, unseen errors growing as d^1: the joint val fit says alpha 0,
    the transfer fit (s from val, alpha scored on the unseen frames) finds the growth."""
    rng = np.random.default_rng(3)
    sigma_v, sigma_u = np.full((20000, 2), 0.1), np.full((8000, 2), 0.1)
    d_v = np.exp(rng.normal(0.0, 0.2, size=20000))
    d_u = np.exp(rng.normal(0.6, 0.2, size=8000))
    err_v = rng.normal(size=sigma_v.shape) * 0.8 * sigma_v
    err_u = rng.normal(size=sigma_u.shape) * 0.8 * sigma_u * np.maximum(d_u, 1.0)[:, None]
    assert novelty.fit_calibration(err_v, sigma_v, d_v)[1] <= 0.05
    alpha = novelty.fit_transfer_alpha((err_v, sigma_v, d_v), (err_u, sigma_u, d_u))
    assert alpha > 0.7
    s = novelty.scale_for_alpha(err_v, sigma_v, d_v, alpha)
    cov = np.mean(np.abs(err_u) < s * sigma_u * np.maximum(d_u, 1.0)[:, None] ** alpha)
    assert cov == pytest.approx(0.683, abs=0.05)
    # scale_for_alpha is the s of the joint fit at its own alpha
    s_j, a_j = novelty.fit_calibration(err_u, sigma_u, d_u)
    assert novelty.scale_for_alpha(err_u, sigma_u, d_u, a_j) == pytest.approx(s_j, rel=1e-9)
    with pytest.raises(ValueError, match="do not match"):
        novelty.fit_transfer_alpha((err_v, sigma_v, d_v), (err_u, sigma_u, d_u[:-1]))


def test_calibrate_with_a_fixed_alpha_fits_only_the_scale():
    x = _frames()
    rng = np.random.default_rng(4)
    err, sigma = rng.normal(size=(len(x), 2)) * 0.3, np.ones((len(x), 2))
    s, nov = novelty.calibrate(x, err, sigma, alpha=0.7)
    assert float(nov.alpha) == pytest.approx(0.7)
    assert s == pytest.approx(novelty.scale_for_alpha(err, sigma, np.asarray(novelty.distance(nov, x)), 0.7))
    assert s < novelty.calibrate(x, err, sigma, alpha=0.0)[0]  # a growing factor needs a smaller scale


def test_novelty_term_restores_coverage_on_shifted_inputs():
    """Error that grows with the input's distance: in-domain fit, coverage held on shifted inputs."""
    rng = np.random.default_rng(2)
    x_in = _frames(8000, seed=3)
    stats = novelty.fit_stats(x_in)
    x_out = x_in[:4000] + 1.5 * x_in.std(0)  # shifted inputs (unseen motion)

    def errs(x):
        f = np.maximum(np.asarray(novelty.distance(stats, x)), 1.0) ** 1.0
        sigma = np.full((len(x), 2), 0.1)
        return rng.normal(size=sigma.shape) * sigma * f[:, None], sigma

    e_in, s_in = errs(x_in)
    s, nov = novelty.calibrate(x_in, e_in, s_in)
    assert 0.5 < float(nov.alpha) < 1.5
    e_out, s_out = errs(x_out)
    plain = np.mean(np.abs(e_out) < novelty.fit_calibration(e_in, s_in, np.ones(len(e_in)))[0] * s_out)
    f_out = np.asarray(novelty.factor(nov, x_out))[:, None]
    with_novelty = np.mean(np.abs(e_out) < s * s_out * f_out)
    assert plain < 0.5 and with_novelty == pytest.approx(0.683, abs=0.05)


def test_dict_round_trip_and_validation():
    _, nov = novelty.calibrate(_frames(), np.ones((4000, 1)), np.ones((4000, 1)))
    back = novelty.InputNovelty.from_dict(json.loads(json.dumps(nov.to_dict())))
    x = _frames(10, seed=5)
    np.testing.assert_allclose(np.asarray(novelty.factor(back, x)), np.asarray(novelty.factor(nov, x)), rtol=1e-5)
    bad = nov.to_dict()
    bad["precision"] = bad["precision"][:-1]
    with pytest.raises(ValueError, match="do not match"):
        novelty.InputNovelty.from_dict(bad)
    with pytest.raises(ValueError, match="N > D"):
        novelty.fit_stats(np.zeros((3, 6)))
