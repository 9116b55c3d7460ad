"""TSDF fusion of metric depth maps into a coloured mesh (Open3D tensor ``VoxelBlockGrid``).

Conventions (see :mod:`ecsv_recon.geometry`): depth maps are ``(H, W)`` float32 z-depth
in metres, 0 = none; poses are ``T_wc`` camera-to-world of the left camera. Open3D's
``integrate`` takes the *world-to-camera* extrinsic ``inv(T_wc)``; we pass depth in
metres with ``depth_scale = 1.0`` (Open3D's default 1000 would read millimetres) and our
own ``depth_max`` (Open3D's default 3 m would clip almost everything outdoors). Open3D
reads the depth of a voxel that projects to ``(u, v)`` at pixel ``(int(u), int(v))``
(truncation: pixel centres at +0.5), while ours are at integer coordinates, so the
intrinsics handed to it have ``cx, cy`` + 0.5 (:func:`open3d_intrinsics`); without that
every surface sat half a pixel off (a slanted plane at 20 m: +40 mm instead of +2 mm).

Default parameters from the rig (:func:`default_fusion_params`):

- ``depth_max``: a rectified stereo rig's depth error for a disparity error ``e`` px is
  ``dD = D^2 e / (f B)``, so the relative error ``dD / D = D e / (f B)`` reaches
  ``max_rel_error`` at ``D = f B max_rel_error / e``. With ``e = 0.25`` px (sub-pixel
  matching) and 5 % this is ``0.2 f B``; KITTI at 384 px width: f = 221.5 px, B = 0.537 m
  gives 23.8 m. With ``fusion.scene_share`` > 0 (0.75 by default) it is never below
  ``scene_depth``, the depth within which that share of the final depth lies, up to twice
  the rule's depth (a 9 cm hand-held rig at 239 px gets 3-4 m from the rule, short of a
  room's far walls). It is capped by the 98th percentile of the final depth of the fused
  frames, all of it (so a short-range scene does not allocate empty space; a deep scene,
  whose 98th percentile lies beyond the limit, loses nothing more to the cap).
- ``voxel_size = max(0.01, depth_max / 256, median_depth / f)`` (``depth_max`` of the error
  rule, without the ``scene_depth`` floor): at least one pixel's
  footprint at the median consistent depth (finer voxels than pixels give a jagged
  surface) (KITTI 384 px: 9 cm).
- truncation ``= trunc_voxels * voxel_size`` (4 voxels by default).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from ..progress import NullProgress, Progress

DISPARITY_ERROR_PX = 0.25


@dataclass(frozen=True)
class FusionParams:
    """Resolved fusion parameters (metres)."""

    voxel_size: float
    trunc_voxels: float
    depth_min: float
    depth_max: float
    weight_threshold: float = 0.5
    min_component_share: float = 0.002
    min_component_triangles: int = 50
    block_count: int = 4000
    device: str = "cpu"
    block_resolution: int = 8

    @property
    def truncation(self) -> float:
        """Truncation distance in metres."""
        return self.voxel_size * self.trunc_voxels


SCENE_FLOOR_MAX_FACTOR = 2.0
"""The ``scene_share`` floor reaches at most this many times the error rule's depth: there
the relative error of 0.25 px is ``2 * max_rel_error`` (10 %), and depth beyond is too
poor to fuse whatever share of the scene it holds."""


def stereo_depth_max(focal: float, baseline: float, max_rel_error: float = 0.05,
                     disparity_error_px: float = DISPARITY_ERROR_PX, scene_depth: float | None = None) -> float:
    """Depth (m) at which ``disparity_error_px`` of disparity error is ``max_rel_error`` of
    depth, or ``scene_depth`` (m) when that is farther, up to :data:`SCENE_FLOOR_MAX_FACTOR`
    times the rule's depth (where that error is twice ``max_rel_error``)."""
    rule = float(focal * baseline * max_rel_error / disparity_error_px)
    if scene_depth is None or not np.isfinite(scene_depth):
        return rule
    return max(rule, min(float(scene_depth), SCENE_FLOOR_MAX_FACTOR * rule))


def depth_quantiles(depths: Iterable[np.ndarray], shares: tuple[float, ...], stride: int = 4
                    ) -> list[float] | None:
    """The depths (m) within which each of ``shares`` of the valid pixels of ``depths``
    (``(H, W)`` maps, 0 = none; every ``stride``-th pixel) lie; None when there is no depth."""
    samples = (d[::stride, ::stride] for d in depths)
    vals = [s[np.isfinite(s) & (s > 0)] for s in samples]
    vals = np.concatenate(vals) if vals else np.zeros(0)
    return [float(q) for q in np.quantile(vals, shares)] if vals.size else None


def scene_depth(depths: Iterable[np.ndarray], share: float, stride: int = 4) -> float | None:
    """:func:`depth_quantiles` of one ``share``; None when ``share`` is 0 or there is no depth."""
    q = depth_quantiles(depths, (share,), stride) if share > 0 else None
    return None if q is None else q[0]


def default_fusion_params(
    focal: float,
    baseline: float,
    depth_percentile_98: float | None = None,
    voxel_size: float | None = None,
    trunc_voxels: float = 4.0,
    depth_min: float = 0.1,
    depth_max: float | None = None,
    max_rel_error: float = 0.05,
    median_depth: float | None = None,
    scene_depth_m: float | None = None,
    **kw,
) -> FusionParams:
    """Fill ``None`` parameters from the rig (``focal`` px, ``baseline`` m) and scene depth
    (``scene_depth_m``: :func:`scene_depth`).

    See the module docstring for the rules.
    """
    extent = depth_max  # the depth the voxel size is scaled to
    if depth_max is None:
        p98 = (float(depth_percentile_98) if depth_percentile_98 is not None and np.isfinite(depth_percentile_98)
               and depth_percentile_98 > 0 else np.inf)
        depth_max = min(stereo_depth_max(focal, baseline, max_rel_error, scene_depth=scene_depth_m), p98)
        extent = min(stereo_depth_max(focal, baseline, max_rel_error), p98)  # the floor adds range, not coarseness
    if voxel_size is None:
        voxel_size = max(0.01, extent / 256.0)
        if median_depth is not None and np.isfinite(median_depth) and median_depth > 0:
            voxel_size = max(voxel_size, float(median_depth) / focal)  # one pixel's footprint
    if voxel_size <= 0 or depth_max <= depth_min or trunc_voxels <= 0:
        raise ConfigError(
            f"fusion parameters out of range: voxel_size={voxel_size:g}, depth_min={depth_min:g}, "
            f"depth_max={depth_max:g}, trunc_voxels={trunc_voxels:g}"
        )
    return FusionParams(float(voxel_size), float(trunc_voxels), float(depth_min), float(depth_max), **kw)


class TSDFFusion:
    """Incremental TSDF integration into a sparse voxel block grid.

    ``integrate(depth, colour, K, T_wc)`` per frame, then ``extract_mesh()``.
    """

    def __init__(self, params: FusionParams) -> None:
        import open3d as o3d
        import open3d.core as o3c

        self.params = params
        dev = params.device.lower()
        if dev not in ("cpu", "cuda") and not dev.startswith(("cpu:", "cuda:")):
            raise ConfigError(f"fusion.device must be cpu or cuda, got '{params.device}'")
        if dev.startswith("cuda") and not o3c.cuda.is_available():
            raise ConfigError("fusion.device is cuda but this Open3D build sees no CUDA device")
        self._o3d = o3d
        self._o3c = o3c
        self.device = o3c.Device(dev.upper() if ":" in dev else f"{dev.upper()}:0")
        self.grid = o3d.t.geometry.VoxelBlockGrid(
            ("tsdf", "weight", "color"),
            (o3c.float32, o3c.float32, o3c.float32),
            ((1), (1), (3)),
            float(params.voxel_size),
            int(params.block_resolution),
            params.block_count,
            self.device,
        )
        self.frames = 0

    def integrate(self, depth: np.ndarray, colour: np.ndarray | None, K: np.ndarray, T_wc: np.ndarray) -> None:
        """Integrate one frame.

        Args:
            depth: ``(H, W)`` float32 metres, 0 / non-finite = none (masked pixels set to 0).
            colour: ``(H, W, 3)`` or ``(H, W)`` uint8 of the same size, or None (grey 0.5).
            K: ``(3, 3)`` intrinsics of this image size.
            T_wc: ``(4, 4)`` camera-to-world pose.
        Raises:
            ValueError / TypeError: inputs of other shapes or types (depth in integer millimetres,
                a colour image of another size, a 3x4 pose).
        """
        _check_frame(depth, colour, K, T_wc)
        o3d, o3c, p = self._o3d, self._o3c, self.params
        with np.errstate(invalid="ignore"):
            d = np.where(np.isfinite(depth) & (depth >= p.depth_min) & (depth <= p.depth_max), depth, 0)
        d = d.astype(np.float32)
        if not np.any(d > 0):  # nothing in range: Open3D would raise "No block is touched"
            self.frames += 1
            return
        if colour is None:
            c = np.full(d.shape + (3,), 0.5, np.float32)
        else:
            c = colour.astype(np.float32) / 255.0
            if c.ndim == 2:
                c = np.repeat(c[:, :, None], 3, axis=2)
        ext = o3c.Tensor(np.linalg.inv(T_wc), o3c.float64)
        intr = o3c.Tensor(open3d_intrinsics(K), o3c.float64)
        di = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d))).to(self.device)
        ci = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(c))).to(self.device)
        dmax, trunc = float(p.depth_max), float(p.trunc_voxels)
        try:
            blocks = self.grid.compute_unique_block_coordinates(di, intr, ext, 1.0, dmax, trunc)
        except RuntimeError as exc:  # Open3D finds no block for the few pixels (sparse depth)
            if "No block is touched" not in str(exc):
                raise
            blocks = None
        if blocks is not None and blocks.shape[0] > 0:
            self.grid.integrate(blocks, di, ci, intr, intr, ext, 1.0, dmax, trunc)
        self.frames += 1

    def extract_mesh(self):
        """Legacy ``open3d.geometry.TriangleMesh`` with vertex colours, small pieces removed
        (empty when nothing was integrated)."""
        if self.grid.hashmap().size() == 0:
            return self._o3d.geometry.TriangleMesh()
        mesh = self.grid.extract_triangle_mesh(self.params.weight_threshold).to_legacy()
        mesh = remove_small_components(mesh, self.params.min_component_share, self.params.min_component_triangles)
        return canonical_order(mesh)

    def extract_points(self) -> np.ndarray:
        """``(M, 3)`` surface points of the grid (for diagnostics)."""
        if self.grid.hashmap().size() == 0:
            return np.zeros((0, 3), np.float32)
        return self.grid.extract_point_cloud(self.params.weight_threshold).point.positions.cpu().numpy()


def open3d_intrinsics(K: np.ndarray) -> np.ndarray:
    """``K`` (3, 3), pixel centres at integers (ours), as Open3D's TSDF kernels need it:
    they truncate the projected ``(u, v)`` to a pixel index, so ``cx, cy`` + 0.5 turn that
    truncation into rounding to the nearest pixel centre."""
    Ko = np.array(K, np.float64)
    Ko[0, 2] += 0.5
    Ko[1, 2] += 0.5
    return Ko


def canonical_order(mesh):
    """The same legacy Open3D mesh with its vertices sorted by position (x, y, z) and its
    triangles by vertex index (each rotated to start at its smallest index, so the winding
    stays), so that equal surfaces give byte-identical files: Open3D's voxel hash map hands
    the vertices out in an order that changes from run to run."""
    import open3d as o3d

    v = np.asarray(mesh.vertices)
    if len(v) == 0:
        return mesh
    order = np.lexsort((v[:, 2], v[:, 1], v[:, 0]))
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    tri = rank[np.asarray(mesh.triangles)]
    first = np.argmin(tri, axis=1)
    rows = np.arange(len(tri))
    tri = np.stack([tri[rows, (first + j) % 3] for j in range(3)], axis=1)
    tri = tri[np.lexsort((tri[:, 2], tri[:, 1], tri[:, 0]))]
    out = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v[order]),
                                    o3d.utility.Vector3iVector(tri.astype(np.int32)))
    if mesh.has_vertex_colors():
        out.vertex_colors = o3d.utility.Vector3dVector(np.asarray(mesh.vertex_colors)[order])
    if mesh.has_vertex_normals():
        out.vertex_normals = o3d.utility.Vector3dVector(np.asarray(mesh.vertex_normals)[order])
    return out


def remove_small_components(mesh, min_share: float, min_triangles: int):
    """Drop connected triangle clusters smaller than ``max(min_triangles, min_share * largest)``."""
    if len(mesh.triangles) == 0:
        return mesh
    ids, counts, _ = mesh.cluster_connected_triangles()
    ids = np.asarray(ids)
    counts = np.asarray(counts)
    thr = max(min_triangles, min_share * counts.max())
    keep_cluster = counts >= thr
    if not keep_cluster.any():
        keep_cluster[np.argmax(counts)] = True
    mesh.remove_triangles_by_mask(~keep_cluster[ids])
    mesh.remove_unreferenced_vertices()
    return mesh


@dataclass
class FusionResult:
    """Outcome of :func:`fuse_frames`."""

    mesh: object  # open3d.geometry.TriangleMesh
    params: FusionParams
    frames: int
    seconds: float

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else float("inf")


def fuse_frames(
    frames: Iterable[tuple[np.ndarray, np.ndarray | None, np.ndarray]],
    K: np.ndarray,
    params: FusionParams,
    total: int | None = None,
    progress: Progress | None = None,
) -> FusionResult:
    """Integrate ``(depth, colour, T_wc)`` triples (lazy iterable) and extract the mesh."""
    progress = progress or NullProgress()
    fusion = TSDFFusion(params)
    progress.start("fusion", total)
    t0 = time.perf_counter()
    for depth, colour, T_wc in frames:
        fusion.integrate(depth, colour, K, T_wc)
        progress.advance(1)
    t_int = time.perf_counter() - t0
    mesh = fusion.extract_mesh()
    progress.end()
    return FusionResult(mesh, params, fusion.frames, t_int)


def progress_frames(n: int, read: Callable[[int], tuple[np.ndarray, np.ndarray | None, np.ndarray]]):
    """Generator over ``read(i)`` for ``i < n`` (keeps one frame in memory at a time)."""
    for i in range(n):
        yield read(i)


def _check_frame(depth: np.ndarray, colour: np.ndarray | None, K: np.ndarray, T_wc: np.ndarray) -> None:
    """The argument checks of :meth:`TSDFFusion.integrate`."""
    depth = np.asarray(depth)
    if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
        raise TypeError(f"depth must be (H, W) float metres, got {depth.dtype} {depth.shape} "
                        "(integer millimetres? divide by 1000)")
    if colour is not None:
        colour = np.asarray(colour)
        if colour.shape[:2] != depth.shape or colour.ndim not in (2, 3) or colour.dtype != np.uint8:
            raise ValueError(f"colour must be uint8 of the depth's size {depth.shape}, got {colour.dtype} {colour.shape}")
    if np.shape(K) != (3, 3) or np.shape(T_wc) != (4, 4):
        raise ValueError(f"K must be (3, 3) and T_wc (4, 4), got {np.shape(K)} and {np.shape(T_wc)}")
