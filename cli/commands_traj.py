"""Commands of the trajectory evaluator: ``eval-traj``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Optional

import typer

from .main import app

if TYPE_CHECKING:
    from ecsv_recon.traj.io import Trajectory


def _read_input(path: Path, fmt: str | None, times: Path | None, flag: str,
                beside: bool = True) -> Trajectory:
    """The :class:`~ecsv_recon.traj.io.Trajectory` of ``path``, with ``times`` for KITTI poses.

    Without ``times``, a KITTI file takes the ``times.txt`` in its folder (how ``export/`` and
    the KITTI layout store them) when ``beside``: KITTI rows have no time, and matching a
    strided or cut estimate to the GT by row number pairs the wrong frames. A ``times.txt``
    there with another line count than the file's pose rows is an error naming it.
    """
    from ecsv_recon.errors import InputError
    from ecsv_recon.traj.io import Trajectory, read_timestamps, read_trajectory
    from ecsv_recon.traj.reading import detect_format

    if times is not None:
        return read_trajectory(path, fmt, times)
    traj = read_trajectory(path, fmt)
    near = path.parent / "times.txt"
    if not (beside and near.is_file() and (fmt or detect_format(path)).lower() == "kitti"):
        return traj
    t = read_timestamps(near)
    if len(t) != len(traj):
        raise InputError(f"has {len(t)} timestamps but {path.name} beside it has {len(traj)} pose rows (one per "
                         f"row); fix it, name the right file with {flag}, or use --associate index", near)
    typer.echo(f"times      {near} (beside {path.name})")
    return Trajectory(t, traj.T_wc, True, traj.name, traj.source)


OPTION_OF = {"rpe_delta_frames": "--delta", "max_time_diff": "--max-diff", "rpe_delta_m": "--delta-m",
             "time_offset": "--time-offset"}
"""The option of each numeric parameter of :func:`ecsv_recon.traj.evaluate.evaluate`."""


def _check_options(max_diff: float, time_offset: float, delta: int, delta_m: float | None) -> None:
    """The library's range checks, before any file is read, worded with our option names."""
    from ecsv_recon.errors import UserError
    from ecsv_recon.traj.evaluate import ParameterError, check_parameters

    try:
        check_parameters(delta, max_diff, delta_m, time_offset)
    except ParameterError as exc:
        raise UserError(f"{OPTION_OF[exc.param]} must be {exc.requirement}, not {exc.value:g}") from None


@app.command("eval-traj")
def eval_traj(
    est: Path = typer.Argument(..., help="Estimated trajectory (TUM, KITTI or EuRoC csv)."),
    gt: Path = typer.Argument(..., help="Ground-truth trajectory (TUM, KITTI or EuRoC csv)."),
    align: str = typer.Option("se3", help="se3 (rigid Umeyama), sim3 (with scale), origin, none."),
    est_format: Optional[str] = typer.Option(None, help="tum, kitti or euroc (default: detect)."),
    gt_format: Optional[str] = typer.Option(None, help="tum, kitti or euroc (default: detect)."),
    est_times: Optional[Path] = typer.Option(None, help="Timestamps (s) for a KITTI estimate, one per line "
                                             "(default: the times.txt beside it)."),
    gt_times: Optional[Path] = typer.Option(None, help="Timestamps (s) for KITTI ground truth, one per line "
                                            "(default: the times.txt beside it)."),
    associate: str = typer.Option("auto", help="timestamp, index, or auto (timestamp when both have times)."),
    max_diff: float = typer.Option(0.01, help="Largest timestamp difference (s) for a match."),
    time_offset: float = typer.Option(0.0, help="Seconds added to the estimate's timestamps before matching."),
    delta: int = typer.Option(1, help="RPE delta in frames."),
    delta_m: Optional[float] = typer.Option(None, help="Also the RPE over this path length (m)."),
    baseline: Optional[Path] = typer.Option(None, help="A second estimate (e.g. COLMAP) evaluated and plotted too."),
    baseline_format: Optional[str] = typer.Option(None, help="tum, kitti or euroc (default: detect)."),
    baseline_times: Optional[Path] = typer.Option(None, help="Timestamps (s) for a KITTI baseline, one per line "
                                                  "(default: the times.txt beside it)."),
    baseline_align: Optional[str] = typer.Option(None, help="Alignment of the baseline (default: --align; give sim3 for a mono COLMAP baseline, which has no scale)."),
    plot: Optional[Path] = typer.Option(None, help="Write a trajectory figure (format from the suffix: .png, .pdf, .svg, .jpg)."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the full report as JSON."),
) -> None:
    """Compare an estimated trajectory with ground truth: APE, RPE and KITTI relative errors."""
    from ecsv_recon.errors import UserError
    from ecsv_recon.io.atomic import atomic_write_text
    from ecsv_recon.traj.evaluate import AssociationError, DegenerateAlignmentError, evaluate

    _check_options(max_diff, time_offset, delta, delta_m)
    if plot is not None:  # before any work: a name matplotlib cannot write
        from ecsv_recon.traj.plot import figure_format

        figure_format(plot)
    beside = associate != "index"  # times are not needed to match row i with row i
    g = _read_input(gt, gt_format, gt_times, "--gt-times", beside)
    inputs = [_read_input(est, est_format, est_times, "--est-times", beside)]
    if baseline is not None:
        inputs.append(_read_input(baseline, baseline_format, baseline_times, "--baseline-times", beside))
        if inputs[1].name == inputs[0].name:
            inputs[1].name += " (baseline)"
    reports = {}
    for k, e in enumerate(inputs):
        a = align if k == 0 or baseline_align is None else baseline_align
        try:
            r = evaluate(e, g, align=a, associate=associate, max_time_diff=max_diff,
                         time_offset=time_offset, rpe_delta_frames=delta, rpe_delta_m=delta_m)
        except DegenerateAlignmentError as exc:  # the library names its parameter; we name our flag
            flag = "--align" if k == 0 or baseline_align is None else "--baseline-align"
            raise UserError(f"{exc.reason}; use {flag} origin or none") from None
        except AssociationError as exc:
            flags = {"est": "--baseline-times" if k else "--est-times", "gt": "--gt-times"}
            give = " / ".join(f"{flags[r]} FILE" for r in exc.untimed)
            raise UserError(f"{exc.reason}; give the timestamps with {give} (one per pose row), "
                            "or match row i with row i by --associate index") from None
        reports[e.name or f"estimate {k + 1}"] = r
        if k:
            typer.echo("")
        for line in format_report(r):
            typer.echo(line)
    if json_out is not None:
        doc = next(iter(reports.values())).to_dict()
        if baseline is not None:
            doc = {"estimates": [r.to_dict() for r in reports.values()]}
        atomic_write_text(json_out, json.dumps(doc, indent=2) + "\n")
        typer.echo(f"wrote {json_out}")
    if plot is not None:
        from ecsv_recon.traj.plot import plot_trajectories

        plot_trajectories(plot, g, {n: e for n, e in zip(reports, inputs)}, reports=reports,
                          title=f"{', '.join(reports)} vs ground truth {g.name}")
        typer.echo(f"wrote {plot}")


def format_report(r) -> list[str]:
    """Compact text table of a :class:`~ecsv_recon.traj.evaluate.TrajectoryReport`."""

    def row(name: str, s, unit: str) -> str:
        if s is None:
            return f"{name:<24} n/a"
        return (f"{name:<24} {s.rmse:9.4f} {s.mean:9.4f} {s.median:9.4f} {s.std:9.4f} {s.max:9.4f}"
                f"  {unit} (n={s.n})")

    def num(v, fmt: str = ".3f") -> str:
        return "n/a" if v is None else format(v, fmt)

    lines = [
        f"estimate   {r.est_name}   ground truth {r.gt_name}",
        f"matched    {r.n_matched} of {r.n_est} estimate / {r.n_gt} GT rows by {r.association}"
        + (f" (<= {r.max_time_diff_s} s)" if r.max_time_diff_s is not None else ""),
        f"dropped    estimate: {r.est_without_pose} without pose, {r.est_unmatched} unmatched;"
        f" GT: {r.gt_without_pose} without pose, {r.gt_unmatched} unmatched",
        f"GT path    {r.gt_path_length_m:.2f} m",
        f"alignment  {r.align}: scale {r.align_scale:.6f}, |t| {float((r.align_t ** 2).sum() ** 0.5):.4f} m",
        f"{'':<24} {'rmse':>9} {'mean':>9} {'median':>9} {'std':>9} {'max':>9}",
        row("APE translation", r.ape_trans_m, "m"),
        row("APE rotation", r.ape_rot_deg, "deg"),
        *([row("APE rot, line-corr.", r.ape_rot_line_deg, "deg")] if r.ape_rot_line_deg is not None else []),
        row(f"RPE trans ({r.rpe_delta_frames} fr)", r.rpe_trans_m, "m"),
        row(f"RPE rot ({r.rpe_delta_frames} fr)", r.rpe_rot_deg, "deg"),
    ]
    if r.rpe_delta_m is not None:
        lines.append(row(f"RPE trans ({r.rpe_delta_m:g} m)", r.rpe_trans_m_per_delta_m, "m"))
        lines.append(row(f"RPE rot ({r.rpe_delta_m:g} m)", r.rpe_rot_deg_per_delta_m, "deg"))
    for k in (r.kitti, r.kitti_short):
        lines.append(f"{k.label}: t_rel {num(k.t_rel_pct)} %  r_rel {num(k.r_rel_deg_per_100m, '.4f')} deg/100m"
                     f"  ({k.n_segments} segments)")
    lines += [f"note       {n}" for n in r.notes]
    return lines
