"""The run report: ``report.html`` (self-contained: images inlined as base64 PNG) and
``report.md`` (images in ``report_assets/``).

Contents: run summary, stage table (time, ran or reused), pose metrics against ground
truth when the sequence has it (ATE/RPE via :func:`ecsv_recon.traj.evaluate.evaluate`),
depth metrics against GT depth (AbsRel, share of pixels with ratio error above 1.25 and
the usual accuracy ``delta < 1.25``), consistency share kept, mesh size and mesh-vs-cloud
agreement, mesh F-score / Chamfer against a GT mesh when the source has ``gt_mesh.ply``,
a trajectory plot, depth previews before / after TTT and a mesh thumbnail ray cast
offscreen with Open3D (no display).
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


@dataclass
class ReportData:
    """Everything the report shows (plain data + PNG bytes)."""

    title: str
    summary: list[tuple[str, str]]
    stages: list[dict]
    tables: dict[str, list[list[str]]] = field(default_factory=dict)
    figures: dict[str, bytes] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    metrics: dict = field(default_factory=dict)


def _png(fig) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()


def depth_metrics(pred: np.ndarray, gt: np.ndarray, depth_max: float | None = None) -> dict:
    """AbsRel, RMSE (m), ``delta<1.25`` accuracy and its complement (paper's delta_1.25) over
    pixels where both are valid (and GT within ``depth_max``). Accumulate with counts."""
    ok = np.isfinite(gt) & (gt > 0) & np.isfinite(pred) & (pred > 0)
    if depth_max is not None:
        ok &= gt <= depth_max
    p, g = pred[ok].astype(np.float64), gt[ok].astype(np.float64)
    if p.size == 0:
        return {"n": 0}
    ratio = np.maximum(p / g, g / p)
    return {"n": int(p.size), "abs_rel_sum": float(np.sum(np.abs(p - g) / g)), "sq_sum": float(np.sum((p - g) ** 2)),
            "acc_125": int(np.sum(ratio < 1.25))}


def _finish_depth(acc: dict) -> dict:
    n = acc.get("n", 0)
    if not n:
        return {}
    return {"abs_rel": acc["abs_rel_sum"] / n, "rmse_m": float(np.sqrt(acc["sq_sum"] / n)),
            "delta_lt_1.25": acc["acc_125"] / n, "delta_gt_1.25 (paper)": 1 - acc["acc_125"] / n, "pixels": n}


def render_mesh_thumbnail(mesh, width: int = 640, height: int = 400, up=(0.0, -1.0, 0.0)) -> np.ndarray:
    """``(H, W, 3)`` uint8 offscreen ray cast of a coloured mesh (oblique view from above the
    bounding box, y-down world: ``up = -y``). White background."""
    import open3d as o3d

    img = np.full((height, width, 3), 255, np.uint8)
    if len(mesh.triangles) == 0:
        return img
    tm = o3d.t.geometry.TriangleMesh.from_legacy(mesh)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(tm)
    v = np.asarray(mesh.vertices)
    lo, hi = np.percentile(v, 2, axis=0), np.percentile(v, 98, axis=0)
    centre = (lo + hi) / 2
    diag = float(np.linalg.norm(hi - lo))
    up = np.asarray(up, float)
    horiz = np.array([0.0, 0.0, 1.0]) if abs(up[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    eye = centre + up * 0.55 * diag - horiz * 0.55 * diag + np.cross(up, horiz) * 0.2 * diag
    rays = scene.create_rays_pinhole(fov_deg=55.0, center=centre.tolist(), eye=eye.tolist(), up=up.tolist(),
                                     width_px=width, height_px=height)
    hit = scene.cast_rays(rays)
    t = hit["t_hit"].numpy()
    ok = np.isfinite(t)
    if not ok.any():
        return img
    prim = hit["primitive_ids"].numpy()
    nrm = hit["primitive_normals"].numpy()
    tri = np.asarray(mesh.triangles)
    col = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else np.full((len(v), 3), 0.7)
    c = col[tri[prim[ok]]].mean(axis=1)
    light = np.array([0.3, -0.8, -0.5])
    light /= np.linalg.norm(light)
    shade = 0.45 + 0.55 * np.abs(nrm[ok] @ light)
    img[ok] = np.clip(c * shade[:, None] * 255, 0, 255).astype(np.uint8)
    return img


def depth_preview_figure(rows: list[dict], depth_max: float) -> bytes:
    """Grid: per row ``left`` image, ``initial`` depth, ``ttt`` depth (if any), ``mask``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = ["left", "initial", "ttt", "mask"]
    cols = [c for c in cols if any(c in r for r in rows)]
    h, w = rows[0]["left"].shape[:2]
    fig, axes = plt.subplots(len(rows), len(cols), figsize=(3.2 * len(cols), max(1.6, len(rows) * 3.2 * h / w + 0.7)),
                             squeeze=False, constrained_layout=True)
    titles = {"left": "left image", "initial": "initial depth D0 (m)", "ttt": "after TTT (m)", "mask": "consistent pixels"}
    for r, row in enumerate(rows):
        for c, name in enumerate(cols):
            ax = axes[r][c]
            ax.axis("off")
            if name not in row:
                continue
            a = row[name]
            if name == "left":
                ax.imshow(a, cmap="gray" if a.ndim == 2 else None)
            elif name == "mask":
                ax.imshow(a, cmap="gray", vmin=0, vmax=1)
            else:
                im = ax.imshow(np.where(a > 0, a, np.nan), cmap="turbo", vmin=0, vmax=depth_max)
                if r == 0:
                    fig.colorbar(im, ax=ax, fraction=0.03)
            if r == 0:
                ax.set_title(titles[name], fontsize=9)
            if c == 0:
                ax.text(0, 0, f"frame {row['index']}", color="yellow", fontsize=7, va="top")
    return _png(fig)


def trajectory_figure(T_wc: np.ndarray, valid: np.ndarray, gt: np.ndarray | None, label: str) -> bytes:
    """Top view (x right, z forward) of the trajectory (and GT)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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


def write_report(run_root: str | Path, data: ReportData) -> list[Path]:
    """Write ``report.html``, ``report.md``, ``report.json`` and ``report_assets/*.png``."""
    root = Path(run_root)
    files: list[Path] = []
    for name, png in data.figures.items():
        p = root / "report_assets" / f"{name}.png"
        atomic_write_bytes(p, png)
        files.append(p)
    esc = html.escape
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{esc(data.title)}</title><style>"
             "body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
             "table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #ccc;padding:3px 8px;"
             "text-align:left;font-size:13px}th{background:#f0f0f0}img{max-width:100%}</style></head><body>",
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

    table("Summary", [["item", "value"]] + [list(x) for x in data.summary])
    table("Stages", [["stage", "status", "time (s)", "note"]] +
          [[s["stage"], s["status"], f"{s['seconds']:.2f}", s.get("note", "")] for s in data.stages])
    for title, rows in data.tables.items():
        table(title, rows)
    captions = {"trajectory": "Trajectory (top view)", "depth_previews": "Depth before / after TTT",
                "mesh_thumbnail": "Mesh (offscreen render)"}
    for name, png in data.figures.items():
        cap = captions.get(name, name)
        b64 = base64.b64encode(png).decode()
        parts.append(f"<h2>{esc(cap)}</h2><img alt='{esc(name)}' src='data:image/png;base64,{b64}'>")
        md.append(f"\n## {cap}\n\n![{name}](report_assets/{name}.png)")
    if data.notes:
        parts.append("<h2>Notes</h2><ul>" + "".join(f"<li>{esc(n)}</li>" for n in data.notes) + "</ul>")
        md.append("\n## Notes\n")
        md += [f"- {n}" for n in data.notes]
    parts.append("</body></html>")
    for name, text in (("report.html", "".join(parts)), ("report.md", "\n".join(md) + "\n"),
                       ("report.json", json.dumps(data.metrics, indent=1, default=float))):
        atomic_write_text(root / name, text)
        files.append(root / name)
    return files
