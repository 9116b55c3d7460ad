"""The report's 3D view: a viewpoint chosen from the camera path, the scene packed for the
browser (decimated mesh, sampled consistent cloud, camera path) and the HTML that shows it
with the vendored three.js (``ecsv_recon/data/viewer/``, MIT licence, embedded in the page:
the report works offline from the one file).

Frames: everything is in the run's world frame (metres). "Up" is the mean of the cameras'
``-y`` axes (camera frame: x right, y down, z forward), so a car or a handheld camera held
upright gives the gravity-up view whatever the world frame's orientation.
"""

from __future__ import annotations

import base64
import json
from dataclasses import dataclass
from importlib import resources

import numpy as np

#: Browser payload limits (candidates for ``export.viewer_max_triangles`` / ``..._points``).
VIEWER_MAX_TRIANGLES = 100_000
VIEWER_MAX_POINTS = 50_000
#: The vendored three.js bundle and its version (see ``ecsv_recon/data/viewer/README.md``).
THREE_BUNDLE = "three-bundle.min.js"
THREE_VERSION = "0.187.0"


@dataclass(frozen=True)
class View:
    """A pinhole view: ``eye``, ``target``, ``up`` (world, metres) and vertical field of view."""

    eye: np.ndarray
    target: np.ndarray
    up: np.ndarray
    fov_y_deg: float = 50.0

    def basis(self) -> np.ndarray:
        """``(3, 3)`` rows: camera x (right), y (down), z (forward) in world coordinates."""
        z = self.target - self.eye
        z = z / np.linalg.norm(z)
        x = np.cross(z, self.up)
        if np.linalg.norm(x) < 1e-9:
            x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
        x = x / np.linalg.norm(x)
        return np.stack([x, np.cross(z, x), z])

    def focal(self, height: int) -> float:
        return (height / 2) / np.tan(np.radians(self.fov_y_deg) / 2)

    def project(self, pts: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates ``(N, 2)`` and camera z ``(N,)`` of world points ``(N, 3)``."""
        q = (np.asarray(pts, float) - self.eye) @ self.basis().T
        f = self.focal(height)
        z = q[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([f * q[:, 0] / z + (width - 1) / 2, f * q[:, 1] / z + (height - 1) / 2], 1)
        return uv, z

    def to_dict(self) -> dict:
        return {"eye": self.eye.tolist(), "target": self.target.tolist(), "up": self.up.tolist(),
                "fov_y_deg": self.fov_y_deg}


def path_frame(T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(up, forward, right)`` unit vectors from the cameras ``T_wc (N, 4, 4)``: up = mean
    camera ``-y``, forward = mean camera ``z`` made orthogonal to up, right = forward x up."""
    R = T_wc[:, :3, :3]
    up = -R[:, :, 1].mean(0)
    up = up / max(np.linalg.norm(up), 1e-12)
    fwd = R[:, :, 2].mean(0)
    fwd = fwd - up * (fwd @ up)
    if np.linalg.norm(fwd) < 1e-6:
        fwd = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 0.0, 1.0])
    fwd = fwd / np.linalg.norm(fwd)
    return up, fwd, np.cross(fwd, up)


def choose_view(T_wc: np.ndarray, points: np.ndarray, fov_y_deg: float = 50.0, aspect: float = 1.6,
                fill: float = 0.9) -> View:
    """A view that reads the scene: from behind and above the start of the camera path,
    looking down the direction of travel at the middle of the reconstructed ``points``,
    at the distance where the points' footprint fills ``fill`` of a ``aspect`` (W/H) image.

    ``T_wc``: ``(N, 4, 4)`` poses of the fused frames; ``points``: ``(M, 3)`` scene points
    (mesh vertices or the cloud). Extents are robust (2nd-98th percentiles).
    """
    T_wc = T_wc[np.all(np.isfinite(T_wc.reshape(len(T_wc), -1)), axis=1)]
    up, fwd, right = path_frame(T_wc)
    C = T_wc[:, :3, 3]
    c0 = C.mean(0)
    pts = np.asarray(points, float)
    if len(pts) < 10:
        pts = np.concatenate([C, C + fwd * 5.0])
    rel = pts - c0
    a, b, d = rel @ right, rel @ up, rel @ fwd
    (a5, a95), (d5, d95) = (np.percentile(x, [5, 95]) for x in (a, d))
    target = c0 + right * (a5 + a95) / 2 + up * np.median(b) + fwd * (d5 + d95) / 2
    span = max(d95 - d5, a95 - a5, 1e-3)
    # direction: from a point behind and above the first camera; distance: fit the footprint
    eye = C[0] - fwd * 0.15 * span + up * 0.25 * span
    h = 400
    w = int(round(h * aspect))
    sample = pts[:: max(1, len(pts) // 20_000)]

    def extent(k: float) -> float:
        """Footprint (share of the half image) of the 2nd-98th percentile points at distance k."""
        uv, z = View(target + (eye - target) * k, target, up, fov_y_deg).project(sample, w, h)
        ok = z > 1e-3
        if ok.sum() < 10:
            return np.inf
        eu = np.abs(np.percentile(uv[ok, 0], [2, 98]) - (w - 1) / 2).max() / (w / 2)
        ev = np.abs(np.percentile(uv[ok, 1], [2, 98]) - (h - 1) / 2).max() / (h / 2)
        return max(eu, ev) if ok.mean() > 0.95 else np.inf

    lo, hi = 0.2, 4.0  # the nearest distance (times the start's) whose footprint fits
    if extent(hi) <= fill:
        for _ in range(14):
            mid = (lo * hi) ** 0.5
            lo, hi = (lo, mid) if extent(mid) <= fill else (mid, hi)
        eye = target + (eye - target) * hi
    return View(eye, target, up, fov_y_deg)


def decimate_mesh(mesh, max_triangles: int = VIEWER_MAX_TRIANGLES):
    """A copy of the Open3D mesh with at most ``max_triangles`` (quadric decimation; vertex
    colours kept), unreferenced vertices removed."""
    import open3d as o3d

    if len(mesh.triangles) <= max_triangles:
        return o3d.geometry.TriangleMesh(mesh)
    out = mesh.simplify_quadric_decimation(target_number_of_triangles=int(max_triangles))
    out.remove_unreferenced_vertices()
    return out


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def scene_payload(mesh, cloud_xyz: np.ndarray, cloud_rgb: np.ndarray, T_wc: np.ndarray, view: View,
                  max_triangles: int = VIEWER_MAX_TRIANGLES, max_points: int = VIEWER_MAX_POINTS,
                  seed: int = 0, cloud_total: int | None = None) -> dict:
    """The scene for the browser as a JSON-able dict.

    Positions are quantised to uint16 over the scene's bounding box (``lo``, ``hi``; step
    ``(hi - lo) / 65535``, about 1.5 mm per 100 m), colours uint8 RGB, triangle indices
    uint32, all little-endian base64. ``cameras``: the fused frames' ``T_wc`` rows 0-2
    (12 numbers each, in order), drawn as a path and small frusta of ``camera_size`` m.
    ``cloud_total``: the size of the whole cloud when ``cloud_xyz`` is already a sample.
    """
    m = decimate_mesh(mesh, max_triangles)
    V = np.asarray(m.vertices, np.float64)
    F = np.asarray(m.triangles, np.uint32)
    Vc = np.asarray(m.vertex_colors) if m.has_vertex_colors() else np.full((len(V), 3), 0.7)
    cloud_xyz = np.asarray(cloud_xyz, np.float64).reshape(-1, 3)
    cloud_rgb = np.asarray(cloud_rgb, np.uint8).reshape(-1, 3)
    n_cloud = len(cloud_xyz)
    if len(cloud_xyz) > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(n_cloud, max_points, replace=False))
        cloud_xyz, cloud_rgb = cloud_xyz[keep], cloud_rgb[keep]
    T_wc = T_wc[np.all(np.isfinite(T_wc.reshape(len(T_wc), -1)), axis=1)]
    C = T_wc[:, :3, 3]
    allp = np.concatenate([V, cloud_xyz, C, view.eye[None], view.target[None]])
    lo, hi = allp.min(0), allp.max(0)
    ext = np.maximum(hi - lo, 1e-6)

    def q(p: np.ndarray) -> str:
        return _b64(np.round((p - lo) / ext * 65535).clip(0, 65535).astype("<u2"))

    step = np.linalg.norm(np.diff(C, axis=0), axis=1) if len(C) > 1 else np.zeros(0)
    diag = float(np.linalg.norm(np.percentile(V, 95, 0) - np.percentile(V, 5, 0))) if len(V) else 1.0
    cam_size = float(np.clip(np.median(step) * 0.6 if step.size else 0.01 * diag, 0.004 * diag, 0.03 * diag))
    return {
        "lo": lo.tolist(), "hi": hi.tolist(),
        "mesh": {"positions": q(V), "colors": _b64((np.clip(Vc, 0, 1) * 255).round().astype(np.uint8)),
                 "indices": _b64(F.astype("<u4")), "vertices": int(len(V)), "triangles": int(len(F)),
                 "triangles_full": int(len(mesh.triangles))},
        "cloud": {"positions": q(cloud_xyz), "colors": _b64(cloud_rgb), "points": int(len(cloud_xyz)),
                  "points_full": int(n_cloud if cloud_total is None else cloud_total)},
        "cameras": [[round(float(x), 5) for x in T[:3, :4].reshape(-1)] for T in T_wc],
        "camera_size": cam_size,
        "view": view.to_dict(),
    }


def _asset(name: str) -> str:
    return resources.files("ecsv_recon").joinpath("data", "viewer", name).read_text(encoding="utf-8")


def viewer_html(payload: dict, element_id: str = "ecsv-viewer") -> str:
    """HTML fragment: the viewer's container, the scene as JSON, three.js and the viewer
    script, all inline (no network). The container gets ``data-state="ready"`` after the
    first frame is drawn (``"error"`` with a message when WebGL is missing)."""
    data = json.dumps(payload, separators=(",", ":")).replace("</", "<\\/")
    three, viewer = _asset(THREE_BUNDLE), _asset("viewer.js")
    if "</script" in three.lower() or "</script" in viewer.lower():
        raise ValueError("a viewer script contains '</script' and cannot be inlined")
    return (
        f"<div id='{element_id}' class='ecsv-viewer' data-state='loading'>"
        "<canvas></canvas><div class='ecsv-viewer-bar'>"
        "<label><input type='checkbox' data-layer='mesh' checked> mesh</label>"
        "<label><input type='checkbox' data-layer='cloud'> consistent cloud</label>"
        "<label><input type='checkbox' data-layer='cameras' checked> camera path</label>"
        "<button type='button' data-action='reset'>reset view</button>"
        "<span class='ecsv-viewer-help'>drag: orbit &middot; right-drag or shift-drag: pan &middot; "
        "wheel: zoom</span></div><div class='ecsv-viewer-msg'></div></div>"
        f"<script type='application/json' id='{element_id}-data'>{data}</script>"
        f"<script>{three}</script><script>{viewer}</script>"
        f"<script>ecsvViewer(document.getElementById('{element_id}'), "
        f"JSON.parse(document.getElementById('{element_id}-data').textContent));</script>"
    )


VIEWER_CSS = (
    ".ecsv-viewer{position:relative;width:100%;height:560px;background:#1d2024;border-radius:4px;overflow:hidden}"
    ".ecsv-viewer canvas{display:block;width:100%;height:100%;touch-action:none}"
    ".ecsv-viewer-bar{position:absolute;left:0;top:0;right:0;padding:4px 8px;font-size:12px;color:#eee;"
    "background:rgba(0,0,0,.45)}.ecsv-viewer-bar label{margin-right:12px}"
    ".ecsv-viewer-bar button{font-size:12px;margin-right:12px}.ecsv-viewer-help{color:#bbb}"
    ".ecsv-viewer-msg{position:absolute;left:8px;bottom:6px;font-size:12px;color:#ccc}"
)
