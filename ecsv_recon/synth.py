"""Synthetic stereo scenes with exact ground truth, ray cast with Open3D on the CPU.

A scene is a set of textured primitives (boxes, cylinders, spheres). The texture is a
function of the 3D surface point (blocky multi-octave value noise times Lambertian
shading), so both views and all frames see the same surface pattern, with corners that
feature detectors and optical flow can lock onto.

Ground truth written with the sequence (generic layout): ``poses.txt`` (``T_wc`` of the
left camera), ``depth/`` and ``depth_right/`` (z-depth, metres, 0 where a ray hits
nothing), and ``gt_mesh.ply`` (the scene, world frame). Deterministic for a given seed.
"""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import open3d as o3d

from .errors import OutputError
from .geometry import invert_pose, make_pose, pixel_grid
from .io.generic import write_generic_sequence
from .io.rectify import undistort_to_normalised
from .rig import StereoRig


@dataclass(frozen=True)
class SynthPreset:
    """Rendering settings.

    ``path``: ``drive`` (forward, KITTI-like), ``orbit`` (handheld arc in a room), or the
    degenerate ``static`` (camera does not move) and ``rotate`` (pure rotation in place,
    ``step`` degrees per frame). ``blackout``: inclusive frame range rendered all black
    (both views), e.g. a covered lens, to make SLAM lose track.
    """

    name: str
    width: int
    height: int
    frames: int
    scene: str  # "street" or "room"
    path: str  # "drive" or "orbit"
    hfov_deg: float = 80.0
    baseline: float = 0.3
    step: float = 0.5  # metres per frame (drive) or degrees per frame (orbit)
    supersample: int = 2
    fps: float = 10.0
    blackout: tuple[int, int] | None = None


PRESETS: dict[str, SynthPreset] = {
    "tiny": SynthPreset("tiny", 160, 120, 4, "street", "drive", step=0.4, supersample=1),
    "street": SynthPreset("street", 416, 128, 30, "street", "drive", step=0.6, baseline=0.54),
    "room": SynthPreset("room", 320, 240, 30, "room", "orbit", hfov_deg=70.0, baseline=0.12, step=1.5),
}


@dataclass
class Primitive:
    mesh: o3d.geometry.TriangleMesh
    tint: np.ndarray  # (3,) RGB in [0, 1]
    texture_scale: float  # texture cells per metre


@dataclass
class SynthScene:
    """Primitives in world coordinates (x right, y down, z forward at the start)."""

    primitives: list[Primitive]

    def merged_mesh(self) -> o3d.geometry.TriangleMesh:
        mesh = o3d.geometry.TriangleMesh()
        for p in self.primitives:
            mesh += p.mesh
        return mesh


def get_preset(name: str, **overrides) -> SynthPreset:
    """A preset by name, with fields overridden (e.g. ``frames=300``)."""
    if name not in PRESETS:
        raise KeyError(name)
    return replace(PRESETS[name], **{k: v for k, v in overrides.items() if v is not None})


# ----------------------------------------------------------------------------- scenes


def _box(size, corner, rng, scale=(3.0, 8.0)) -> Primitive:
    mesh = o3d.geometry.TriangleMesh.create_box(*size)
    mesh.translate(np.asarray(corner, dtype=np.float64))
    return Primitive(mesh, rng.uniform(0.35, 1.0, 3), float(rng.uniform(*scale)))


def _cylinder(radius, height, base, rng) -> Primitive:
    mesh = o3d.geometry.TriangleMesh.create_cylinder(radius, height, resolution=24)
    # Open3D's cylinder runs along z; stand it up along -y (up in our y-down world).
    mesh.rotate(make_pose(np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], float), [0, 0, 0])[:3, :3], center=(0, 0, 0))
    mesh.translate(np.asarray(base, dtype=np.float64) + [0, -height / 2, 0])
    return Primitive(mesh, rng.uniform(0.35, 1.0, 3), float(rng.uniform(4, 10)))


def _sphere(radius, centre, rng) -> Primitive:
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius, resolution=24)
    mesh.translate(np.asarray(centre, dtype=np.float64))
    return Primitive(mesh, rng.uniform(0.35, 1.0, 3), float(rng.uniform(4, 10)))


def street_scene(length: float, rng: np.random.Generator) -> SynthScene:
    """A street along +z: road, facades on both sides, parked cars, poles; camera at 1.6 m."""
    ground_y = 1.6
    prims = [_box((30.0, 0.2, length + 40.0), (-15.0, ground_y, -10.0), rng, scale=(2.0, 4.0))]
    for side in (-1, 1):
        z = -8.0
        while z < length + 25.0:
            depth = rng.uniform(4.0, 9.0)
            height = rng.uniform(4.0, 12.0)
            setback = rng.uniform(6.0, 9.0)
            x0 = setback if side > 0 else -setback - 4.0
            prims.append(_box((4.0, height, depth), (x0, ground_y - height, z), rng))
            z += depth + rng.uniform(0.0, 2.5)
        z = rng.uniform(0.0, 6.0)
        while z < length + 20.0:
            if rng.random() < 0.6:
                x0 = 2.6 if side > 0 else -4.4
                prims.append(_box((1.8, 1.4, 4.2), (x0, ground_y - 1.4, z), rng))
            else:
                prims.append(_cylinder(0.15, rng.uniform(3.0, 5.0), (side * 4.5, ground_y, z + 2.0), rng))
            z += rng.uniform(5.0, 9.0)
    return SynthScene(prims)


def room_scene(rng: np.random.Generator) -> SynthScene:
    """A closed 10 x 3 x 10 m room (centre at the origin, floor at y=1.5) with furniture."""
    half, floor_y, ceil_y, t = 5.0, 1.5, -1.5, 0.2
    prims = [
        _box((2 * half, t, 2 * half), (-half, floor_y, -half), rng),
        _box((2 * half, t, 2 * half), (-half, ceil_y - t, -half), rng),
        _box((t, floor_y - ceil_y, 2 * half), (-half - t, ceil_y, -half), rng),
        _box((t, floor_y - ceil_y, 2 * half), (half, ceil_y, -half), rng),
        _box((2 * half, floor_y - ceil_y, t), (-half, ceil_y, -half - t), rng),
        _box((2 * half, floor_y - ceil_y, t), (-half, ceil_y, half), rng),
    ]
    for _ in range(7):
        w, h, d = rng.uniform(0.4, 1.4, 3)
        x, z = rng.uniform(-3.5, 3.5 - w), rng.uniform(-3.5, 3.5 - d)
        if np.hypot(x, z) < 1.2:
            continue
        prims.append(_box((w, h, d), (x, floor_y - h, z), rng))
    for _ in range(3):
        r = rng.uniform(0.25, 0.5)
        prims.append(_sphere(r, (rng.uniform(-3, 3), floor_y - r - rng.uniform(0, 0.8), rng.uniform(-3, 3)), rng))
    return SynthScene(prims)


def camera_path(preset: SynthPreset, rng: np.random.Generator) -> np.ndarray:
    """``(N, 4, 4)`` left-camera ``T_wc`` along the preset's path."""
    n = preset.frames
    poses = []
    phase = rng.uniform(0, 2 * np.pi)
    for i in range(n):
        if preset.path == "static":
            poses.append(np.eye(4))
        elif preset.path == "rotate":
            poses.append(make_pose(_rot_y(np.deg2rad(preset.step * i)), [0.0, 0.0, 0.0]))
        elif preset.path == "drive":
            yaw = 0.03 * np.sin(0.15 * i + phase)
            t = [0.25 * np.sin(0.1 * i + phase), 0.02 * np.sin(0.7 * i), preset.step * i]
            poses.append(make_pose(_rot_y(yaw), t))
        else:  # orbit: a slow arc around the room centre, looking at it, with hand jitter
            angle = np.deg2rad(preset.step * i) + phase
            radius = 2.6 + 0.1 * np.sin(0.3 * i)
            centre = np.array([radius * np.sin(angle), -0.1 + 0.05 * np.sin(0.5 * i), -radius * np.cos(angle)])
            forward = -centre / np.linalg.norm(centre)
            forward[1] += 0.05 * np.sin(0.4 * i + phase)
            poses.append(make_pose(_look_rotation(forward), centre))
    return np.stack(poses)


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _look_rotation(forward: np.ndarray) -> np.ndarray:
    """Camera-to-world rotation with z along ``forward`` and y pointing down (world +y)."""
    z = forward / np.linalg.norm(forward)
    x = np.cross(np.array([0.0, 1.0, 0.0]), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


# ----------------------------------------------------------------------------- rendering


class Renderer:
    """Casts rays into a :class:`SynthScene` and shades the hits."""

    def __init__(self, scene: SynthScene) -> None:
        self.scene = scene
        self._rc = o3d.t.geometry.RaycastingScene()
        for p in scene.primitives:
            self._rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(p.mesh))
        self._tints = np.stack([p.tint for p in scene.primitives])
        self._scales = np.array([p.texture_scale for p in scene.primitives])
        self._light = np.array([0.4, -0.8, -0.45]) / np.linalg.norm([0.4, -0.8, -0.45])

    def cast(self, K: np.ndarray, T_wc: np.ndarray, width: int, height: int, ss: int = 1,
             dist: np.ndarray | None = None):
        """Render one view; ``dist``: OpenCV distortion coefficients of the lens (rays through
        each pixel are undistorted first), None or empty for a pinhole.

        Returns:
            ``(H, W, 3)`` uint8 RGB (``ss x ss`` supersampled) and ``(H, W)`` float32 z-depth
            (metres, at pixel centres, 0 where nothing is hit).
        """
        u, v = pixel_grid(height, width)
        dist = None if dist is None or not np.any(dist) else np.asarray(dist, np.float64)
        depth = self._depth_and_colour(K, T_wc, u, v, dist)[0].astype(np.float32)
        colour = np.zeros((height, width, 3))
        offsets = (np.arange(ss) + 0.5) / ss - 0.5
        for du in offsets:
            for dv in offsets:
                colour += self._depth_and_colour(K, T_wc, u + du, v + dv, dist)[1]
        colour /= ss * ss
        return (np.clip(colour, 0, 1) * 255 + 0.5).astype(np.uint8), depth

    def _depth_and_colour(self, K, T_wc, u, v, dist=None):
        if dist is None:
            xy = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]], -1)
        else:
            pix = np.stack([u, v], -1).reshape(-1, 1, 2).astype(np.float64)
            xy = undistort_to_normalised(pix, K, dist).reshape(*u.shape, 2)
        dirs_c = np.concatenate([xy, np.ones((*u.shape, 1))], -1)
        dirs_w = dirs_c @ T_wc[:3, :3].T  # z-component 1 in camera: t_hit is z-depth
        origins = np.broadcast_to(T_wc[:3, 3], dirs_w.shape)
        rays = np.concatenate([origins, dirs_w], -1).reshape(-1, 6).astype(np.float32)
        hit = self._rc.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy().reshape(u.shape)
        gid = hit["geometry_ids"].numpy().reshape(u.shape).astype(np.int64)
        normals = hit["primitive_normals"].numpy().reshape(*u.shape, 3)
        valid = np.isfinite(t)
        depth = np.where(valid, t, 0.0)
        gid = np.where(valid, gid, 0)
        pts = origins + dirs_w * depth[..., None]
        value = self._texture(pts, gid)
        shade = 0.55 + 0.45 * np.abs(normals @ self._light)
        colour = value[..., None] * shade[..., None] * self._tints[gid]
        sky = np.array([0.55, 0.7, 0.9]) * (0.8 + 0.2 * (v / max(v.max(), 1)))[..., None]
        colour = np.where(valid[..., None], colour, sky)
        return depth, colour

    def _texture(self, pts: np.ndarray, gid: np.ndarray) -> np.ndarray:
        """Blocky 3-octave value noise in [0.15, 1] evaluated at world points."""
        scale = self._scales[gid][..., None]
        value = np.zeros(pts.shape[:-1])
        for octave, weight in ((1.0, 0.5), (2.7, 0.3), (7.3, 0.2)):
            cells = np.floor(pts * scale * octave).astype(np.int64)
            value += weight * _hash01(cells, gid * 31 + int(octave * 10))
        return 0.15 + 0.85 * value


def _hash01(cells: np.ndarray, salt: np.ndarray) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per integer cell (and salt)."""
    h = (cells[..., 0] * 73856093) ^ (cells[..., 1] * 19349663) ^ (cells[..., 2] * 83492791) ^ (salt * 2654435761)
    h = (h ^ (h >> 13)) * 1274126177
    h = h ^ (h >> 16)
    return (h & 0xFFFF) / 65536.0


def preset_rig(preset: SynthPreset) -> StereoRig:
    """The rectified rig a preset renders with (field of view, baseline, size)."""
    fx = preset.width / 2 / np.tan(np.deg2rad(preset.hfov_deg) / 2)
    return StereoRig.rectified_pair(fx, fx, (preset.width - 1) / 2, (preset.height - 1) / 2,
                                    preset.baseline, preset.width, preset.height)


def raw_rig(preset: SynthPreset) -> StereoRig:
    """An unrectified rig like a calibrated hand-held pair: the preset's field of view and
    baseline, views turned by about a degree against each other, slightly different
    intrinsics and a mild barrel distortion (OpenCV ``k1, k2, p1, p2, k3``) per lens."""
    from scipy.spatial.transform import Rotation

    base = preset_rig(preset)
    K_right = base.K_left.copy()
    K_right[:2, :2] *= 1.012
    K_right[:2, 2] += [2.0, -1.5]
    R = Rotation.from_euler("xyz", [0.6, -0.9, 0.4], degrees=True).as_matrix()
    T_rl = invert_pose(make_pose(R, [preset.baseline, 0.004 * preset.baseline, -0.01 * preset.baseline]))
    return StereoRig(base.K_left, K_right, base.width, base.height, T_rl, np.array([-0.12, 0.03, 4e-4, -3e-4, 0.0]),
                     np.array([-0.11, 0.025, -3e-4, 2e-4, 0.0]), rectified=False)


def render_sequence(out: str | Path, preset: SynthPreset, seed: int = 0, rig: StereoRig | None = None) -> Path:
    """Render ``preset`` with ``seed`` into ``out`` (generic layout plus GT). Returns ``out``.

    ``rig``: render with this rig instead of the preset's (e.g. an unrectified one: the
    right view is rendered through ``rig.K_right`` and ``rig.dist_right`` at ``T_wc @ rig.T_lr``,
    each view through its lens distortion; the GT depth is the raw left camera's, on its grid).
    An existing ``out`` must be empty or an earlier clip of this function, which is replaced
    whole: the clip is rendered into a folder beside it, then the old clip's ``rig.yaml`` (the
    mark of a sequence) is removed, its entries are replaced, and ``rig.yaml`` comes last, so
    an interrupted render never leaves a clip that mixes old and new frames.
    """
    out = Path(out)
    _check_clip_target(out)
    rng = np.random.default_rng(seed)
    rig = rig or preset_rig(preset)
    poses = camera_path(preset, rng)
    if preset.scene == "street":
        scene = street_scene(max(float(poses[-1][2, 3]), 20.0), rng)
    else:
        scene = room_scene(rng)
    renderer = Renderer(scene)
    lefts, rights, depths, depths_r = [], [], [], []
    for i, T_wc in enumerate(poses):
        T_wr = T_wc @ rig.T_lr
        left, d_l = renderer.cast(rig.K_left, T_wc, rig.width, rig.height, preset.supersample, rig.dist_left)
        right, d_r = renderer.cast(rig.K_right, T_wr, rig.width, rig.height, preset.supersample, rig.dist_right)
        if preset.blackout is not None and preset.blackout[0] <= i <= preset.blackout[1]:
            left, right = np.zeros_like(left), np.zeros_like(right)
        lefts.append(left)
        rights.append(right)
        depths.append(d_l)
        depths_r.append(d_r)
    times = np.arange(preset.frames) / preset.fps
    out.mkdir(parents=True, exist_ok=True)
    part = Path(tempfile.mkdtemp(prefix=".synth-partial-", dir=out.resolve().parent))
    try:
        (part / "depth_right").mkdir()
        for i, d in enumerate(depths_r):
            np.save(part / "depth_right" / f"{i:06d}.npy", d)
        o3d.io.write_triangle_mesh(str(part / "gt_mesh.ply"), scene.merged_mesh())
        write_generic_sequence(part, rig, zip(lefts, rights), times, poses, depths)
        (out / "rig.yaml").unlink(missing_ok=True)  # from here on OUT is no sequence until the new rig.yaml
        for entry in sorted(part.iterdir(), key=lambda p: p.name == "rig.yaml"):  # rig.yaml last
            target = out / entry.name
            if target.is_dir():
                shutil.rmtree(target)
            entry.replace(target)
    finally:
        shutil.rmtree(part, ignore_errors=True)
    return out


SYNTH_CLIP_NAMES = {"left", "right", "depth", "depth_right", "rig.yaml", "times.txt", "poses.txt", "gt_mesh.ply"}
"""What a clip of :func:`render_sequence` holds (the generic layout plus its GT)."""


def _check_clip_target(out: Path) -> None:
    """Refuse an ``out`` that is a file, or a folder holding anything but an earlier synthetic clip."""
    if out.exists() and not out.is_dir() or out.is_symlink() and not out.exists():
        raise OutputError("is a file, not a folder" if out.exists() else "is a broken symbolic link", out)
    if out.is_dir() and any(out.iterdir()) and not _is_synthetic_clip(out):
        raise OutputError("exists and is not a synthetic clip: choose a new or empty folder", out)


def _is_synthetic_clip(folder: Path) -> bool:
    """Whether ``folder`` holds only what :func:`render_sequence` writes, with its own GT files
    among it (an interrupted replacement, without ``rig.yaml``, counts too)."""
    names = {p.name for p in folder.iterdir()}
    return names <= SYNTH_CLIP_NAMES and bool(names & {"gt_mesh.ply", "depth_right"})
