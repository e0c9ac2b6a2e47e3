"""Evaluation plots written as PNG files (matplotlib Agg canvas, no display, no pyplot state)."""

from __future__ import annotations

import pathlib

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from imupose.core import fileio
from imupose.geometry import features, skeleton

_MAX_SCATTER = 20000


def _save(fig: Figure, path) -> pathlib.Path:
    FigureCanvasAgg(fig)
    return fileio.atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110))  # a regular file, never half a PNG


def plot_sigma_bands(t, truth, mean, sigma, joint_names, path, ylabel: str = "angle (deg)",
                     title: str | None = None) -> pathlib.Path:
    """Joint angle vs time: prediction with a +-1 sigma band and the truth (paper, Figs. 7-10).

    Args:
      t: (T,) times in seconds.
      truth, mean, sigma: (T, J) one panel per series (e.g. exp-map components in degrees).
      joint_names: J panel titles.
      path: PNG to write.
    """
    truth, mean, sigma = (np.asarray(a, np.float64) for a in (truth, mean, sigma))
    if truth.ndim != 2 or truth.shape != mean.shape or truth.shape != sigma.shape:
        raise ValueError(f"expected (T, J) truth/mean/sigma, got {truth.shape}, {mean.shape}, {sigma.shape}")
    num = truth.shape[1]
    fig = Figure(figsize=(9, 1.9 * num + 0.6), layout="constrained")
    axes = fig.subplots(num, 1, sharex=True, squeeze=False)[:, 0]
    for j, ax in enumerate(axes):
        ax.fill_between(t, mean[:, j] - sigma[:, j], mean[:, j] + sigma[:, j], color="tab:blue",
                        alpha=0.25, linewidth=0, label="±1σ")
        ax.plot(t, mean[:, j], color="tab:blue", linewidth=1.2, label="prediction")
        ax.plot(t, truth[:, j], color="black", linewidth=1.0, linestyle="--", label="truth")
        ax.set_title(joint_names[j], fontsize=9, loc="left")
        ax.set_ylabel(ylabel, fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8, ncol=3)
    axes[-1].set_xlabel("time (s)")
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_reliability(levels, observed, path, title: str = "calibration") -> pathlib.Path:
    """Reliability curve: observed vs nominal coverage of central Gaussian intervals."""
    levels, observed = np.asarray(levels), np.asarray(observed)
    fig = Figure(figsize=(4.5, 4.5), layout="constrained")
    ax = fig.subplots()
    ax.plot([0, 1], [0, 1], color="gray", linestyle="--", label="ideal")
    ax.plot(levels, observed, marker="o", markersize=3, color="tab:red", label="observed")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("nominal coverage")
    ax.set_ylabel("observed coverage")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left")
    return _save(fig, path)


def plot_sigma_vs_error(sigma, err, path, units: str = "deg", seed: int = 0) -> pathlib.Path:
    """Scatter of predicted sigma vs absolute error (subsampled), with binned means and y = x."""
    s = np.asarray(sigma, np.float64).ravel()
    e = np.abs(np.asarray(err, np.float64).ravel())
    if s.shape != e.shape:
        raise ValueError(f"sigma and err sizes differ: {s.shape} vs {e.shape}")
    if s.size > _MAX_SCATTER:
        pick = np.random.default_rng(seed).choice(s.size, _MAX_SCATTER, replace=False)
        s_plot, e_plot = s[pick], e[pick]
    else:
        s_plot, e_plot = s, e
    fig = Figure(figsize=(5, 4.5), layout="constrained")
    ax = fig.subplots()
    ax.scatter(s_plot, e_plot, s=2, alpha=0.2, color="tab:blue", rasterized=True, label="components")
    if s.size:
        edges = np.quantile(s, np.linspace(0, 1, 16))
        which = np.clip(np.searchsorted(edges, s, side="right") - 1, 0, len(edges) - 2)
        centers = [s[which == b].mean() for b in range(len(edges) - 1) if np.any(which == b)]
        means = [e[which == b].mean() for b in range(len(edges) - 1) if np.any(which == b)]
        ax.plot(centers, means, color="tab:red", marker="o", markersize=3, label="binned mean |error|")
        top = float(max(np.quantile(s, 0.995), 1e-6))
        ax.plot([0, top], [0, top * np.sqrt(2 / np.pi)], color="gray", linestyle="--",
                label="calibrated: E|e| = 0.8σ")
        ax.set_xlim(0, top)
        ax.set_ylim(0, float(max(np.quantile(e, 0.995), 1e-6)))
    ax.set_xlabel(f"predicted σ ({units})")
    ax.set_ylabel(f"|error| ({units})")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    return _save(fig, path)


def plot_per_joint_error(per_joint: dict, path, ylabel: str = "MPJAE (deg)") -> pathlib.Path:
    """Bar chart of per-joint errors ({joint name: value})."""
    names = list(per_joint)
    values = [float(per_joint[n]) for n in names]
    fig = Figure(figsize=(max(5, 0.5 * len(names) + 1.5), 4), layout="constrained")
    ax = fig.subplots()
    ax.bar(np.arange(len(names)), values, color="tab:blue")
    ax.set_xticks(np.arange(len(names)), [n.replace("_", " ") for n in names], rotation=60, ha="right",
                  fontsize=8)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path)


SIGMA_MAX_DEG = 20.0  # top of the GIF's sigma colour scale (degrees), as in `imupose view`


def animate_prediction(true_rot, mean, sigma, path, *, fps: float, output_kind: str = "expmap",
                       title: str | None = None, seconds: float = 6.0, gif_fps: float = 12.0,
                       width_px: int = 880) -> pathlib.Path:
    """GIF of the predicted skeleton overlaid on the truth at one root, predicted joints coloured by sigma.

    Both skeletons hang from the same pelvis with the true root orientation (the model predicts the
    root-relative pose) and no translation, so every difference is a joint-angle error; the 9 unpredicted
    joints take the truth's rotations in the truth and identity in the prediction, as in the model's output.
    A colour bar gives the sigma scale (rms over the 3 exp-map components, degrees, viridis 0..20).

    Args:
      true_rot: (T, 24, 3, 3) true local rotations.
      mean: (T, O) predicted targets; sigma: (T, O) calibrated sigma (radians for exp maps).
      path: .gif file to write.
      fps: frame rate of the sequence; seconds: length shown; gif_fps: GIF frame rate.
      width_px: GIF width in pixels (the height is 0.6 of it).
    """
    from matplotlib import cm, colors
    from matplotlib.animation import FuncAnimation, PillowWriter

    true_rot = np.asarray(true_rot, np.float32)
    T = true_rot.shape[0]
    step = max(1, int(round(fps / gif_fps)))
    frames = np.arange(0, min(T, int(seconds * fps)), step)
    pred = np.asarray(features.assemble_pose(np.asarray(mean, np.float32)[frames], output_kind,
                                             root=true_rot[frames, 0]))
    _, p_true = skeleton.forward_kinematics(true_rot[frames])
    _, p_pred = skeleton.forward_kinematics(pred)
    p_true = np.asarray(p_true) - np.asarray(p_true)[:, :1]
    p_pred = np.asarray(p_pred) - np.asarray(p_pred)[:, :1]
    sig = np.degrees(np.sqrt(np.mean(np.asarray(sigma)[frames].reshape(len(frames), 15, -1) ** 2, axis=-1)))
    norm = colors.Normalize(0.0, SIGMA_MAX_DEG)
    cmap = "viridis"

    dpi = 80
    fig = Figure(figsize=(width_px / dpi, 0.6 * width_px / dpi))
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.0, 0.0, 0.86, 0.92), projection="3d")
    cax = fig.add_axes((0.88, 0.15, 0.025, 0.65))
    fig.colorbar(cm.ScalarMappable(norm=norm, cmap=cmap), cax=cax, extend="max").set_label(
        "joint sigma (deg, rms of the 3 exp-map components)", fontsize=9)
    lim = max(np.abs(p_true).max(), np.abs(p_pred).max()) * 1.05
    parents = skeleton.PARENTS
    pred_idx = {j: k for k, j in enumerate(skeleton.PREDICTED_JOINTS)}
    js = list(pred_idx)

    def draw(i):
        ax.cla()
        # SMPL is Y up; matplotlib's 3D axes are Z up: plot (x, z, y).
        for pos, color, lw in ((p_true[i], "0.55", 4.0), (p_pred[i], "tab:blue", 2.0)):
            for j, pj in enumerate(parents):
                if pj >= 0:
                    ax.plot(pos[[pj, j], 0], pos[[pj, j], 2], pos[[pj, j], 1], color=color, lw=lw,
                            solid_capstyle="round")
        q = p_pred[i]
        ax.scatter(q[js, 0], q[js, 2], q[js, 1], c=sig[i, [pred_idx[j] for j in js]], cmap=cmap, norm=norm, s=40,
                   depthshade=False, edgecolors="k", linewidths=0.4)
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_zlim(-lim, lim)
        ax.set_box_aspect((1, 1, 1), zoom=1.25)
        ax.view_init(elev=12, azim=-70)
        ax.set_axis_off()
        ax.set_title(f"{title or ''}\ntruth (grey, wide) and prediction (blue) on one root, t = {frames[i] / fps:.1f} s",
                     fontsize=10)

    anim = FuncAnimation(fig, draw, frames=len(frames))
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    anim.save(path, writer=PillowWriter(fps=gif_fps), dpi=dpi)
    return path
