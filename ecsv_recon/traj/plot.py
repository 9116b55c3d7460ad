"""Trajectory figure like the paper's (Fig. traj_comparison): xz top view, x/y/z over time, APE.

Each estimate is aligned to the ground truth (see :func:`ecsv_recon.traj.evaluate.evaluate`)
before plotting; several estimates (ours and the baseline) share one figure.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import OutputError
from ..io.atomic import atomic_path
from .evaluate import TrajectoryReport, evaluate
from .io import Trajectory

_COLORS = ("tab:blue", "tab:red", "tab:green", "tab:orange", "tab:purple", "tab:brown")


def plot_trajectories(
    path: str | Path,
    gt: Trajectory,
    estimates: dict[str, Trajectory],
    *,
    align: str = "se3",
    reports: dict[str, TrajectoryReport] | None = None,
    title: str | None = None,
    dpi: int = 120,
) -> Path:
    """Write a figure (format from ``path``'s suffix, :func:`figure_format`): left the
    xz-plane (top view, x right, z forward), right x, y, z over time, and the APE (m) of each
    estimate over time.

    ``estimates``: label -> trajectory; each is evaluated against ``gt`` with ``align``
    unless ``reports`` already holds its :class:`TrajectoryReport`. Written atomically.
    """
    fmt = figure_format(path)  # before any work
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.gridspec import GridSpec

    reports = dict(reports or {})
    for label, est in estimates.items():
        if label not in reports:
            reports[label] = evaluate(est, gt, align=align)

    gv = gt.subset(gt.valid)
    t0 = gv.timestamps[0] if len(gv) else 0.0
    tu = "s" if gt.timed else "frame"
    fig = plt.figure(figsize=(13, 7.5), constrained_layout=True)
    gs = GridSpec(4, 2, figure=fig, width_ratios=[1.15, 1.0])
    ax_xz = fig.add_subplot(gs[:, 0])
    ax_ax = [fig.add_subplot(gs[i, 1]) for i in range(3)]
    ax_ape = fig.add_subplot(gs[3, 1], sharex=ax_ax[0])

    p = gv.positions
    ax_xz.plot(p[:, 0], p[:, 2], "k--", lw=1.6, label="ground truth")
    if len(p):
        ax_xz.plot(p[0, 0], p[0, 2], "ko", ms=5)
    for i in range(3):
        ax_ax[i].plot(gv.timestamps - t0, p[:, i], "k--", lw=1.4, label="ground truth")
    for k, (label, rep) in enumerate(reports.items()):
        c = _COLORS[k % len(_COLORS)]
        est = rep.est_aligned
        q = est.positions
        tag = f"{label} (APE rmse {rep.ape_trans_m.rmse:.3f} m, {rep.align})"
        ax_xz.plot(q[:, 0], q[:, 2], "-", color=c, lw=1.3, label=tag)
        for i in range(3):
            ax_ax[i].plot(rep.timestamps - t0, q[:, i], "-", color=c, lw=1.1, label=label)
        ax_ape.plot(rep.timestamps - t0, rep.ape_errors, "-", color=c, lw=1.1, label=label)

    ax_xz.set_xlabel("x (m)")
    ax_xz.set_ylabel("z (m)")
    ax_xz.set_aspect("equal", adjustable="datalim")
    ax_xz.grid(alpha=0.3)
    ax_xz.legend(loc="best", fontsize=8)
    ax_xz.set_title("xz-plane (top view)")
    for i, name in enumerate("xyz"):
        ax_ax[i].set_ylabel(f"{name} (m)")
        ax_ax[i].grid(alpha=0.3)
        ax_ax[i].tick_params(labelbottom=False)
    ax_ax[0].legend(loc="best", fontsize=7)
    ax_ape.set_ylabel("APE (m)")
    ax_ape.set_xlabel(f"time ({tu})" if tu == "s" else "frame")
    ax_ape.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format=fmt)
    plt.close(fig)
    return Path(path)


def figure_format(path: str | Path) -> str:
    """The figure format that ``path``'s suffix names (``png`` without one); an
    :class:`~ecsv_recon.errors.OutputError` for one that matplotlib cannot write."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fmt = Path(path).suffix.lstrip(".").lower() or "png"
    if fmt not in FigureCanvasAgg(Figure()).get_supported_filetypes():
        raise OutputError(f"cannot write a .{fmt} figure (use .png, .pdf, .svg or .jpg)", path)
    return fmt
