"""Reading pose files (TUM, KITTI, EuRoC csv) and times files into :class:`.Trajectory`.

The formats and the shared rules (tolerances, NaN rows, orthonormalisation) are described
in :mod:`ecsv_recon.traj.io`, the module to import from. Rows are parsed into
``(lineno, fields)`` first (:func:`_parse_rows`) so that every error names its file line.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputError, UserError
from ..geometry import orthonormalize, rotation_error
from .trajectory import Trajectory

FORMATS = ("tum", "kitti", "euroc")
_EXTENSIONS = {".tum": "tum", ".kitti": "kitti", ".csv": "euroc"}
#: tolerance on ``| |q| - 1 |`` and on ``max |R^T R - I|`` (rows printed with few digits pass)
RIGID_TOL = 1e-2
#: larger camera positions (metres) are a typo or a corrupt file (UTM coordinates are ~1e7 m)
MAX_TRANSLATION_M = 1e9
_SPLIT = re.compile(r"[,\s]+")


def detect_format(path: str | Path) -> str:
    """``tum``/``kitti``/``euroc`` from the extension (``.tum``, ``.kitti``, ``.csv``), else
    from the first data row (8 columns TUM, 12 or 13 KITTI, >= 8 comma-separated EuRoC)."""
    path = Path(path)
    ext = _EXTENSIONS.get(path.suffix.lower())
    if ext is not None:
        return ext
    first = next((s for _, s in _data_lines(path)), None)
    if first is None:
        raise InputError("no pose rows", path)
    ncols = len([c for c in _SPLIT.split(first) if c])
    if "," in first and ncols >= 8:
        return "euroc"
    if "," not in first and ncols in (8, 12, 13):
        return "tum" if ncols == 8 else "kitti"
    raise InputError(
        f"cannot tell the trajectory format from a first row of {ncols} columns "
        "(expected 8 for TUM, 12 for KITTI, >= 8 comma-separated for EuRoC); pass the format",
        path,
    )


def _data_lines(path: Path) -> list[tuple[int, str]]:
    """``(lineno, stripped line)`` of the non-empty, non-comment lines of a UTF-8 text file
    (a leading byte-order mark is dropped); :class:`InputError` when it cannot be read."""
    if path.is_dir():
        raise InputError("is a directory, not a trajectory file", path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(f"is not UTF-8 text (byte {exc.start}: {exc.object[exc.start:exc.start + 1]!r}); "
                         "a trajectory file is text", path) from None
    except OSError as exc:
        raise InputError(f"cannot read trajectory ({exc.strerror or exc})", path) from None
    lines = ((i, line.strip()) for i, line in enumerate(text.splitlines(), 1))
    return [(i, s) for i, s in lines if s and not s.startswith("#")]


def read_trajectory(path: str | Path, fmt: str | None = None, times: str | Path | None = None) -> Trajectory:
    """Read a trajectory file (``fmt``: ``tum``, ``kitti``, ``euroc`` or None to detect).

    ``times``: for KITTI, a file with one timestamp (s) per pose row.
    Raises :class:`InputError` naming the file and line for non-numeric values, a wrong
    number of columns, a non-unit quaternion or non-rigid rotation, inf values or
    timestamps that do not strictly increase.
    """
    return _read(path, fmt, times)[0]


def _read(path: str | Path, fmt: str | None, times: str | Path | None) -> tuple[Trajectory, list[int]]:
    """:func:`read_trajectory` and the file line of each row."""
    path = Path(path)
    if path.is_dir():
        raise InputError("is a directory, not a trajectory file", path)
    if not path.is_file():
        raise InputError("is not a regular file" if path.exists() else "trajectory file does not exist", path)
    fmt = detect_format(path) if fmt is None else fmt.lower()
    if fmt not in FORMATS:
        raise UserError(f"unknown trajectory format '{fmt}' (choose from {', '.join(FORMATS)})")
    if times is not None and fmt != "kitti":
        raise UserError(f"a times file only applies to KITTI poses, not {fmt}: {path}")
    rows = _parse_rows(path, fmt)
    with np.errstate(all="ignore"):  # huge values: the checks below reject them, without numpy's warnings
        if fmt == "kitti":
            traj = _kitti_from_rows(path, rows, times)
        else:
            traj = _quat_from_rows(path, rows, fmt)
    traj.name = path.stem
    traj.source = path
    return traj, [r[0] for r in rows]


def read_kitti_poses(path: str | Path, expected: int | None = None, *, timestamps: np.ndarray | None = None,
                     allow_missing: bool = False) -> np.ndarray:
    """``(N, 4, 4)`` camera-to-world poses from a KITTI file (one row per frame, in order).

    ``expected``: the number of frames the rows belong to; any other row count is an
    :class:`InputError` (rows are matched to frames by position, so an extra or missing row
    would shift every pose after it). ``timestamps``: the frames' times; a 13-column file's
    first column must then be the frame index or that time. ``allow_missing``: accept
    ``nan`` rows (no pose); otherwise they are an error, as for a ground-truth file.
    """
    traj, linenos = _read(path, "kitti", None)
    path = Path(path)
    if not allow_missing and not traj.valid.all():
        i = int(np.nonzero(~traj.valid)[0][0])
        raise InputError(f"line {linenos[i]}: no pose (nan) in a file that must give every frame's pose", path)
    n = len(traj)
    if expected is not None and n != expected:
        raise InputError(f"has {n} pose rows but the sequence has {expected} frames "
                         "(one row per frame, in frame order)", path)
    if timestamps is not None and traj.timed:
        t = np.asarray(timestamps, dtype=np.float64)[:n]
        if not (np.allclose(traj.timestamps, np.arange(n), rtol=0, atol=1e-6)
                or np.allclose(traj.timestamps, t, rtol=0, atol=1e-4)):
            k = int(np.argmax(~np.isclose(traj.timestamps, t, rtol=0, atol=1e-4)))
            raise InputError(f"line {linenos[k]}: first column {traj.timestamps[k]:.6f} is neither the frame "
                             f"index nor the frame's timestamp ({t[k]:.6f} s)", path)
    return traj.T_wc


def read_timestamps(path: str | Path, expected: int | None = None, rows_of: str | Path | None = None) -> np.ndarray:
    """Timestamps (seconds, one per line, strictly increasing) of a times file.

    ``expected``: the number of frames (or pose rows) they belong to; another count is an
    :class:`InputError` naming the sequence's frames, or ``rows_of``'s rows (a pose file).
    """
    from ..io.text import read_text

    path = Path(path)
    try:
        t = np.array([float(x) for x in read_text(path, "times file").lstrip("\ufeff").split()], dtype=np.float64)
    except ValueError:
        raise InputError("timestamps are not numeric", path) from None
    if expected is not None and t.size != expected:
        owner = f"the sequence has {expected} frames" if rows_of is None else f"{rows_of} has {expected} pose rows"
        raise InputError(f"has {t.size} timestamps but {owner}", path)
    if not np.all(np.isfinite(t)):
        raise InputError("timestamps contain NaN or inf", path)
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        raise InputError(f"timestamps not strictly increasing at line {bad[0] + 2}", path)
    return t


def _parse_rows(path: Path, fmt: str) -> list[tuple[int, list[str]]]:
    """Split data lines into fields, checking the column count; ``(lineno, fields)``.

    TUM and KITTI rows are space-separated: a comma in one is an error (a ``.tum`` file
    holding EuRoC csv would otherwise be read with the wrong units and quaternion order).
    """
    out, header_seen = [], False
    for lineno, s in _data_lines(path):
        if fmt != "euroc" and "," in s:
            raise InputError(f"line {lineno}: comma-separated values, but {fmt.upper()} rows are separated by "
                             "spaces (comma-separated poses are EuRoC csv: pass that format)", path)
        fields = [f.strip() for f in s.split(",")] if fmt == "euroc" else s.split()
        if fmt == "euroc" and len(fields) == 1 and len(s.split()) > 1 and all(_is_number(f) for f in s.split()):
            raise InputError(f"line {lineno}: space-separated values, but EuRoC rows are separated by commas "
                             "(space-separated poses are TUM or KITTI: pass that format)", path)
        if fmt == "euroc" and not out and not header_seen and not any(_is_number(f) for f in fields):
            header_seen = True  # one header line without '#'
            continue
        n = len(fields)
        ok = {"tum": n == 8, "kitti": n in (12, 13), "euroc": n >= 8}[fmt]
        if not ok:
            want = {"tum": "8", "kitti": "12", "euroc": "at least 8"}[fmt]
            raise InputError(f"line {lineno}: expected {want} columns for {fmt.upper()}, found {n}", path)
        out.append((lineno, fields))
    if not out:
        raise InputError("no pose rows", path)
    return out


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _floats(path: Path, lineno: int, fields: list[str]) -> np.ndarray:
    try:
        vals = np.array([float(f) for f in fields], dtype=np.float64)
    except ValueError:
        raise InputError(f"line {lineno}: pose row is not numeric", path) from None
    if np.any(np.isinf(vals)):
        raise InputError(f"line {lineno}: pose row contains inf", path)
    return vals


def _check_translation(path: Path, lineno: int, p: np.ndarray) -> None:
    if np.abs(p).max() > MAX_TRANSLATION_M:
        raise InputError(f"line {lineno}: position out of range ({np.abs(p).max():g} m > {MAX_TRANSLATION_M:g} m)", path)


def _no_pose(path: Path, lineno: int, vals: np.ndarray) -> bool:
    """True for a row of NaN (no pose for this frame); a row mixing NaN and numbers is an error."""
    nan = np.isnan(vals)
    if nan.all():
        return True
    if nan.any():
        raise InputError(f"line {lineno}: pose row mixes nan and numbers (a frame without a pose is all nan)", path)
    return False


def _check_times(path: Path, t: np.ndarray, linenos: list[int]) -> None:
    if np.any(np.isnan(t)):
        i = int(np.nonzero(np.isnan(t))[0][0])
        raise InputError(f"line {linenos[i]}: timestamp is NaN", path)
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        raise InputError(f"line {linenos[bad[0] + 1]}: timestamps are not strictly increasing", path)


def _quat_from_rows(path: Path, rows: list[tuple[int, list[str]]], fmt: str) -> Trajectory:
    n = len(rows)
    t = np.empty(n)
    T = np.full((n, 4, 4), np.nan)
    linenos = [r[0] for r in rows]
    for i, (lineno, fields) in enumerate(rows):
        if fmt == "euroc":
            try:
                t[i] = int(fields[0]) * 1e-9  # exact integer nanoseconds
            except ValueError:
                t[i] = _floats(path, lineno, fields[:1])[0] * 1e-9
            vals = _floats(path, lineno, fields[1:8])
            p, q = vals[:3], vals[[4, 5, 6, 3]]  # w x y z -> x y z w
        else:
            vals = _floats(path, lineno, fields)
            t[i], p, q = vals[0], vals[1:4], vals[4:8]
            vals = vals[1:]
        if _no_pose(path, lineno, vals):
            continue
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > RIGID_TOL:
            raise InputError(f"line {lineno}: quaternion is not unit length (|q| = {norm:.6g})", path)
        _check_translation(path, lineno, p)
        T[i] = np.eye(4)
        T[i, :3, :3] = Rotation.from_quat(q / norm).as_matrix()
        T[i, :3, 3] = p
    _check_times(path, t, linenos)
    return Trajectory(t, T, timed=True)


def _kitti_from_rows(path: Path, rows: list[tuple[int, list[str]]], times: str | Path | None) -> Trajectory:
    n = len(rows)
    T = np.full((n, 4, 4), np.nan)
    stamps = np.empty(n)
    linenos = [r[0] for r in rows]
    prefixed = len(rows[0][1]) == 13  # some tools prefix a timestamp
    for i, (lineno, fields) in enumerate(rows):
        if len(fields) != len(rows[0][1]):
            raise InputError(
                f"line {lineno}: {len(fields)} columns, but the first row has {len(rows[0][1])}", path
            )
        vals = _floats(path, lineno, fields)
        if prefixed:
            stamps[i], vals = vals[0], vals[1:]
        if _no_pose(path, lineno, vals):
            continue
        M = np.eye(4)
        M[:3, :] = vals.reshape(3, 4)
        err = rotation_error(M[:3, :3])
        if err > RIGID_TOL:
            raise InputError(f"line {lineno}: not a rigid pose (rotation error {err:.3g})", path)
        _check_translation(path, lineno, M[:3, 3])
        M[:3, :3] = orthonormalize(M[:3, :3])
        T[i] = M
    if times is not None:
        t = read_timestamps(times, n, rows_of=path)
        return Trajectory(t, T, timed=True)
    if prefixed:
        _check_times(path, stamps, linenos)
        return Trajectory(stamps, T, timed=True)
    return Trajectory(np.arange(n, dtype=np.float64), T, timed=False)
