"""The run report: ``report.html`` (one self-contained file: images inlined as base64 PNG,
the interactive 3D view's script and scene inlined) and ``report.md`` (images in
``report_assets/``).

Contents: run summary, stage table (each stage done or disabled, with the seconds of the run
that made its outputs: the report belongs to the cached export stage, so it cannot say which
stages a later call reused; the terminal and ``batch.json`` say), pose metrics against ground
truth when the sequence has it, depth metrics against GT depth (from
:mod:`ecsv_recon.metrics.depth`), consistency share kept, mesh size and mesh-vs-cloud
agreement, mesh F-score / Chamfer against a GT mesh when the source has ``gt_mesh.ply``,
a trajectory plot, depth previews (inverse depth on one robust range per clip with a
colour bar in metres, the change TTT made, the confidence), per-frame depth figures
(depth boundaries and temporal consistency, where GT exists), the interactive 3D view
(:mod:`ecsv_recon.export.viewer`; HTML only) and a static thumbnail ray cast offscreen with
Open3D (no display) from a viewpoint chosen from the camera path.
"""

from __future__ import annotations

import base64
import html
import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_write_bytes, atomic_write_text

REPORT_FILES = ("report.html", "report.md", "report.json")
"""The report's files in the run folder, in the order :func:`write_report` writes them."""
REPORT_ASSETS = "report_assets"
"""Its folder of PNG figures (the Markdown report's images)."""


@dataclass
class ReportData:
    """Everything the report shows (plain data + PNG bytes).

    ``viewer``: the 3D scene (:func:`ecsv_recon.export.viewer.scene_payload`) shown
    interactively in ``report.html``, or None.
    """

    title: str
    summary: list[tuple[str, str]]
    stages: list[dict]
    tables: dict[str, list[list[str]]] = field(default_factory=dict)
    figures: dict[str, bytes] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    metrics: dict = field(default_factory=dict)
    viewer: dict | None = None
    captions: dict[str, str] = field(default_factory=dict)
    """Figure captions that replace the defaults (:data:`CAPTIONS`)."""


def _png(fig) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def robust_depth_range(maps: list[np.ndarray], lo_pct: float = 2.0, hi_pct: float = 98.0,
                       max_samples: int = 200_000) -> tuple[float, float]:
    """``(near, far)`` metres: the ``lo_pct`` / ``hi_pct`` percentiles of the valid depth of
    ``maps`` together (one range for the whole clip, so frames compare)."""
    vals = [m[np.isfinite(m) & (m > 0)] for m in maps]
    v = np.concatenate(vals) if vals else np.zeros(0)
    if v.size == 0:
        return 1.0, 10.0
    if v.size > max_samples:
        v = v[np.linspace(0, v.size - 1, max_samples).astype(np.int64)]
    near, far = np.percentile(v, [lo_pct, hi_pct])
    near = max(float(near), 1e-3)
    return near, max(float(far), near * 1.5)


def _metre_ticks(near: float, far: float) -> list[float]:
    """Round metre values between ``near`` and ``far`` (1-2-5 steps), ends included."""
    nice = [m * 10.0**e for e in range(-2, 5) for m in (1, 2, 5)]
    span = 1.0 / near - 1.0 / far  # ticks sit on an inverse-depth axis: keep labels apart there
    inner = [t for t in nice if near < t < far and min(1.0 / near - 1.0 / t, 1.0 / t - 1.0 / far) > 0.1 * span]
    return [near] + inner + [far]


def _fmt_m(x: float) -> str:
    return f"{x:.2g}" if x < 10 else f"{x:.0f}"


def _inverse_depth_image(ax, d: np.ndarray, near: float, far: float):
    """Show depth ``d`` coloured by inverse depth on ``[1/far, 1/near]`` (near = warm)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(np.isfinite(d) & (d > 0), 1.0 / d, np.nan)
    cmap = _plt().get_cmap("turbo").with_extremes(bad="#808080")
    return ax.imshow(inv, cmap=cmap, vmin=1.0 / far, vmax=1.0 / near, interpolation="nearest")


def _metre_colorbar(fig, im, axes, near: float, far: float, label: str = "depth (m), inverse-depth scale"):
    cb = fig.colorbar(im, ax=axes, location="bottom", fraction=0.05, aspect=40, pad=0.02)
    ticks = _metre_ticks(near, far)
    cb.set_ticks([1.0 / t for t in ticks])
    cb.set_ticklabels([_fmt_m(t) for t in ticks])
    cb.ax.tick_params(labelsize=7)
    cb.set_label(label, fontsize=8)
    return cb


def _col_width(w: int) -> float:
    return float(np.clip(w / 100.0, 2.4, 4.0))


def depth_preview_figure(rows: list[dict], depth_range: tuple[float, float]) -> bytes:
    """Grid, one row per frame: ``left`` image, ``initial`` depth D0, ``ttt`` depth (if
    any), ``diff`` = relative change after minus before TTT (``(D_ttt - D0) / D0``, %) and
    ``score`` = confidence (consistency score: agreeing / seen neighbours; pixels the
    consistency check rejected, ``mask`` False, dimmed). Depth is coloured by inverse depth
    on ``depth_range`` (one per clip, :func:`robust_depth_range`), the colour bar in metres.
    """
    plt = _plt()
    near, far = depth_range
    have = {c for r in rows for c in r}
    cols = [c for c in ("left", "initial", "ttt", "diff", "score") if c in have or (c == "diff" and "ttt" in have)]
    h, w = rows[0]["left"].shape[:2]
    cw = _col_width(w)
    fig, axes = plt.subplots(len(rows), len(cols), figsize=(cw * len(cols), len(rows) * cw * h / w + 1.1),
                             squeeze=False, constrained_layout=True)
    titles = {"left": "left image", "initial": "initial depth D0", "ttt": "after TTT",
              "diff": "after TTT - D0\n(% of D0)", "score": "consistency\n(dimmed: not fused)"}
    diffs = {}
    if "diff" in cols:
        for r, row in enumerate(rows):
            if "ttt" in row:
                a, b = row["initial"], row["ttt"]
                with np.errstate(divide="ignore", invalid="ignore"):
                    diffs[r] = np.where((a > 0) & (b > 0) & np.isfinite(a) & np.isfinite(b), (b - a) / a * 100, np.nan)
        vals = np.concatenate([np.abs(x[np.isfinite(x)]) for x in diffs.values()] or [np.zeros(1)])
        span = float(max(np.percentile(vals, 98) if vals.size else 1.0, 0.5))
    last = {}
    for r, row in enumerate(rows):
        for c, name in enumerate(cols):
            ax = axes[r][c]
            ax.set_xticks([])
            ax.set_yticks([])
            for s in ax.spines.values():
                s.set_visible(False)
            if r == 0:
                ax.set_title(titles[name], fontsize=9)
            if name == "left":
                a = row["left"]
                ax.imshow(a, cmap="gray" if a.ndim == 2 else None)
                ax.set_ylabel(f"frame {row['index']}", fontsize=8)
            elif name in ("initial", "ttt") and name in row:
                last[name] = _inverse_depth_image(ax, row[name], near, far)
            elif name == "diff" and r in diffs:
                cmap = plt.get_cmap("RdBu_r").with_extremes(bad="#808080")
                last[name] = ax.imshow(diffs[r], cmap=cmap, vmin=-span, vmax=span, interpolation="nearest")
            elif name == "score" and "score" in row:
                cmap = plt.get_cmap("viridis")
                s = np.nan_to_num(row["score"].astype(float), nan=0.0)
                rgb = cmap(np.clip(s, 0, 1))[..., :3]
                if "mask" in row:
                    rgb[~row["mask"].astype(bool)] *= 0.3
                ax.imshow(rgb, interpolation="nearest")
                last[name] = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, 1))
    depth_cols = [c for c, n in enumerate(cols) if n in ("initial", "ttt")]
    if depth_cols and any(n in last for n in ("initial", "ttt")):
        im = last.get("initial", last.get("ttt"))
        _metre_colorbar(fig, im, [axes[r][c] for r in range(len(rows)) for c in depth_cols], near, far)
    if "diff" in last:
        cb = fig.colorbar(last["diff"], ax=list(axes[:, cols.index("diff")]), location="bottom", fraction=0.05,
                          aspect=20, pad=0.02)
        cb.set_label("% (red: farther after TTT)", fontsize=8)
        cb.ax.tick_params(labelsize=7)
    if "score" in last:
        cb = fig.colorbar(last["score"], ax=list(axes[:, cols.index("score")]), location="bottom", fraction=0.05,
                          aspect=20, pad=0.02)
        cb.set_label("agreeing / seen neighbours", fontsize=8)
        cb.ax.tick_params(labelsize=7)
    return _png(fig)


def edge_figure(rows: list[dict], depth_range: tuple[float, float], tol: float = 2.0) -> bytes:
    """Depth boundaries against GT, one row per frame: the GT depth, then per depth kind
    (``initial``, ``ttt``) over the dimmed image (:func:`ecsv_recon.metrics.depth.boundary_match_map`):
    its own boundaries in blue, the GT boundaries in green where one of its boundaries lies
    within ``tol`` px and in red where none does; the title gives the frame's boundary
    completeness and accuracy (:func:`~ecsv_recon.metrics.depth.boundary_errors`)."""
    from ..metrics.depth import boundary_errors, boundary_match_map

    plt = _plt()
    near, far = depth_range
    kinds = [k for k in ("initial", "ttt") if any(k in r for r in rows)]
    cols = ["gt"] + kinds
    h, w = rows[0]["gt"].shape[:2]
    cw = _col_width(w)
    fig, axes = plt.subplots(len(rows), len(cols), figsize=(cw * len(cols), len(rows) * (cw * h / w + 0.25) + 0.9),
                             squeeze=False, constrained_layout=True)
    names = {"initial": "D0", "ttt": "after TTT"}
    im = None
    for r, row in enumerate(rows):
        grey = row["left"] if row["left"].ndim == 2 else row["left"].mean(axis=2)
        base = np.repeat((0.35 * grey / 255.0)[..., None], 3, axis=2)
        for c, name in enumerate(cols):
            ax = axes[r][c]
            ax.set_xticks([])
            ax.set_yticks([])
            if name == "gt":
                im = _inverse_depth_image(ax, row["gt"], near, far)
                ax.set_title(f"frame {row['index']}: GT depth", fontsize=8)
                continue
            if name not in row:
                ax.axis("off")
                continue
            gt_edges, found, pred_edges = boundary_match_map(row[name], row["gt"], tol)
            img = base.copy()
            img[pred_edges] = (0.3, 0.55, 1.0)
            img[gt_edges & ~found] = (0.95, 0.2, 0.15)
            img[found] = (0.2, 0.9, 0.3)
            ax.imshow(img, interpolation="nearest")
            e = boundary_errors(row[name], row["gt"])
            ax.set_title(f"{names[name]}: edge completeness {e['boundary_completeness_px']:.2f} px,\n"
                         f"accuracy {e['boundary_accuracy_px']:.2f} px (GT edges found / missed)", fontsize=7)
    if im is not None:
        _metre_colorbar(fig, im, [axes[r][0] for r in range(len(rows))], near, far, "GT depth (m)")
    return _png(fig)


def per_frame_figure(frames: list[int], panels: list[tuple[str, dict[str, list[float]]]]) -> bytes:
    """Line plots over frames, one panel per ``(y label, {series label: values})``."""
    from matplotlib.ticker import MaxNLocator

    plt = _plt()
    fig, axes = plt.subplots(len(panels), 1, figsize=(7.5, 2.1 * len(panels) + 0.4), squeeze=False,
                             constrained_layout=True, sharex=True)
    styles = {"D0": dict(color="tab:gray", marker="o"), "after TTT": dict(color="tab:blue", marker="o")}
    for ax, (ylabel, series) in zip(axes[:, 0], panels):
        for label, vals in series.items():
            mean = float(np.nanmean(vals)) if np.isfinite(vals).any() else float("nan")
            ax.plot(frames, vals, lw=1.4, ms=3, label=f"{label} (mean {mean:.3g})", **styles.get(label, {}))
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_ylabel(ylabel, fontsize=8)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=7)
    axes[-1, 0].set_xlabel("frame", fontsize=8)
    return _png(fig)


def render_mesh_thumbnail(mesh, width: int = 640, height: int = 400, up=(0.0, -1.0, 0.0), view=None,
                          path: np.ndarray | None = None) -> np.ndarray:
    """``(H, W, 3)`` uint8 offscreen ray cast of a coloured mesh, white background.

    ``view``: a :class:`ecsv_recon.export.viewer.View` (e.g. from
    :func:`~ecsv_recon.export.viewer.choose_view`, from the camera path); without it an
    oblique view from above the bounding box with ``up`` (y-down world: ``up = -y``).
    ``path``: ``(N, 3)`` camera centres drawn on top as an orange line (green start).
    """
    import cv2
    import open3d as o3d

    from .viewer import View

    img = np.full((height, width, 3), 255, np.uint8)
    if len(mesh.triangles) == 0:
        return img
    v = np.asarray(mesh.vertices)
    if view is None:
        lo, hi = np.percentile(v, 2, axis=0), np.percentile(v, 98, axis=0)
        centre = (lo + hi) / 2
        diag = float(np.linalg.norm(hi - lo))
        u = np.asarray(up, float)
        horiz = np.array([0.0, 0.0, 1.0]) if abs(u[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        eye = centre + u * 0.55 * diag - horiz * 0.55 * diag + np.cross(u, horiz) * 0.2 * diag
        view = View(eye, centre, u, 45.0)
    B = view.basis()
    f = view.focal(height)
    uu, vv = np.meshgrid(np.arange(width), np.arange(height))
    dirs = ((uu - (width - 1) / 2) / f)[..., None] * B[0] + ((vv - (height - 1) / 2) / f)[..., None] * B[1] + B[2]
    rays = np.concatenate([np.broadcast_to(view.eye, dirs.shape), dirs], axis=-1).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    t = hit["t_hit"].numpy()
    ok = np.isfinite(t)
    if ok.any():
        prim = hit["primitive_ids"].numpy()
        nrm = hit["primitive_normals"].numpy()
        tri = np.asarray(mesh.triangles)
        col = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else np.full((len(v), 3), 0.7)
        c = col[tri[prim[ok]]].mean(axis=1)
        light = -B[2] * 0.5 + view.up * 0.8 - B[0] * 0.3  # from behind the viewer and above
        light /= np.linalg.norm(light)
        shade = 0.55 + 0.45 * np.abs(nrm[ok] @ light)
        img[ok] = np.clip(c * shade[:, None] * 255, 0, 255).astype(np.uint8)
    if path is not None and len(path):
        uv, z = view.project(np.asarray(path, float), width, height)
        front = z > 1e-6
        pts = np.round(uv[front] * 16).astype(np.int32)
        if len(pts) >= 2:
            cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, (255, 106, 0), 2, cv2.LINE_AA, shift=4)
        if front[0]:
            cv2.circle(img, tuple(int(x) for x in np.round(uv[0])), 5, (48, 208, 80), -1, cv2.LINE_AA)
    return img


def trajectory_figure(T_wc: np.ndarray, valid: np.ndarray, gt: np.ndarray | None, label: str) -> bytes:
    """Top view (x right, z forward) of the trajectory (and GT)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 5), constrained_layout=True)
    if gt is not None:
        ax.plot(gt[:, 0, 3], gt[:, 2, 3], "k--", lw=1.5, label="ground truth")
    p = T_wc[valid, :3, 3]
    ax.plot(p[:, 0], p[:, 2], "-", color="tab:blue", lw=1.5, label=label)
    if len(p):
        ax.plot(p[0, 0], p[0, 2], "o", color="tab:green", label="start")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _png(fig)


def _img_png(img: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return buf.tobytes()


CAPTIONS = {
    "trajectory": "Trajectory (top view)",
    "depth_previews": "Depth before / after TTT, the change, the multi-view consistency",
    "depth_edges": "Depth boundaries against GT (iBims-1 style: green GT edges with a predicted edge within 2 px, red without, blue the predicted edges)",
    "depth_per_frame": "Depth per frame (consecutive fused frames)",
    "mesh_thumbnail": "Mesh (static view from behind the camera path)",
}


def write_report(run_root: str | Path, data: ReportData) -> list[Path]:
    """Write ``report.html``, ``report.md``, ``report.json`` and ``report_assets/*.png``."""
    from .viewer import VIEWER_CSS, viewer_html

    root = Path(run_root)
    files: list[Path] = []
    for name, png in data.figures.items():
        p = root / REPORT_ASSETS / f"{name}.png"
        atomic_write_bytes(p, png)
        files.append(p)
    esc = html.escape
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{esc(data.title)}</title><style>"
             "body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
             "table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #ccc;padding:3px 8px;"
             "text-align:left;font-size:13px}th{background:#f0f0f0}img{max-width:100%}"
             "p.cap{font-size:13px;color:#555;margin:0.2em 0 0.6em}" + VIEWER_CSS + "</style></head><body>",
             f"<h1>{esc(data.title)}</h1>"]
    md = [f"# {data.title}\n"]

    def table(title: str, rows: list[list[str]], header: bool = True) -> None:
        parts.append(f"<h2>{esc(title)}</h2><table>")
        for k, r in enumerate(rows):
            tag = "th" if header and k == 0 else "td"
            parts.append("<tr>" + "".join(f"<{tag}>{esc(str(x))}</{tag}>" for x in r) + "</tr>")
        parts.append("</table>")
        md.append(f"\n## {title}\n")
        if rows:
            hdr = rows[0] if header else [""] * len(rows[0])
            md.append("| " + " | ".join(map(str, hdr)) + " |")
            md.append("|" + "---|" * len(hdr))
            for r in rows[1 if header else 0:]:
                md.append("| " + " | ".join(map(str, r)) + " |")

    def image(name: str, png: bytes) -> str:
        return f"<img alt='{esc(name)}' src='data:image/png;base64,{base64.b64encode(png).decode()}'>"

    table("Summary", [["item", "value"]] + [list(x) for x in data.summary])
    table("Stages", [["stage", "status", "time (s)", "note"]] +
          [[s["stage"], s["status"], f"{s['seconds']:.2f}", s.get("note", "")] for s in data.stages])
    for title, rows in data.tables.items():
        table(title, rows)
    for name, png in data.figures.items():
        cap = data.captions.get(name, CAPTIONS.get(name, name))
        md.append(f"\n## {cap}\n\n![{name}]({REPORT_ASSETS}/{name}.png)")
        if name == "mesh_thumbnail" and data.viewer is not None:
            parts.append("<h2>3D view: mesh, consistent cloud, camera path</h2>"
                         "<p class='cap'>Interactive (three.js, embedded: works offline). The orange line is the "
                         "camera path with a frustum per frame, looking along each camera's view.</p>")
            parts.append(viewer_html(data.viewer))
            parts.append(f"<noscript>{image(name, png)}</noscript>")
            continue
        parts.append(f"<h2>{esc(cap)}</h2>{image(name, png)}")
    if data.notes:
        parts.append("<h2>Notes</h2><ul>" + "".join(f"<li>{esc(n)}</li>" for n in data.notes) + "</ul>")
        md.append("\n## Notes\n")
        md += [f"- {n}" for n in data.notes]
    parts.append("</body></html>")
    texts = ("".join(parts), "\n".join(md) + "\n", json.dumps(data.metrics, indent=1, default=float))
    for name, text in zip(REPORT_FILES, texts):
        atomic_write_text(root / name, text)
        files.append(root / name)
    return files
