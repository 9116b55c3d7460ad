"""Property-based tests (hypothesis) over malformed input files, run through the CLI in
process (issue #16).

Each strategy makes a copy of a small valid sequence (or trajectory, or config) with one
file broken in a way that must be refused: calibration rows, ``rig.yaml``, ``times.txt``,
GT poses in KITTI form (the sequence's ``poses.txt``) and TUM/KITTI/EuRoC form (``eval-traj``),
truncated, garbage, wrongly sized or wrongly typed images, config YAML and ``--set`` values.
Every case must end with:

- exit status 2;
- exactly one line on stderr (file descriptor 2, so C libraries' writes count too), which
  starts with ``ecsv-recon: error:`` and names the broken file (``--set`` for overrides);
- no traceback, no warning text (numpy's ``RuntimeWarning``, ``libpng error``, ...);
- nothing written that looks complete (no ``stages/*.json`` for ``fuse``, no output file).

The default set runs a fixed, derandomised number of examples per property (well under a
minute in all); ``-m slow`` runs the same properties with at least 5,000 cases in all.
"""

from __future__ import annotations

import io
import os
import shutil
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from ecsv_recon_cli.main import main  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "kitti06_f000-019"
FRAMES = 3

#: examples per property: (default set, slow set); the slow column sums to >= 5,000
BUDGET = {
    "calib": (60, 1000), "kitti_calib": (30, 500), "rig": (50, 1000), "times": (50, 800),
    "gt_kitti": (60, 1000), "traj": (60, 1000), "image": (50, 800), "config": (40, 500), "set": (40, 500),
}
assert sum(s for _, s in BUDGET.values()) >= 5000

BAD_TOKENS = ["abc", "1.2.3", "--", "0x1g", "nan", "inf", "-inf", "1e999", "NaN", "", "\x00", "１"]
NOISE = ("Traceback", "Warning", "warning", "libpng", "RuntimeWarning", "overflow", "Corrupt", "[ WARN")


# ----------------------------------------------------------------------------- helpers


def run_cli(args: list[str]) -> tuple[int, str, str]:
    """Run ``main(args)`` in process; return (exit status, stdout, stderr) captured at the
    file-descriptor level, so writes of C libraries to fd 2 are seen too."""
    out_f, err_f = tempfile.TemporaryFile(), tempfile.TemporaryFile()
    saved = os.dup(1), os.dup(2)
    old = sys.stdout, sys.stderr
    sys.stdout.flush(), sys.stderr.flush()
    os.dup2(out_f.fileno(), 1)
    os.dup2(err_f.fileno(), 2)
    sys.stdout = io.TextIOWrapper(os.fdopen(os.dup(1), "wb"), write_through=True)
    sys.stderr = io.TextIOWrapper(os.fdopen(os.dup(2), "wb"), write_through=True)
    code = 0
    try:
        main(list(args))
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        sys.stdout.flush(), sys.stderr.flush()
        sys.stdout.close(), sys.stderr.close()
        sys.stdout, sys.stderr = old
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        os.close(saved[0]), os.close(saved[1])
    texts = []
    for f in (out_f, err_f):
        f.seek(0)
        texts.append(f.read().decode("utf-8", "replace"))
        f.close()
    return code, texts[0], texts[1]


def assert_one_line_error(args: list[str], names: str | Path, run_dir: Path | None = None) -> str:
    code, out, err = run_cli(args)
    lines = [l for l in err.splitlines() if l.strip()]
    context = f"args {args}\nstderr:\n{err[-3000:]}\nstdout:\n{out[-1000:]}"
    assert code == 2, context
    assert len(lines) == 1, context
    line = lines[0]
    assert line.startswith("ecsv-recon: error: "), context
    assert str(names) in line, f"the message does not name {names}: {context}"
    for word in NOISE:
        assert word not in err, context
    if run_dir is not None and run_dir.exists():
        done = list((run_dir / "stages").glob("*.json")) if (run_dir / "stages").is_dir() else []
        assert not done, f"a stage record was written: {done}; {context}"
        assert not [p for p in run_dir.rglob("*") if ".tmp" in p.name], context
    return line


def both(name: str, strategy: st.SearchStrategy) -> Callable:
    """Decorator: the property as a fast test (default set) and a slow one (``-m slow``)."""

    def wrap(body: Callable) -> tuple[Callable, Callable]:
        fast_n, slow_n = BUDGET[name]
        common = dict(derandomize=True, database=None, deadline=None,
                      suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                             HealthCheck.function_scoped_fixture])
        fast = settings(max_examples=fast_n, **common)(given(strategy)(body))
        slow = pytest.mark.slow(settings(max_examples=slow_n, **common)(given(strategy)(body)))
        return fast, slow

    return wrap


def _fresh() -> Path:
    return Path(tempfile.mkdtemp(prefix="fuzz-", dir=_WORK))


_WORK = Path(tempfile.mkdtemp(prefix="ecsv-fuzz-"))


def _plain_base() -> Path:
    """3 frames of the bundled example in the plain layout (built once)."""
    base = _WORK / "plain_base"
    if not base.is_dir():
        for side in ("image_l", "image_r"):
            (base / side).mkdir(parents=True)
            for i in range(FRAMES):
                shutil.copy(EXAMPLE / side / f"{i:06d}.png", base / side)
        shutil.copy(EXAMPLE / "calib.txt", base)
        (base / "times.txt").write_text("".join(l + "\n" for l in (EXAMPLE / "times.txt").read_text().split()[:FRAMES]))
        (base / "poses.txt").write_text("".join(l + "\n" for l in (EXAMPLE / "poses.txt").read_text().splitlines()[:FRAMES]))
    return base


def _generic_base() -> Path:
    base = _WORK / "generic_base"
    if not base.is_dir():
        from ecsv_recon.synth import get_preset, render_sequence

        render_sequence(base, get_preset("tiny", frames=FRAMES), seed=0)
    return base


def _copy(base: Path, link_images: bool = True) -> Path:
    """A copy of ``base`` whose image folders are symlinked unless they are to be broken."""
    dst = _fresh() / "seq"
    dst.mkdir()
    for p in base.iterdir():
        if p.is_dir() and link_images:
            os.symlink(p, dst / p.name)
        elif p.is_dir():
            shutil.copytree(p, dst / p.name)
        else:
            shutil.copy(p, dst / p.name)
    return dst


# ----------------------------------------------------------------------------- strategies

def _mutate_rows(rows: list[list[str]], draw, n_cols: int, extra_columns_ok: bool = False,
                 first_huge_col: int = 0) -> list[list[str]]:
    """One certain fault in rows of numbers: a bad token, a row too short/long, a row gone.

    ``extra_columns_ok``: the format ignores columns beyond ``n_cols`` (EuRoC csv), so a
    longer row is no fault there. ``first_huge_col``: a huge number goes in this column or a
    later one (1 for timestamped rows: a huge last timestamp is a valid one).
    """
    rows = [list(r) for r in rows]
    kinds = ["token", "short", "drop", "huge"] + ([] if extra_columns_ok else ["long"])
    kind = draw(st.sampled_from(kinds))
    r = draw(st.integers(0, len(rows) - 1))
    if kind == "token":
        c = draw(st.integers(0, len(rows[r]) - 1))
        tok = draw(st.sampled_from(BAD_TOKENS) | st.text(st.characters(blacklist_categories=("Cs",)), min_size=1,
                                                         max_size=6).filter(lambda t: not _is_float(t)))
        rows[r][c] = tok.replace("\n", "x").replace("\r", "x")
        if not rows[r][c].strip():  # an empty or blank token makes the row short instead
            del rows[r][c]
    elif kind == "short":
        k = draw(st.integers(1, len(rows[r])))
        rows[r] = rows[r][: len(rows[r]) - k]
        if not rows[r]:
            rows[r] = ["x"]
    elif kind == "long":
        rows[r] = rows[r] + [repr(draw(st.floats(-10, 10)))] * draw(st.integers(1, 4))
    elif kind == "drop":
        del rows[r]
    else:  # a number far out of any physical range
        c = draw(st.integers(first_huge_col, len(rows[r]) - 1))
        rows[r][c] = repr(draw(st.sampled_from([1e300, -1e300, 1e200, 3e38, -7e15, 1e13])))
    return rows


def _is_float(t: str) -> bool:
    try:
        return np.isfinite(float(t)) and abs(float(t)) < 1e6 and t.strip() == t and " " not in t
    except ValueError:
        return False


@st.composite
def bad_calib(draw):
    rows = [l.split() for l in (EXAMPLE / "calib.txt").read_text().splitlines() if l.strip()]
    kind = draw(st.sampled_from(["rows", "rows", "rows", "empty", "binary", "fx", "intrinsics"]))
    if kind == "rows":
        rows = _mutate_rows(rows, draw, 12)
        if rows and all(len(r) == 12 and all(_is_float(x) for x in r) for r in rows) and len(rows) >= 2:
            rows[0][0] = "bad"  # the mutation happened to leave valid rows: make it certain
        return "\n".join(" ".join(r) for r in rows).encode()
    if kind == "empty":
        return draw(st.sampled_from([b"", b"\n\n", b"   \n"]))
    if kind == "binary":
        return draw(st.binary(min_size=1, max_size=200).filter(lambda b: not b.strip().isdigit()))
    if kind == "fx":
        v = draw(st.floats(-1e4, 0))
        for r in rows[:2]:
            r[0] = repr(v)
        return "\n".join(" ".join(r) for r in rows).encode()
    # different left/right intrinsics: not rectified
    c = draw(st.sampled_from([0, 2, 5, 6]))
    rows[1][c] = repr(float(rows[1][c]) + draw(st.floats(0.5, 100)))
    return "\n".join(" ".join(r) for r in rows).encode()


@both("calib", bad_calib())
def _calib(data: bytes):
    seq = _copy(_plain_base())
    (seq / "calib.txt").write_bytes(data)
    assert_one_line_error(["info", str(seq)], seq / "calib.txt")


test_calib_fast, test_calib_slow = _calib


@st.composite
def bad_kitti_calib(draw):
    rows = [l.split() for l in (EXAMPLE / "calib.txt").read_text().splitlines() if l.strip()]
    rows = _mutate_rows(rows, draw, 12)
    if len(rows) >= 2 and all(len(r) == 12 and all(_is_float(x) for x in r) for r in rows):
        rows[1] = rows[1][:5]
    labels = draw(st.sampled_from([["P0:", "P1:"], ["P0:", "P2:"], ["P0 :", "P1 :"]]))
    return "\n".join(f"{labels[min(k, 1)]} {' '.join(r)}" for k, r in enumerate(rows)).encode()


@both("kitti_calib", bad_kitti_calib())
def _kitti_calib(data: bytes):
    base = _plain_base()
    seq = _fresh() / "seq"
    seq.mkdir()
    os.symlink(base / "image_l", seq / "image_0")
    os.symlink(base / "image_r", seq / "image_1")
    shutil.copy(base / "times.txt", seq)
    (seq / "calib.txt").write_bytes(data)
    assert_one_line_error(["info", str(seq)], seq / "calib.txt")


test_kitti_calib_fast, test_kitti_calib_slow = _kitti_calib


@st.composite
def bad_rig(draw):
    rig = yaml.safe_load((_generic_base() / "rig.yaml").read_text())
    kind = draw(st.sampled_from(["yaml", "binary", "missing", "type", "value", "size", "shape", "nonfinite"]))
    if kind == "yaml":
        return draw(st.sampled_from([b"image_size: [160, 120\n", b"left: {K: [1, 2\n", b"\t- a: b\n  c", b": :\n- x",
                                     b"[1, 2, 3]\n", b"just a string\n", b"42\n", b"", b"null\n"]))
    if kind == "binary":
        return b"\xff\xfe" + draw(st.binary(max_size=100))
    if kind == "missing":
        del rig[draw(st.sampled_from(["left", "right", "image_size", "T_right_left"]))]  # the required keys
    elif kind == "type":
        key = draw(st.sampled_from(["image_size", "left", "right", "T_right_left"]))
        rig[key] = draw(st.sampled_from(["abc", 3.5, [1, 2], {"a": 1}, None, True, [[1, 2], [3]]]))
    elif kind == "value":
        what = draw(st.sampled_from(["fx", "baseline", "width", "height", "rotation", "huge"]))
        if what == "fx":
            rig["left"]["K"][0][0] = draw(st.floats(-1e3, 0))
        elif what == "baseline":
            rig["T_right_left"][0][3] = draw(st.floats(0, 10))  # right camera left of the left one
        elif what in ("width", "height"):
            rig["image_size"][0 if what == "width" else 1] = draw(st.integers(-5, 0))
        elif what == "rotation":
            rig["T_right_left"][0][0] = draw(st.floats(1.5, 5))
        else:  # a number no calibration has (overflows numpy on the way)
            m = draw(st.sampled_from([("left", "K", 0, 2), ("right", "K", 1, 2), ("T_right_left", None, 0, 3),
                                      ("left", "K", 0, 0)]))
            v = draw(st.sampled_from([1e300, -1e300, 3e38, 1e15]))
            if m[1] is None:
                rig[m[0]][m[2]][m[3]] = v
            else:
                rig[m[0]][m[1]][m[2]][m[3]] = v
    elif kind == "size":  # the images are 160x120
        rig["image_size"] = [draw(st.integers(1, 159)), 120] if draw(st.booleans()) else [160, draw(st.integers(121, 999))]
    elif kind == "shape":
        rig["left"]["K"] = draw(st.sampled_from([[[1, 0], [0, 1]], [1, 2, 3], [[1, 2, 3]] * 4]))
    else:
        side = draw(st.sampled_from(["left", "right"]))
        rig[side]["K"][0][2] = draw(st.sampled_from([float("nan"), float("inf"), 1e308 * 10]))
    return yaml.safe_dump(rig).encode()


@both("rig", bad_rig())
def _rig(data: bytes):
    seq = _copy(_generic_base())
    (seq / "rig.yaml").write_bytes(data)
    assert_one_line_error(["info", str(seq)], seq / "rig.yaml")


test_rig_fast, test_rig_slow = _rig


@st.composite
def bad_times(draw):
    t = [float(x) for x in (_plain_base() / "times.txt").read_text().split()]
    kind = draw(st.sampled_from(["count", "token", "order", "nonfinite", "binary"]))
    if kind == "count":
        k = draw(st.sampled_from([0, 1, 2, 4, 5, 21]))
        t = (t + [t[-1] + 0.1 * (i + 1) for i in range(30)])[:k]
        return "".join(f"{x:.6f}\n" for x in t).encode()
    lines = [f"{x:.6f}" for x in t]
    i = draw(st.integers(0, len(lines) - 1))
    if kind == "token":
        lines[i] = draw(st.sampled_from(["abc", "1.2.3", "0,1", "--", "1e", "t=0.1"]))
    elif kind == "order":
        j = draw(st.integers(0, len(lines) - 1).filter(lambda j: j != i))
        lines[j] = lines[i]  # a repeated time: not strictly increasing
    elif kind == "nonfinite":
        lines[i] = draw(st.sampled_from(["nan", "inf", "-inf", "1e999"]))
    else:
        return b"\xff\xfe\x00" + draw(st.binary(max_size=50))
    return ("\n".join(lines) + "\n").encode()


@both("times", bad_times())
def _times(data: bytes):
    seq = _copy(_plain_base())
    (seq / "times.txt").write_bytes(data)
    assert_one_line_error(["info", str(seq)], seq / "times.txt")


test_times_fast, test_times_slow = _times


@st.composite
def bad_gt_kitti(draw):
    rows = [l.split() for l in (_plain_base() / "poses.txt").read_text().splitlines() if l.strip()]
    kind = draw(st.sampled_from(["duplicate", "drop", "extra", "rows", "rigid", "partial_nan", "binary", "prefix"]))
    if kind == "duplicate":  # the case: one row repeated in the middle
        i = draw(st.integers(0, len(rows) - 1))
        rows.insert(i, list(rows[i]))
    elif kind == "drop":
        del rows[draw(st.integers(0, len(rows) - 1))]
    elif kind == "extra":
        rows += [rows[-1]] * draw(st.integers(1, 3))
    elif kind == "rows":
        rows = _mutate_rows(rows, draw, 12)
        if len(rows) == FRAMES and all(len(r) == 12 and all(_is_float(x) for x in r) for r in rows):
            rows[0][0] = "x"
    elif kind == "rigid":
        i = draw(st.integers(0, len(rows) - 1))
        rows[i][draw(st.sampled_from([0, 1, 2, 4, 5, 6, 8, 9, 10]))] = repr(draw(st.floats(1.2, 50)))
    elif kind == "partial_nan":
        i = draw(st.integers(0, len(rows) - 1))
        rows[i][draw(st.integers(0, 11))] = "nan"
    elif kind == "binary":
        return b"\xff" + draw(st.binary(max_size=80))
    else:  # a 13th column that is neither the frame index nor the time
        off = draw(st.floats(5, 1e4))
        rows = [[repr(off + k)] + r for k, r in enumerate(rows)]
    return "\n".join(" ".join(r) for r in rows).encode()


@both("gt_kitti", bad_gt_kitti())
def _gt_kitti(data: bytes):
    seq = _copy(_plain_base())
    (seq / "poses.txt").write_bytes(data)
    assert_one_line_error(["info", str(seq)], seq / "poses.txt")


test_gt_kitti_fast, test_gt_kitti_slow = _gt_kitti


def _good_traj(fmt: str) -> str:
    from ecsv_recon.traj.io import Trajectory, format_trajectory
    from ecsv_recon.traj.synthetic import drive_trajectory

    tr = drive_trajectory(n=8, length_m=5.0, seed=1)
    return format_trajectory(Trajectory(tr.timestamps + 10.0, tr.T_wc), fmt)


@st.composite
def bad_traj(draw):
    fmt = draw(st.sampled_from(["tum", "kitti", "euroc"]))
    sep = "," if fmt == "euroc" else " "
    text = _good_traj(fmt)
    head = [l for l in text.splitlines() if l.startswith("#")]
    rows = [l.split(sep) for l in text.splitlines() if l and not l.startswith("#")]
    kind = draw(st.sampled_from(["rows", "quat", "order", "partial_nan", "binary", "inf"]))
    if kind == "rows":
        rows = _mutate_rows(rows, draw, len(rows[0]), extra_columns_ok=fmt == "euroc",
                            first_huge_col=0 if fmt == "kitti" else 1)
        if fmt == "kitti" and all(len(r) == 12 and all(_is_float(x) for x in r) for r in rows):
            rows[0][0] = "x"
        if fmt != "kitti" and all(len(r) == len(_good_traj(fmt).splitlines()[1].split(sep))
                                  and all(_is_float(x) or x.isdigit() for x in r) for r in rows):
            rows[0][1] = "x"
    elif kind == "quat" and fmt != "kitti":
        i = draw(st.integers(0, len(rows) - 1))
        c = 4 + draw(st.integers(0, 3))
        rows[i][c] = repr(float(rows[i][c]) + draw(st.sampled_from([0.5, -3.0, 2.0, 10.0])))
    elif kind == "quat":  # kitti: a rotation that is not one
        rows[draw(st.integers(0, len(rows) - 1))][0] = repr(draw(st.floats(1.5, 9)))
    elif kind == "order" and fmt != "kitti":
        i = draw(st.integers(1, len(rows) - 1))
        rows[i][0] = rows[i - 1][0]
    elif kind == "order":
        rows = [[str(k if k != 3 else 1)] + r for k, r in enumerate(rows)]  # 13 columns, index repeats
    elif kind == "partial_nan":
        i = draw(st.integers(0, len(rows) - 1))
        c = draw(st.integers(1, len(rows[i]) - 1)) if fmt != "kitti" else draw(st.integers(0, 11))
        rows[i][c] = "nan"
    elif kind == "inf":
        i = draw(st.integers(0, len(rows) - 1))
        rows[i][draw(st.integers(1, 3))] = draw(st.sampled_from(["inf", "-inf", "1e999"]))
    else:
        return fmt, b"\xff\xfe" + draw(st.binary(max_size=80))
    return fmt, ("\n".join(head + [sep.join(r) for r in rows]) + "\n").encode()


_GOOD_GT: dict[str, Path] = {}


@both("traj", bad_traj())
def _traj(case):
    fmt, data = case
    d = _fresh()
    ext = {"tum": "tum", "kitti": "kitti", "euroc": "csv"}[fmt]
    good = d / f"good.{ext}"
    good.write_text(_good_traj(fmt))
    bad = d / f"bad.{ext}"
    bad.write_bytes(data)
    # the broken file as the estimate, then as the ground truth
    assert_one_line_error(["eval-traj", str(bad), str(good), "--est-format", fmt], bad)
    assert_one_line_error(["eval-traj", str(good), str(bad), "--gt-format", fmt], bad)


test_traj_fast, test_traj_slow = _traj


@st.composite
def bad_image(draw):
    path = _plain_base() / "image_l" / "000000.png"
    raw = path.read_bytes()
    kind = draw(st.sampled_from(["truncate", "truncate", "garbage", "empty", "size", "corrupt", "depth"]))
    if kind == "truncate":
        return kind, raw[: draw(st.integers(1, len(raw) - 13))]  # without IEND at least
    if kind == "garbage":
        return kind, draw(st.binary(min_size=1, max_size=500))
    if kind == "empty":
        return kind, b""
    if kind == "size":
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        h, w = img.shape[:2]
        nw, nh = draw(st.sampled_from([(w - 1, h), (w, h + 3), (w // 2, h // 2), (8, 8)]))
        return kind, cv2.imencode(".png", cv2.resize(img, (nw, nh)))[1].tobytes()
    if kind == "depth":  # a colour frame among grey ones, or a pixel type we do not read
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if draw(st.booleans()):
            return kind, cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))[1].tobytes()
        return kind, cv2.imencode(".tiff", img.astype(np.int16))[1].tobytes()
    # bytes flipped inside the image data (past the PNG signature and header)
    b = bytearray(raw)
    for _ in range(draw(st.integers(1, 8))):
        i = draw(st.integers(33, len(b) - 1))
        b[i] ^= draw(st.integers(1, 255))
    return kind, bytes(b)


@both("image", bad_image())
def _image(case):
    kind, data = case
    seq = _copy(_plain_base(), link_images=False)
    frame = seq / "image_l" / "000002.png"  # not the first frame: info must decode them all
    frame.write_bytes(data)
    if kind == "corrupt":
        code, out, err = run_cli(["info", str(seq)])
        if code == 0:
            # a flipped byte can land where the decoder does not look (ancillary data): then
            # the image is fine, and nothing may be printed on stderr
            assert not err.strip(), err[-2000:]
            return
    # a wrong size is reported for the pair (either view's file): the frame's name is given
    assert_one_line_error(["info", str(seq)], frame if kind != "size" else "000002.png")


test_image_fast, test_image_slow = _image


CONFIG_KEYS = ["ingest.width", "ingest.height", "poses.backend", "ttt.epochs", "ttt.enabled", "fusion.voxel_size",
               "export.report", "depth.backend"]


def _known_keys() -> dict[str, set[str]]:
    import dataclasses

    from ecsv_recon.config import Config

    cfg = Config()
    return {f.name: {g.name for g in dataclasses.fields(getattr(cfg, f.name))}
            for f in dataclasses.fields(cfg) if dataclasses.is_dataclass(getattr(cfg, f.name))}


#: keys of a known type: a value of another type must be refused
TYPED = {"ingest.width": int, "ingest.height": int, "ttt.epochs": int, "fusion.voxel_size": float,
         "ttt.enabled": bool, "export.report": bool, "flow.enabled": bool}
#: words YAML 1.1 reads as booleans, null or special floats (they would be valid values)
YAML_WORDS = {"y", "n", "yes", "no", "on", "off", "true", "false", "null", "nan", "inf", "none"}
WORDS = st.text(alphabet="abcdefghijklmnopqrstuvwxyz_", min_size=2, max_size=10).filter(
    lambda t: t not in YAML_WORDS and not t.startswith("_"))


def _wrong_value(draw, key: str):
    """A value YAML parses to something other than the key's type."""
    tp = TYPED[key]
    choices = [WORDS, st.lists(st.integers(), min_size=1, max_size=3),
               st.dictionaries(WORDS, st.integers(), min_size=1, max_size=2)]
    if tp is bool:
        choices.append(st.integers(2, 10**6))
        choices.append(st.floats(0.1, 1e3))
    if tp is int:
        choices.append(st.floats(0.1, 1e3).filter(lambda v: v != int(v)))
    return draw(st.one_of(*choices))


@st.composite
def bad_config(draw):
    known = _known_keys()
    kind = draw(st.sampled_from(["yaml", "section", "key", "type", "mapping", "binary"]))
    if kind == "binary":
        return draw(st.binary(min_size=1, max_size=200).filter(lambda b: _not_utf8(b)))
    if kind == "yaml":
        return draw(st.sampled_from([b"ingest: {width: 3\n", b"ttt:\n  epochs: [1\n", b"\t- a", b"a: b: c\n",
                                     b"ingest:\n  width: 3\n bad indent: 1\n", b"{[}\n"]))
    if kind == "section":
        return yaml.safe_dump({draw(WORDS.filter(lambda w: w not in known and w != "preset")): {"a": 1}}).encode()
    if kind == "key":
        sec = draw(st.sampled_from(sorted(known)))
        return yaml.safe_dump({sec: {draw(WORDS.filter(lambda w: w not in known[sec])): 1}}).encode()
    if kind == "mapping":
        sec = draw(st.sampled_from(sorted(known)))
        return draw(st.sampled_from([b"[1, 2]\n", b"just text\n", b"42\n", f"{sec}: 5\n".encode(),
                                     f"{sec}: [1, 2]\n".encode()]))
    key = draw(st.sampled_from(sorted(TYPED)))
    sec, k = key.split(".")
    return yaml.safe_dump({sec: {k: _wrong_value(draw, key)}}).encode()


def _not_utf8(b: bytes) -> bool:
    try:
        b.decode("utf-8")
    except UnicodeDecodeError:
        return True
    return False


@both("config", bad_config())
def _config(data: bytes):
    d = _fresh()
    cfg = d / "bad.yaml"
    cfg.write_bytes(data)
    run = d / "run"
    assert_one_line_error(["fuse", str(_generic_base()), "-o", str(run), "--config", str(cfg), "--until", "ingest"],
                          cfg, run)


test_config_fast, test_config_slow = _config


@st.composite
def bad_set(draw):
    known = _known_keys()
    kind = draw(st.sampled_from(["form", "section", "key", "type"]))
    if kind == "form":
        return draw(st.sampled_from(["ingest.width", "width=3", "=3", "ingest=3", ".=1", "a.b.c.d=1"])
                    | WORDS.map(lambda w: f"{w}=1") | WORDS.map(lambda w: f"ingest.{w}"))
    if kind == "section":
        return f"{draw(WORDS.filter(lambda w: w not in known))}.width=1"
    if kind == "key":
        sec = draw(st.sampled_from(sorted(known)))
        return f"{sec}.{draw(WORDS.filter(lambda w: w not in known[sec]))}=1"
    key = draw(st.sampled_from(sorted(TYPED)))
    value = _wrong_value(draw, key)
    text = value if isinstance(value, str) else yaml.safe_dump(value, default_flow_style=True).strip()
    if text.endswith("..."):
        text = text[:-3].strip()
    return f"{key}={text}"


@both("set", bad_set())
def _set(item: str):
    run = _fresh() / "run"
    assert_one_line_error(["fuse", str(_generic_base()), "-o", str(run), "--set", item, "--until", "ingest"],
                          "--set", run)


test_set_fast, test_set_slow = _set


def teardown_module(module):
    shutil.rmtree(_WORK, ignore_errors=True)
