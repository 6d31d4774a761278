"""Evaluation plots (matplotlib, Agg backend): paper Fig. 6, Fig. 7 and Fig. 11.

Every function draws one figure, saves it as PNG atomically (``fourdrvo.io.atomic_write``) and
returns the path. Nothing is shown on screen.
"""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Dict, Mapping, Optional, Sequence, Union

import numpy as np

import matplotlib

matplotlib.use("Agg")  # headless: evaluation runs on servers and in CI
import matplotlib.pyplot as plt  # noqa: E402

from fourdrvo.eval.metrics import RelativeErrors  # noqa: E402
from fourdrvo.geometry import as_poses  # noqa: E402
from fourdrvo.io import atomic_write  # noqa: E402

PathLike = Union[str, os.PathLike]


def save_figure(fig, path: PathLike, dpi: int = 120) -> Path:
    """Save ``fig`` to ``path`` (PNG) atomically and close it."""
    try:
        return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format="png"))
    finally:
        plt.close(fig)


def method_styles(names) -> Dict[str, Dict[str, object]]:
    """A distinct (color, linestyle) per method: matplotlib's default cycle repeats after 10
    colours, and a result table easily has more methods than that (models, variants, baselines)."""
    names = list(names)
    cmap = plt.get_cmap("tab10" if len(names) <= 10 else "tab20")
    dashes = ["-", "--", "-.", ":"]
    return {n: {"color": cmap(i % cmap.N), "linestyle": dashes[(i // cmap.N) % len(dashes)]}
            for i, n in enumerate(names)}


# Width of the trajectory axes; their height follows the path's extent at equal scale.
TRAJECTORY_AXES_WIDTH_IN = 7.0
# Box aspect limits (height / width): a straight drive would otherwise make a plot one line high
# (or, driving sideways, one line wide); beyond these the extra room is empty at equal scale.
TRAJECTORY_ASPECT_RANGE = (0.2, 3.0)
CONFIDENCE_CMAP = "viridis"  # perceptually uniform: equal steps of confidence look equal


def trajectory_figure(gt, preds: Mapping[str, np.ndarray], title: str = ""):
    """The Fig.-6 figure (see :func:`plot_trajectories_xy`); returns the matplotlib figure.

    x and y have the same scale, and the axes box has the shape of the paths' extent (height /
    width within :data:`TRAJECTORY_ASPECT_RANGE`), so a long, narrow drive fills the plot instead
    of a thin line in a square of empty space. The legend sits outside the box, on the right.
    """
    G = as_poses(gt, "gt")
    paths = {name: as_poses(P, f"preds[{name!r}]") for name, P in preds.items()}
    xy = np.concatenate([G[:, :2, 3]] + [P[:, :2, 3] for P in paths.values()])
    pad = 0.05 * np.ptp(xy, axis=0) + 0.5  # m; a margin on each axis for the line width and the start marker
    (x0, y0), (x1, y1) = xy.min(0) - pad, xy.max(0) + pad
    lo, hi = TRAJECTORY_ASPECT_RANGE
    aspect = min(max((y1 - y0) / (x1 - x0), lo), hi)
    w = TRAJECTORY_AXES_WIDTH_IN if aspect <= 1.0 else TRAJECTORY_AXES_WIDTH_IN / aspect
    fig = plt.figure(figsize=(w + 2.5, w * aspect + 1.0))
    ax = fig.add_axes((0.8 / (w + 2.5), 0.7 / (w * aspect + 1.0), w / (w + 2.5), w * aspect / (w * aspect + 1.0)))
    # drawn last-on-top (zorder) so a good estimate cannot hide the reference
    ax.plot(G[:, 0, 3], G[:, 1, 3], "k--", lw=2, label="ground truth", zorder=5)
    styles = method_styles(paths)
    for name, P in paths.items():
        ax.plot(P[:, 0, 3], P[:, 1, 3], lw=1.5, label=name, **styles[name])
    ax.plot(G[0, 0, 3], G[0, 1, 3], "ko", ms=5)
    ax.margins(0.05)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    # equal scale; the limits (not the box) give way to keep it, the box already has the data's shape
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, borderaxespad=0.0)
    if title:
        ax.set_title(title)
    return fig


def plot_trajectories_xy(gt, preds: Mapping[str, np.ndarray], path: PathLike, title: str = "") -> Path:
    """Fig. 6: x-y projection of the ground truth and of each method's trajectory.

    Args:
        gt: ``[n, 4, 4]`` ground-truth absolute poses (radar frame of the first scan: x forward,
            y left), drawn black dashed.
        preds: method name -> ``[n, 4, 4]`` predicted absolute poses.
        path: output PNG.
    """
    return save_figure(trajectory_figure(gt, preds, title), path)


def errors_vs_length_figure(results: Mapping[str, RelativeErrors], title: str = ""):
    """The Fig.-7 figure (see :func:`plot_errors_vs_length`); returns the matplotlib figure.

    Only lengths with segments are drawn. When no method has any (every sequence is shorter than
    the shortest length), the figure says so in place of two empty frames.
    """
    fig, (at, ar) = plt.subplots(1, 2, figsize=(10, 4))
    styles = method_styles(results)
    drawn = 0
    for name, res in results.items():
        Ls = [L for L in sorted(res.per_length) if res.per_length[L][2] > 0]
        drawn += len(Ls)
        t = [res.per_length[L][0] * 100.0 for L in Ls]
        r = [res.per_length[L][1] for L in Ls]
        at.plot(Ls, t, marker="o", label=name, **styles[name])
        ar.plot(Ls, r, marker="o", label=name, **styles[name])
    at.set_xlabel("path length [m]")
    at.set_ylabel("translation error [%]")
    ar.set_xlabel("path length [m]")
    ar.set_ylabel("rotation error [deg/m]")
    for a in (at, ar):
        a.grid(True, alpha=0.3)
    if drawn:
        for a in (at, ar):
            a.legend(fontsize=8)
    else:
        lengths = next(iter(results.values())).lengths if results else ()
        shortest = f"{min(lengths):g} m" if lengths else "the shortest segment length"
        for a in (at, ar):
            a.set_xticks([])
            a.set_yticks([])
            a.text(0.5, 0.5, f"no segment: every sequence is\nshorter than {shortest}",
                   ha="center", va="center", transform=a.transAxes, fontsize=11)
    if title:
        fig.suptitle(title)
    return fig


def plot_errors_vs_length(results: Mapping[str, RelativeErrors], path: PathLike, title: str = "") -> Path:
    """Fig. 7: average translational (%) and rotational (deg/m) error per segment length.

    Args:
        results: method name -> :class:`RelativeErrors` whose ``per_length`` holds the segment
            means (use :func:`fourdrvo.eval.metrics.pooled_relative_errors` to pool a test set).
    """
    return save_figure(errors_vs_length_figure(results, title), path)


def plot_confidence_overlay(image, uv, confidence, path: PathLike, depth=None, title: str = "",
                            point_size: float = 18.0) -> Path:
    """Fig. 11: radar points projected on the image, coloured by the model's point confidence.

    Args:
        image: ``[H, W, 3]`` (uint8 0-255 or float 0-1) or ``[H, W]`` grey image.
        uv: ``[N, 2]`` pixel coordinates (x right, y down), e.g. from
            :func:`fourdrvo.geometry.project_points`.
        confidence: ``[N]`` values in [0, 1].
        depth: optional ``[N]`` camera depth; points with depth <= 0 are not drawn.
    """
    img = np.asarray(image)
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (3, 4)):
        raise ValueError(f"image: expected [H, W] or [H, W, 3], got {img.shape}")
    uv = np.asarray(uv, dtype=np.float64)
    c = np.asarray(confidence, dtype=np.float64).reshape(-1)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"uv: expected [N, 2], got {uv.shape}")
    if c.shape[0] != uv.shape[0]:
        raise ValueError(f"confidence: expected {uv.shape[0]} values (one per point), got {c.shape[0]}")
    keep = np.isfinite(uv).all(1) & np.isfinite(c)
    if depth is not None:
        d = np.asarray(depth, dtype=np.float64).reshape(-1)
        if d.shape[0] != uv.shape[0]:
            raise ValueError(f"depth: expected {uv.shape[0]} values, got {d.shape[0]}")
        keep &= d > 0
    H, W = img.shape[:2]
    keep &= (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    fig, ax = plt.subplots(figsize=(10, 10 * H / max(W, 1)))
    ax.imshow(img if img.ndim == 3 else img, cmap=None if img.ndim == 3 else "gray")
    sc = ax.scatter(uv[keep, 0], uv[keep, 1], c=c[keep], cmap=CONFIDENCE_CMAP, vmin=0.0, vmax=1.0, s=point_size,
                    edgecolors="k", linewidths=0.3)
    fig.colorbar(sc, ax=ax, fraction=0.03, pad=0.01, label="point confidence")
    ax.set_xlim(0, W)
    ax.set_ylim(H, 0)
    ax.axis("off")
    if title:
        ax.set_title(title)
    return save_figure(fig, path)


# The columns of a training log (fourdrvo.train.state.LOG_COLUMNS) each curve panel draws.
TRAINING_CURVES = (("training loss", ("train_loss",)),
                   ("loss terms (train and validation)", ("train_L_t", "val_L_t", "train_L_e", "val_L_e")),
                   ("validation drift", ("val_t_rel", "val_r_rel", "val_score")),
                   ("validation by motion (turn gain, step gain: 1 = right)",
                    ("val_turn_gain", "val_step_gain", "val_rae_still", "val_yaw_bias")),
                   ("learning rate", ("lr",)))


def training_curves_figure(rows: Sequence[Mapping[str, object]], title: str = ""):
    """Loss and validation curves over the epochs of a training log (rows of ``log.jsonl``: one
    mapping per epoch with an ``epoch`` key and any of the :data:`TRAINING_CURVES` columns). A
    column missing from a row (an epoch without validation under ``val_every``) or not finite is
    a gap in its curve; the best epoch (lowest ``val_score``) is marked. ValueError for no rows."""
    rows = list(rows)
    if not rows:
        raise ValueError("training log: no epoch rows to plot")
    epochs = np.array([float(r["epoch"]) for r in rows])

    def column(key):
        vals = []
        for r in rows:
            v = r.get(key)
            vals.append(float(v) if isinstance(v, (int, float)) and math.isfinite(v) else np.nan)
        return np.array(vals)

    fig, axes = plt.subplots(2, 3, figsize=(15, 7), sharex=True)
    scores = column("val_score")
    best = int(np.nanargmin(scores)) if np.isfinite(scores).any() else None
    for ax, (label, keys) in zip(axes.ravel(), TRAINING_CURVES):
        for key in keys:
            y = column(key)
            if np.isfinite(y).any():
                ax.plot(epochs, y, marker=".", label=key)
        if best is not None:
            ax.axvline(epochs[best], color="0.6", linestyle=":", label=f"best epoch {epochs[best]:g}")
        if keys == ("lr",) and np.nanmin(column("lr")) > 0:
            ax.set_yscale("log")
        ax.set_title(label)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    for col, ax in enumerate(axes[1]):
        if axes.shape[1] + col >= len(TRAINING_CURVES):     # unused: the panel above gets the axis
            ax.set_visible(False)
            ax = axes[0][col]
            ax.xaxis.set_tick_params(labelbottom=True)
        ax.set_xlabel("epoch")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_training_curves(rows: Sequence[Mapping[str, object]], path: PathLike, title: str = "") -> Path:
    """:func:`training_curves_figure` saved to ``path`` (PNG, atomically)."""
    return save_figure(training_curves_figure(rows, title), path)
