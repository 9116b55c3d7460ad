"""Trajectory accuracy: association, alignment, APE, RPE (via evo) and KITTI errors (ours).

Convention: both trajectories are camera-to-world ``T_wc``; the estimate is aligned onto
the ground truth (``p_gt ~ s R p_est + t``). Errors are in metres and degrees.
"""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass, field

import numpy as np

from ..errors import UserError
from .io import Trajectory
from .kitti import KittiErrors, kitti_relative_errors, short_segment_errors

ALIGN_MODES = ("se3", "sim3", "origin", "none")
ASSOCIATE_MODES = ("auto", "timestamp", "index")

logging.getLogger("evo").setLevel(logging.ERROR)  # evo logs warnings we report ourselves


class DegenerateAlignmentError(UserError):
    """The matched estimate positions do not determine an ``se3``/``sim3`` alignment.

    ``reason`` is the problem alone, for a caller (the CLI) that words its own advice.
    """

    def __init__(self, names: list[str], align: str, n_matched: int) -> None:
        whose = " and ".join(f"'{n}'" for n in names)
        self.reason = (f"cannot {align}-align: the {n_matched} matched positions of {whose} are degenerate "
                       "(all on one line or one point)")
        self.align = align
        super().__init__(f"{self.reason}; use align='origin' or align='none'")


@dataclass
class Stats:
    """Summary statistics of one error series (unit in the owning key)."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    n: int

    @classmethod
    def of(cls, err: np.ndarray) -> Stats:
        """Statistics of a 1-D error array (evo's definitions: std is the population std)."""
        e = np.asarray(err, dtype=np.float64)
        return cls(
            rmse=float(np.sqrt(np.mean(e**2))),
            mean=float(np.mean(e)),
            median=float(np.median(e)),
            std=float(np.std(e)),
            min=float(np.min(e)),
            max=float(np.max(e)),
            n=int(e.size),
        )

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class TrajectoryReport:
    """Result of :func:`evaluate`; :meth:`to_dict` gives the JSON form (no per-pose arrays).

    Counts: ``n_est = n_matched + est_without_pose + est_unmatched`` (and the same for GT).
    Alignment: ``align_R`` (3, 3), ``align_t`` (3,) metres, ``align_scale``; the aligned
    estimate is ``s R p + t``.
    ``ape_rot_deg`` is evo's rotation APE (of the alignment that gives ``ape_trans_m``);
    ``ape_rot_line_deg`` the line-corrected one, only on near-straight GT paths (else None).
    Per-pose arrays (for plots): ``timestamps`` (M,) s of the GT rows, ``ape_errors`` (M,) m,
    ``gt_matched`` and ``est_aligned`` (M rows each).
    """

    est_name: str
    gt_name: str
    align: str
    association: str
    max_time_diff_s: float | None
    n_est: int
    n_gt: int
    n_matched: int
    est_without_pose: int
    gt_without_pose: int
    est_unmatched: int
    gt_unmatched: int
    gt_path_length_m: float
    align_R: np.ndarray
    align_t: np.ndarray
    align_scale: float
    ape_trans_m: Stats
    ape_rot_deg: Stats
    rpe_delta_frames: int
    rpe_trans_m: Stats | None
    rpe_rot_deg: Stats | None
    rpe_delta_m: float | None
    rpe_trans_m_per_delta_m: Stats | None
    rpe_rot_deg_per_delta_m: Stats | None
    kitti: KittiErrors
    kitti_short: KittiErrors
    ape_rot_line_deg: Stats | None = None
    notes: list[str] = field(default_factory=list)
    timestamps: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]
    ape_errors: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]
    gt_matched: Trajectory | None = field(default=None, repr=False)
    est_aligned: Trajectory | None = field(default=None, repr=False)

    def to_dict(self) -> dict:
        """JSON-ready summary (units in the keys)."""

        def st(s: Stats | None) -> dict | None:
            return None if s is None else s.to_dict()

        return {
            "est": self.est_name,
            "gt": self.gt_name,
            "align": self.align,
            "association": self.association,
            "max_time_diff_s": self.max_time_diff_s,
            "counts": {
                "est_rows": self.n_est,
                "gt_rows": self.n_gt,
                "matched": self.n_matched,
                "est_without_pose": self.est_without_pose,
                "gt_without_pose": self.gt_without_pose,
                "est_unmatched": self.est_unmatched,
                "gt_unmatched": self.gt_unmatched,
            },
            "gt_path_length_m": self.gt_path_length_m,
            "alignment": {
                "R": self.align_R.tolist(),
                "t_m": self.align_t.tolist(),
                "scale": self.align_scale,
            },
            "ape_translation_m": st(self.ape_trans_m),
            "ape_rotation_deg": st(self.ape_rot_deg),
            "ape_rotation_line_corrected_deg": st(self.ape_rot_line_deg),
            "rpe": {
                "delta_frames": self.rpe_delta_frames,
                "translation_m": st(self.rpe_trans_m),
                "rotation_deg": st(self.rpe_rot_deg),
                "delta_m": self.rpe_delta_m,
                "translation_m_per_delta_m": st(self.rpe_trans_m_per_delta_m),
                "rotation_deg_per_delta_m": st(self.rpe_rot_deg_per_delta_m),
            },
            "kitti": self.kitti.to_dict(),
            "kitti_short_segments": self.kitti_short.to_dict(),
            "notes": list(self.notes),
        }


def _angles_deg(R: np.ndarray) -> np.ndarray:
    """``(N,)`` rotation angles (deg) of ``(N, 3, 3)`` rotations, as evo's ``so3_log_angle``."""
    from scipy.spatial.transform import Rotation

    if len(R) == 0:
        return np.zeros(0)
    return np.degrees(Rotation.from_matrix(R).magnitude())


def _rotation_errors_deg(R_est: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """``(N,)`` angles (deg) of ``R_est^T R_gt`` for ``(N, 3, 3)`` rotations: evo's APE rotation,
    batched (evo's per-pose so3_log took 81 % of evaluate() on 4541 poses, measured)."""
    return _angles_deg(np.einsum("nji,njk->nik", R_est, R_gt))


def to_evo(traj: Trajectory):
    """An evo ``PoseTrajectory3D`` of the (all valid) rows of ``traj``."""
    from evo.core.trajectory import PoseTrajectory3D

    return PoseTrajectory3D(poses_se3=list(traj.T_wc), timestamps=traj.timestamps.copy(), name=traj.name)


class AssociationError(UserError):
    """``associate='auto'`` cannot match the rows: one trajectory has timestamps and the other
    not, or neither has and their row counts differ (row i would not be frame i).

    ``reason`` is the problem alone and ``untimed`` the roles (``"est"``, ``"gt"``) without
    timestamps, for a caller (the CLI) that words its own advice.
    """

    def __init__(self, reason: str, untimed: list[str]) -> None:
        self.reason, self.untimed = reason, untimed
        super().__init__(f"{reason}; give the timestamps (a times file for KITTI poses) or associate='index'")


def _label(traj: Trajectory, default: str) -> str:
    """The file path of ``traj`` when it was read from one, else its name (or ``default``)."""
    return str(traj.source) if traj.source is not None else (traj.name or default)


def _auto_mode(est: Trajectory, gt: Trajectory) -> str:
    """``timestamp`` when both have timestamps, ``index`` when neither has and the row counts
    are equal; else :class:`AssociationError`."""
    if est.timed and gt.timed:
        return "timestamp"
    e, g = _label(est, "estimate"), _label(gt, "ground truth")
    if est.timed != gt.timed:
        (timed, untimed), role = ((g, e), "est") if gt.timed else ((e, g), "gt")
        raise AssociationError(f"'{untimed}' has no timestamps but '{timed}' has, so their rows cannot be "
                               "matched by time", [role])
    if len(est) != len(gt):
        raise AssociationError(f"neither '{e}' ({len(est)} rows) nor '{g}' ({len(gt)} rows) has timestamps, and "
                               "with different row counts row i is not frame i", ["est", "gt"])
    return "index"


def _associate(
    est: Trajectory, gt: Trajectory, mode: str, max_time_diff: float, time_offset: float
) -> tuple[Trajectory, Trajectory, int]:
    """Matched rows with poses in both, ``(est_m, gt_m)`` of equal length, one to one, and the
    number of matches dropped because their pose was already matched more closely.

    By timestamp: evo's ``matching_time_indices`` as ``associate_trajectories`` calls it
    (each row of the shorter trajectory to the nearest row of the longer one within
    ``max_time_diff``, GT first as in ``evo_ape``), then each row of the longer one keeps
    only its nearest partner. With ``max_time_diff`` below half the frame interval no row is
    matched twice and the matches are evo's.
    """
    none = np.zeros(0, dtype=int)
    if mode == "index":
        n = min(len(est), len(gt))
        both = est.valid[:n] & gt.valid[:n]
        idx = np.nonzero(both)[0]
        return est.subset(idx), gt.subset(idx), 0
    from evo.core import sync

    for tr in (est, gt):
        if np.any(np.diff(tr.timestamps) <= 0):
            raise UserError(f"timestamps of '{_label(tr, 'trajectory')}' are not strictly increasing")
    e, g = est.subset(est.valid), gt.subset(gt.valid)
    if len(e) == 0 or len(g) == 0:
        return e.subset(none), g.subset(none), 0
    est_longer = len(e) > len(g)  # evo starts from the shorter one (the GT on a tie)
    short, long = (g, e) if est_longer else (e, g)
    off = time_offset if est_longer else -time_offset
    i_s, i_l = (np.asarray(i, dtype=int) for i in
                sync.matching_time_indices(short.timestamps, long.timestamps, max_time_diff, off))
    if len(i_s) == 0:
        return e.subset(none), g.subset(none), 0
    gap = np.abs(short.timestamps[i_s] - long.timestamps[i_l] - off)
    order = np.lexsort((i_s, gap, i_l))  # by row of the longer one, nearest first
    _, first = np.unique(i_l[order], return_index=True)
    keep = np.sort(order[first])
    i_s, i_l, dropped = i_s[keep], i_l[keep], len(i_s) - len(keep)
    ie, ig = (i_l, i_s) if est_longer else (i_s, i_l)
    return e.subset(ie), g.subset(ig), dropped


def _unit_hint(est: Trajectory, gt: Trajectory) -> str:
    """A hint when one trajectory's timestamps look like nanoseconds and the other's like
    seconds (values above 1e12, or time spans ~1e9 apart); else ``""``."""
    e, g = est.timestamps[est.valid], gt.timestamps[gt.valid]
    if len(e) == 0 or len(g) == 0:
        return ""
    big = [float(np.abs(t).max()) > 1e12 for t in (e, g)]
    spans = [float(t[-1] - t[0]) for t in (e, g)]
    ratio = spans[0] / spans[1] if min(spans) > 0 else 1.0
    if big[0] == big[1] and not (1e8 < ratio < 1e10 or 1e8 < 1 / ratio < 1e10):
        if e[-1] < g[0] or g[-1] < e[0]:  # both in seconds, but the spans do not overlap
            return (f"; their times do not overlap ({e[0]:.3f}-{e[-1]:.3f} s against {g[0]:.3f}-{g[-1]:.3f} s, "
                    f"{g[0] - e[0]:+.3f} s apart at the start): give the offset between the clocks (time_offset)")
        return ""
    ns, s = ((est, gt) if (big[0] and not big[1]) or (big[0] == big[1] and ratio > 1) else (gt, est))
    return (f"; the timestamps of '{_label(ns, 'trajectory')}' look like nanoseconds and those of "
            f"'{_label(s, 'trajectory')}' like seconds: write both in seconds")


def evaluate(
    est: Trajectory,
    gt: Trajectory,
    align: str = "se3",
    associate: str = "auto",
    max_time_diff: float = 0.01,
    rpe_delta_frames: int = 1,
    rpe_delta_m: float | None = None,
    time_offset: float = 0.0,
) -> TrajectoryReport:
    """Evaluate ``est`` against ``gt``.

    ``align``: ``se3`` (Umeyama, rigid), ``sim3`` (Umeyama with scale, for scale-free
    estimates), ``origin`` (first matched poses coincide), ``none``.
    ``associate``: ``timestamp`` (nearest within ``max_time_diff`` s, estimate times shifted
    by ``time_offset`` s; one to one, see :func:`_associate`), ``index`` (row i with row i),
    ``auto`` (timestamp when both have real timestamps, index when neither has and the row
    counts are equal, else :class:`AssociationError`). Rows without a pose are dropped and counted.
    RPE: over ``rpe_delta_frames`` matched poses, and over ``rpe_delta_m`` (> 0) metres of
    path when given. KITTI errors: on the aligned estimate (equal to the devkit's for se3,
    origin and none; with sim3 the scale is corrected first).
    APE rotation: evo's, of the same alignment as the translation; on a near-straight GT
    path (``se3``/``sim3``) also ``ape_rot_line_deg``, see :func:`_rotation_error_about_a_line`.
    Raises :class:`UserError` when fewer than 2 poses match or the alignment is degenerate.
    """
    _check_modes(align, associate, rpe_delta_frames, max_time_diff, rpe_delta_m, time_offset)
    mode = _auto_mode(est, gt) if associate == "auto" else associate
    est_name, gt_name = est.name or "estimate", gt.name or "ground truth"
    e_m, g_m, notes = _matched_poses(est, gt, mode, max_time_diff, time_offset)
    if associate == "auto" and mode == "index":
        notes.append("associated by row index: neither trajectory has timestamps")
    m = len(e_m)
    g_ev, e_al, (R, t, s) = _align(e_m, g_m, align, est_name, gt_name)
    if align == "sim3" and not 1e-2 < s < 1e2:
        notes.append(f"Sim3 scale {s:.4g}: expected of a monocular (scale-free) estimate; otherwise the estimate "
                     "and the GT may be in different units (mm and m: 1000)")
    T_al = np.stack(e_al.poses_se3)
    ape_t, ape_rot, rpe = _ape_rpe(g_ev, e_al, g_m, T_al, m, rpe_delta_frames, rpe_delta_m, notes)
    ape_t_stats, ape_rot_stats = Stats.of(ape_t), Stats.of(ape_rot)
    inverted = _inverted_fit(e_m, g_m, align, est_name, gt_name)
    if _fits_better_inverted(inverted, ape_t_stats.rmse, ape_rot_stats.rmse):
        notes.append(f"'{est_name}' fits far better with every pose inverted (APE {inverted[0]:.3g} m, "
                     f"{inverted[1]:.3g} deg against {ape_t_stats.rmse:.3g} m, {ape_rot_stats.rmse:.3g} deg): are "
                     "its poses world-to-camera? Pose files hold camera-to-world")
    ape_rot_line = None
    if align in ("se3", "sim3"):
        ape_rot_line = _rotation_error_about_a_line(g_m.T_wc, T_al, notes)
    kitti = kitti_relative_errors(g_m.T_wc, T_al)
    length = g_m.path_length()
    if kitti.n_segments == 0:
        notes.append(
            f"GT path of the matched poses is {length:.1f} m, shorter than 100 m: no KITTI "
            "benchmark segment; see the short-segment variant (not the benchmark metric)"
        )
    n_est_bad, n_gt_bad = int((~est.valid).sum()), int((~gt.valid).sum())
    return TrajectoryReport(
        est_name=est_name,
        gt_name=gt_name,
        align=align,
        association=mode,
        max_time_diff_s=max_time_diff if mode == "timestamp" else None,
        n_est=len(est),
        n_gt=len(gt),
        n_matched=m,
        est_without_pose=n_est_bad,
        gt_without_pose=n_gt_bad,
        est_unmatched=max(0, len(est) - n_est_bad - m),
        gt_unmatched=max(0, len(gt) - n_gt_bad - m),
        gt_path_length_m=length,
        align_R=R,
        align_t=t,
        align_scale=s,
        ape_trans_m=ape_t_stats,
        ape_rot_deg=ape_rot_stats,
        ape_rot_line_deg=None if ape_rot_line is None else Stats.of(ape_rot_line),
        rpe_delta_frames=rpe_delta_frames,
        rpe_trans_m=rpe[0],
        rpe_rot_deg=rpe[1],
        rpe_delta_m=rpe_delta_m,
        rpe_trans_m_per_delta_m=rpe[2],
        rpe_rot_deg_per_delta_m=rpe[3],
        kitti=kitti,
        kitti_short=short_segment_errors(g_m.T_wc, T_al),
        notes=notes,
        timestamps=g_m.timestamps.copy(),
        ape_errors=ape_t,
        gt_matched=g_m,
        est_aligned=Trajectory(e_m.timestamps, T_al, e_m.timed, est_name),
    )


LINE_SPREAD_RATIO = 0.05
"""GT positions whose second singular value (centred) is below this share of the first lie
close to a line: a rigid fit of positions leaves the rotation about that line to noise."""


def _rotation_error_about_a_line(T_gt: np.ndarray, T_al: np.ndarray, notes: list[str]) -> np.ndarray | None:
    """The line-corrected APE rotation (M,) deg when the GT positions lie close to a line (a
    straight drive), else None. There the rigid fit of positions leaves the rotation about
    that line to the position noise (a roll of ``RMSE / spread`` radians, where ``spread`` is
    the positions' second singular value), while the orientations tell it to a fraction of
    their residual. The aligned estimate ``T_al`` (M, 4, 4) is turned about the line, through
    the GT centroid, by the inverse-variance mean of the two: 0 (the position fit) and the
    angle that matches the GT orientations ``T_gt`` best. It is a second figure beside evo's
    (unturned) rotation APE; translation APE, RPE and KITTI errors are not affected."""
    P = T_gt[:, :3, 3]
    c = P.mean(0)
    _, sv, vt = np.linalg.svd(P - c, full_matrices=False)
    if len(P) < 3 or sv[0] <= 0 or sv[1] >= LINE_SPREAD_RATIO * sv[0]:
        return None
    u = vt[0]
    K = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])

    def turned(theta: float) -> np.ndarray:
        Rc = np.eye(3) + np.sin(theta) * K + (1.0 - np.cos(theta)) * (K @ K)
        return np.einsum("ij,njk->nik", Rc, T_al[:, :3, :3])

    N = np.einsum("nij,nkj->ik", T_al[:, :3, :3], T_gt[:, :3, :3])  # sum A_i G_i^T
    best = float(np.arctan2(np.trace(K @ N), -np.trace(K @ K @ N)))  # argmax tr(R_c N), R_c about u
    residual = np.radians(_rotation_errors_deg(turned(best), T_gt[:, :3, :3]))
    sigma_rot = max(float(np.sqrt(np.mean(residual**2) / len(P))), 1e-9)
    rmse = float(np.sqrt(np.mean(np.sum((T_al[:, :3, 3] - P) ** 2, 1))))
    sigma_pos = rmse / sv[1]
    theta = best * sigma_pos**2 / (sigma_pos**2 + sigma_rot**2)
    known = (f"only to ~{np.degrees(sigma_pos):.2g} deg" if sigma_pos < np.pi / 2 else "not at all")
    notes.append(f"the GT positions lie close to a line (spread across it {sv[1] / sv[0]:.2g} of the length), "
                 f"so they fix the rotation about it {known}: the APE rotation (evo's) includes that roll; "
                 f"'APE rot, line-corr.' turns the aligned estimate {np.degrees(theta):.3g} deg about the line, "
                 "towards the GT orientations (not an evo figure)")
    return _rotation_errors_deg(turned(theta), T_gt[:, :3, :3])


class ParameterError(UserError):
    """A numeric parameter of :func:`evaluate` out of its range; ``param`` names it, for a
    caller (the CLI) that names its own option instead."""

    def __init__(self, param: str, requirement: str, value: float) -> None:
        self.param, self.requirement, self.value = param, requirement, value
        super().__init__(f"{param} must be {requirement}, not {value:g}")


def check_parameters(rpe_delta_frames: int = 1, max_time_diff: float = 0.01, rpe_delta_m: float | None = None,
                     time_offset: float = 0.0) -> None:
    """Raise :class:`ParameterError` for an RPE delta below 1 frame, a ``max_time_diff`` or
    ``rpe_delta_m`` that is not a positive number, or a non-finite ``time_offset``."""
    positive = lambda v: bool(np.isfinite(v) and v > 0)  # noqa: E731
    for param, ok, requirement, value in (
        ("rpe_delta_frames", rpe_delta_frames >= 1, "at least 1 frame", rpe_delta_frames),
        ("max_time_diff", positive(max_time_diff), "a positive number of seconds", max_time_diff),
        ("rpe_delta_m", rpe_delta_m is None or positive(rpe_delta_m), "a positive number of metres", rpe_delta_m),
        ("time_offset", bool(np.isfinite(time_offset)), "a finite number of seconds", time_offset),
    ):
        if not ok:
            raise ParameterError(param, requirement, value)


def _check_modes(align: str, associate: str, rpe_delta_frames: int, max_time_diff: float = 0.01,
                 rpe_delta_m: float | None = None, time_offset: float = 0.0) -> None:
    """Reject an unknown ``align`` / ``associate`` mode and what :func:`check_parameters` rejects."""
    if align not in ALIGN_MODES:
        raise UserError(f"unknown alignment '{align}' (choose from {', '.join(ALIGN_MODES)})")
    if associate not in ASSOCIATE_MODES:
        raise UserError(f"unknown association '{associate}' (choose from {', '.join(ASSOCIATE_MODES)})")
    check_parameters(rpe_delta_frames, max_time_diff, rpe_delta_m, time_offset)


def _matched_poses(est: Trajectory, gt: Trajectory, mode: str, max_time_diff: float,
                   time_offset: float) -> tuple[Trajectory, Trajectory, list[str]]:
    """Matched rows ``(est_m, gt_m)`` (M >= 2 rows each, both with poses) and the notes on what was dropped."""
    est_name, gt_name = _label(est, "estimate"), _label(gt, "ground truth")
    e_m, g_m, twice = _associate(est, gt, mode, max_time_diff, time_offset)
    m = len(e_m)
    n_est_bad, n_gt_bad = int((~est.valid).sum()), int((~gt.valid).sum())
    if m < 2:
        how = f"by timestamp within {max_time_diff} s" if mode == "timestamp" else "by index"
        raise UserError(
            f"only {m} pose(s) of '{est_name}' ({len(est)} rows, {n_est_bad} without pose) match "
            f"'{gt_name}' ({len(gt)} rows, {n_gt_bad} without pose) {how}; need at least 2"
            + (_unit_hint(est, gt) if mode == "timestamp" else "")
        )
    notes: list[str] = []
    if twice:
        notes.append(f"{twice} match(es) left out: their pose was already matched more closely (each pose is "
                     f"matched once; max_time_diff {max_time_diff} s is more than half the frame interval)")
    if mode == "index" and len(est) != len(gt):
        notes.append(f"associated by index, but the estimate has {len(est)} rows and the GT {len(gt)}")
    if n_est_bad:
        notes.append(f"{n_est_bad} estimate rows have no pose and were dropped")
    return e_m, g_m, notes


INVERTED_FIT_RATIO = 0.5
"""An estimate whose inverted poses give at most this share of its APE, in translation and in
rotation, gets a note: poses written world-to-camera are a common mistake, and on a straight
drive their translation APE alone can look plausible."""
INVERTED_ROTATION_DEG = 10.0
"""On a nearly straight path the inverted positions fit as well as the true ones after a half
turn, so only the rotation tells: an estimate whose APE rotation exceeds this (deg) and whose
inverted poses halve it at no cost in translation gets the note too."""


def _fits_better_inverted(inverted: tuple[float, float] | None, ape_t: float, ape_rot: float) -> bool:
    """Whether the inverted poses' ``(APE m, APE deg)`` say "world-to-camera?" (see
    :data:`INVERTED_FIT_RATIO`, :data:`INVERTED_ROTATION_DEG`)."""
    if inverted is None:
        return False
    t_inv, rot_inv = inverted
    both = t_inv < INVERTED_FIT_RATIO * ape_t and rot_inv < INVERTED_FIT_RATIO * ape_rot
    turned = ape_rot > INVERTED_ROTATION_DEG and rot_inv < INVERTED_FIT_RATIO * ape_rot and t_inv <= ape_t
    return both or turned


def _inverted_fit(e_m: Trajectory, g_m: Trajectory, align: str, est_name: str, gt_name: str
                  ) -> tuple[float, float] | None:
    """RMS APE translation (m) and rotation (deg) of ``e_m`` with every pose inverted, aligned as
    ``align``; None where that alignment is degenerate."""
    inv = Trajectory(e_m.timestamps, np.linalg.inv(e_m.T_wc), e_m.timed, est_name)
    try:
        _, e_al, _ = _align(inv, g_m, align, est_name, gt_name)
    except UserError:
        return None
    T_al = np.stack(e_al.poses_se3)
    trans = np.linalg.norm(T_al[:, :3, 3] - g_m.T_wc[:, :3, 3], axis=1)
    return Stats.of(trans).rmse, Stats.of(_rotation_errors_deg(T_al[:, :3, :3], g_m.T_wc[:, :3, :3])).rmse


def _on_a_line(positions: np.ndarray) -> bool:
    """Whether ``(N, 3)`` positions lie on one line or point (centred rank below 2, numpy's tolerance)."""
    return np.linalg.matrix_rank(positions - positions.mean(axis=0)) < 2


def _align(e_m: Trajectory, g_m: Trajectory, align: str, est_name: str, gt_name: str):
    """``(gt_evo, aligned_est_evo, (R (3, 3), t (3,) m, s))`` with ``p_gt ~ s R p_est + t``."""
    from evo.core.geometry import GeometryException

    g_ev, e_ev = to_evo(g_m), to_evo(e_m)
    e_al = copy.deepcopy(e_ev)
    R, t, s = np.eye(3), np.zeros(3), 1.0
    try:
        if align in ("se3", "sim3"):
            R, t, s = e_al.align(g_ev, correct_scale=(align == "sim3"))
            R, t, s = np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64), float(s)
        elif align == "origin":
            T = e_al.align_origin(g_ev)
            R, t = T[:3, :3].copy(), T[:3, 3].copy()
    except GeometryException:  # Umeyama needs both position sets spread beyond a line: name which is not
        names = [name for name, traj in ((est_name, e_m), (gt_name, g_m)) if _on_a_line(traj.T_wc[:, :3, 3])]
        raise DegenerateAlignmentError(names or [est_name, gt_name], align, len(e_m)) from None
    if align == "sim3" and not (np.isfinite(s) and s > 0):
        raise UserError(f"sim3 alignment of '{est_name}' gave an invalid scale {s}")
    return g_ev, e_al, (R, t, s)


def _rpe_stats(g_ev, e_al, delta, unit) -> tuple[Stats | None, Stats | None]:
    """RPE translation (m) and rotation (deg) statistics over ``delta`` (evo units), or ``(None, None)``."""
    from evo.core import filters, metrics

    r = metrics.RPE(metrics.PoseRelation.translation_part, delta=delta, delta_unit=unit, all_pairs=False)
    try:
        r.process_data((g_ev, e_al))
    except (metrics.MetricsException, filters.FilterException):  # e.g. a delta in metres beyond the path
        return None, None
    if not len(r.error):
        return None, None
    return Stats.of(r.error), Stats.of(_angles_deg(np.stack(r.E)[:, :3, :3]))


def _ape_rpe(g_ev, e_al, g_m: Trajectory, T_al: np.ndarray, m: int, rpe_delta_frames: int,
             rpe_delta_m: float | None, notes: list[str]) -> tuple[np.ndarray, np.ndarray, tuple]:
    """APE translation (M,) m and rotation (M,) deg of the aligned ``T_al`` (M, 4, 4), and the RPE
    statistics ``(trans, rot)`` per ``rpe_delta_frames`` and per ``rpe_delta_m`` (None where not computable)."""
    from evo.core import metrics
    from evo.core.units import Unit

    ape_t = metrics.APE(metrics.PoseRelation.translation_part)
    ape_t.process_data((g_ev, e_al))
    ape_rot = _rotation_errors_deg(T_al[:, :3, :3], g_m.T_wc[:, :3, :3])  # evo's formula, batched
    rpe_t = rpe_r = None
    if m > rpe_delta_frames:
        rpe_t, rpe_r = _rpe_stats(g_ev, e_al, rpe_delta_frames, Unit.frames)
    else:
        notes.append(f"RPE over {rpe_delta_frames} frames needs more than {m} matched poses")
    rpe_tm = rpe_rm = None
    if rpe_delta_m is not None:
        rpe_tm, rpe_rm = _rpe_stats(g_ev, e_al, float(rpe_delta_m), Unit.meters)
        if rpe_tm is None:
            notes.append(f"no pose pairs {rpe_delta_m} m apart for the RPE")
    return np.asarray(ape_t.error, dtype=np.float64), ape_rot, (rpe_t, rpe_r, rpe_tm, rpe_rm)
