"""The plot functions write non-empty PNG files."""

import numpy as np
import pytest

from imupose.evaluation import plots as viz


def _is_png(path):
    data = path.read_bytes()
    return len(data) > 1000 and data[:8] == b"\x89PNG\r\n\x1a\n"


def test_plots_written(tmp_path):
    rng = np.random.default_rng(0)
    t = np.arange(120) / 60.0
    truth = np.stack([20 * np.sin(2 * t), 10 * np.cos(3 * t)], axis=1)
    mean = truth + rng.normal(size=truth.shape)
    sigma = np.full_like(truth, 2.0)
    paths = [
        viz.plot_sigma_bands(t, truth, mean, sigma, ["left knee x", "left knee y"], tmp_path / "bands.png"),
        viz.plot_reliability(np.linspace(0.05, 0.95, 19), np.linspace(0.04, 0.9, 19), tmp_path / "rel.png"),
        viz.plot_sigma_vs_error(sigma.ravel(), (mean - truth).ravel(), tmp_path / "sub" / "scatter.png"),
        viz.plot_per_joint_error({"left_hip": 10.0, "head": 4.0}, tmp_path / "joints.png"),
    ]
    for p in paths:
        assert _is_png(p), p


def test_bad_shapes(tmp_path):
    with pytest.raises(ValueError, match="T, J"):
        viz.plot_sigma_bands(np.arange(3), np.zeros(3), np.zeros(3), np.zeros(3), ["a"], tmp_path / "x.png")
