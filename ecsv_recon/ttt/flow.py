"""Preprocessing for test-time training: frame pairs, DIS optical flow and consistency masks.

Convention
----------
- Flow ``F_ab`` is ``(H, W, 2)`` float32 in pixels, ``(du, dv)`` with ``u`` along columns,
  defined at the pixel centres of image ``a``: pixel ``x`` of ``a`` moves to
  ``f = x + F_ab(x)`` in image ``b`` (pixel centres at integer coordinates, see
  :mod:`ecsv_recon.geometry`).
- The **valid mask** ``M_ab`` is True where the flow is *consistent*: the flow-displaced
  pixel lies inside image ``b`` and the forward-backward error
  ``|F_ab(x) + F_ba(x + F_ab(x))|`` is below ``fb_threshold`` (1 px). This is the set the
  losses average over (the paper's text says "marked 1 if the error *exceeds* 1 px"; the
  losses must run over the consistent pixels, see ``docs/depth_ttt.md``).
- Flow is computed on grey images at ``flow_scale`` times the working resolution (capped
  at the input's own size), then area-averaged down to the working resolution and its
  vectors scaled by the size ratio. DIS at 2x the working size cuts its error about 3x
  (synthetic street, median 0.22 -> 0.08 px at 384x112) for ~20 ms per flow.

Pairs: left-right ``(i_l, i_r)`` for every frame; temporal ``(i_l, j_l)`` from
:func:`consecutive_pairs` (KITTI-like forward motion) or :func:`hierarchical_pairs`
(CVDE's scheme for slow hand-held video). Both directions of every pair are computed.
Results are cached per pair in ``<work_dir>/flow/<method>_<W>x<H>/`` as compressed npz;
:meth:`FlowCache.load` reads one pair at a time, so TTT holds only the pairs of its
current step in memory.
"""

from __future__ import annotations

import hashlib
import json
import math
import threading
import zipfile
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import ConfigError
from ..io.atomic import atomic_path, atomic_write_text
from ..io.images import to_gray

DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}
PAIR_SCHEMES = ("consecutive", "hierarchical")


# ----------------------------------------------------------------------------- pairs
def consecutive_pairs(n: int) -> list[tuple[int, int]]:
    """Temporal pairs ``(i-1, i)`` for ``i = 1..n-1``."""
    return [(i - 1, i) for i in range(1, n)]


def hierarchical_pairs(n: int) -> list[tuple[int, int]]:
    """CVDE's hierarchical sampling: at level ``l`` the frames ``0, 2^l, 2*2^l, ...`` and
    each consecutive pair among them, for ``l = 0 .. floor(log2(n-1))``.

    Level 0 gives all ``(i-1, i)``; higher levels add pairs 2, 4, 8, ... frames apart, so
    slow motion still gets pairs with enough parallax. Sorted, no duplicates.
    """
    if n < 2:
        return []
    pairs: set[tuple[int, int]] = set()
    for level in range(int(math.floor(math.log2(n - 1))) + 1):
        stride = 2**level
        idx = list(range(0, n, stride))
        pairs.update(zip(idx[:-1], idx[1:]))
    return sorted(pairs)


def make_pairs(n: int, scheme: str) -> list[tuple[int, int]]:
    """Pairs for ``scheme`` in :data:`PAIR_SCHEMES`."""
    if scheme == "consecutive":
        return consecutive_pairs(n)
    if scheme == "hierarchical":
        return hierarchical_pairs(n)
    raise ConfigError(f"unknown pair scheme {scheme!r}; use one of {', '.join(PAIR_SCHEMES)}")


# ----------------------------------------------------------------------------- flow
def dis_flow(a: np.ndarray, b: np.ndarray, preset: str = "medium") -> np.ndarray:
    """DIS optical flow from image ``a`` to ``b`` (uint8 grey or RGB, same size).

    Returns ``(H, W, 2)`` float32 pixels (see the module's Convention).
    """
    if preset not in DIS_PRESETS:
        raise ConfigError(f"unknown DIS preset {preset!r}; use one of {', '.join(DIS_PRESETS)}")
    ga, gb = to_gray(a), to_gray(b)
    if ga.shape != gb.shape:
        raise ValueError(f"flow images differ in size: {ga.shape} vs {gb.shape}")
    dis = cv2.DISOpticalFlow_create(DIS_PRESETS[preset])
    flow = dis.calc(np.ascontiguousarray(ga), np.ascontiguousarray(gb), None)
    return flow.astype(np.float32)


def flow_size(source: tuple[int, int], size: tuple[int, int], scale: float) -> tuple[int, int]:
    """``(W, H)`` at which flow is computed: ``scale`` x the working ``size``, at most the
    ``source`` size, at least the working size."""
    return tuple(max(s, min(src, int(round(scale * s)))) for src, s in zip(source, size))  # type: ignore[return-value]


def dis_flow_at(a: np.ndarray, b: np.ndarray, size: tuple[int, int], scale: float = 2.0, preset: str = "medium") -> np.ndarray:
    """DIS flow from ``a`` to ``b`` (any size, the same for both) at the working ``size = (W, H)``.

    The flow is computed at :func:`flow_size` and area-averaged down; displacements are
    scaled by the size ratio per axis. Returns ``(H, W, 2)`` float32 working-size pixels.
    """
    w, h = size
    fw, fh = flow_size((a.shape[1], a.shape[0]), size, scale)
    flow = dis_flow(resize_image(a, (fw, fh)), resize_image(b, (fw, fh)), preset)
    if (fw, fh) == (w, h):
        return flow
    flow = cv2.resize(flow, (w, h), interpolation=cv2.INTER_AREA)
    flow[..., 0] *= w / fw
    flow[..., 1] *= h / fh
    return flow


def fb_consistency(flow_ab: np.ndarray, flow_ba: np.ndarray, threshold: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Forward-backward check of ``flow_ab`` against ``flow_ba``.

    Returns:
        ``mask`` ``(H, W)`` bool (True = consistent and landing inside ``b``) and
        ``error`` ``(H, W)`` float32 forward-backward error in pixels (inf outside).
    """
    h, w = flow_ab.shape[:2]
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    fu = u + flow_ab[..., 0]
    fv = v + flow_ab[..., 1]
    inside = (fu >= 0) & (fu <= w - 1) & (fv >= 0) & (fv <= h - 1)
    back = cv2.remap(flow_ba, fu, fv, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    err = np.linalg.norm(flow_ab + back, axis=-1).astype(np.float32)
    err[~inside] = np.inf
    return (err < threshold) & inside, err


def _area_down(a: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Area-average ``(H, W)`` float32 ``a`` with NaN holes to ``size``; a low-resolution pixel
    is valid only when all high-resolution pixels under it are."""
    valid = np.isfinite(a).astype(np.float32)
    if (a.shape[1], a.shape[0]) == tuple(size):
        return np.nan_to_num(a), valid > 0.5
    s = cv2.resize(np.nan_to_num(a) * valid, size, interpolation=cv2.INTER_AREA)
    v = cv2.resize(valid, size, interpolation=cv2.INTER_AREA)
    return s / np.maximum(v, 1e-6), v > 0.999


def stereo_flow(left: np.ndarray, right: np.ndarray, pf: "PairFlow", size: tuple[int, int], scale: float = 2.0,
                tol: float = 1.0, use_sgbm_matches: bool = True) -> "PairFlow":
    """Left-right flow of a row-aligned pair, checked (and completed) with a stereo matcher.

    OpenCV SGBM (semi-global matching at :func:`flow_size`, its uniqueness and left-right
    checks on; right view by the flip trick) searches the whole disparity range, where
    DIS, coarse-to-fine, underestimates the large disparities of near, thin structures (a
    wrong match that is wrong the same way both ways passes the forward-backward check).

    - ``use_sgbm_matches``: where SGBM finds a match the flow is ``(-d, 0)`` (left->right;
      ``(+d, 0)`` right->left) and valid; elsewhere the DIS flow of ``pf``, valid where its
      forward-backward check passes and it is horizontal within ``tol``.
    - otherwise: the DIS flow, valid where it passes its forward-backward check, is
      horizontal within ``tol`` and, where SGBM finds a match, agrees with it within ``tol``.

    Args:
        left, right: the pair (any size, the same for both; uint8 grey or RGB).
        pf: the DIS flows and masks of the pair at the working ``size``.
    Returns:
        A new :class:`PairFlow` (working-size pixels).
    """
    from ..depth.sgbm import SGBMStereo

    fw, fh = flow_size((left.shape[1], left.shape[0]), size, scale)
    gl, gr = to_gray(resize_image(left, (fw, fh))), to_gray(resize_image(right, (fw, fh)))
    sgbm = SGBMStereo(max_disparity=max(16, fw // 4), block_size=5)
    d_left = sgbm.raw_disparity_numpy(gl, gr)
    d_right = sgbm.raw_disparity_numpy(np.ascontiguousarray(gr[:, ::-1]), np.ascontiguousarray(gl[:, ::-1]))[:, ::-1]
    sx = size[0] / fw
    out = []
    for flow, mask, disp, sign in ((pf.flow_ab, pf.mask_ab, d_left, -1.0), (pf.flow_ba, pf.mask_ba, d_right, 1.0)):
        d, has = _area_down(np.ascontiguousarray(disp), size)
        u_sgbm = sign * d * sx
        ok = mask & (np.abs(flow[..., 1]) <= tol)
        if use_sgbm_matches:
            f = flow.copy()
            f[has] = 0.0
            f[has, 0] = u_sgbm[has]
            out.append((f, ok | has))
        else:
            out.append((flow, ok & ((np.abs(flow[..., 0] - u_sgbm) <= tol) | ~has)))
    return PairFlow(out[0][0], out[1][0], out[0][1], out[1][1])


@dataclass
class PairFlow:
    """Flow between images ``a`` and ``b`` in both directions with their valid masks."""

    flow_ab: np.ndarray  # (H, W, 2) float32
    flow_ba: np.ndarray  # (H, W, 2) float32
    mask_ab: np.ndarray  # (H, W) bool
    mask_ba: np.ndarray  # (H, W) bool

    @staticmethod
    def compute(a: np.ndarray, b: np.ndarray, preset: str = "medium", fb_threshold: float = 1.0,
                size: tuple[int, int] | None = None, scale: float = 1.0, stereo_tol: float = 0.0,
                use_sgbm_matches: bool = True) -> "PairFlow":
        """Flow both ways at the working ``size`` (default: the images' own) and the
        forward-backward masks (threshold in working-size pixels); see :func:`dis_flow_at`.
        ``stereo_tol > 0``: ``a``, ``b`` are a row-aligned left/right pair, checked and
        completed by :func:`stereo_flow`."""
        size = size or (a.shape[1], a.shape[0])
        fab = dis_flow_at(a, b, size, scale, preset)
        fba = dis_flow_at(b, a, size, scale, preset)
        mab, _ = fb_consistency(fab, fba, fb_threshold)
        mba, _ = fb_consistency(fba, fab, fb_threshold)
        pf = PairFlow(fab, fba, mab, mba)
        if stereo_tol > 0:
            pf = stereo_flow(a, b, pf, size, scale, stereo_tol, use_sgbm_matches)
        return pf

    def reversed(self) -> "PairFlow":
        """The same flows seen from ``b``."""
        return PairFlow(self.flow_ba, self.flow_ab, self.mask_ba, self.mask_ab)


class FlowCache:
    """Per-pair flow cache in ``root``: ``lr_IIIIII.npz`` and ``t_IIIIII_JJJJJJ.npz``.

    Flows are at the working ``size``, computed at ``flow_scale`` x that size (see
    :func:`dis_flow_at`) from the images given to :meth:`put` / :meth:`get` (pass the
    input frames, not frames already shrunk to the working size, to gain from it).
    ``stereo_tol > 0`` (row-aligned rigs): the left-right entries go through
    :func:`stereo_flow` (``sgbm_matches``: SGBM's matches replace DIS where SGBM has one).
    The folder name carries the method and resolution (``dis-medium-fb1-x2-st1_384x112``); a
    ``source.json`` records which sequence the flows belong to, and a cache written for
    another source is ignored (recomputed).
    """

    def __init__(self, work_dir: str | Path, size: tuple[int, int], preset: str, fb_threshold: float, source: str,
                 flow_scale: float = 2.0, stereo_tol: float = 0.0, sgbm_matches: bool = True) -> None:
        if not 1.0 <= flow_scale <= 8.0:
            raise ConfigError(f"flow_scale must be in [1, 8], not {flow_scale}")
        w, h = size
        self.size = (w, h)
        tag = f"-st{stereo_tol:g}{'s' if sgbm_matches else ''}" if stereo_tol > 0 else ""
        self.root = Path(work_dir) / "flow" / f"dis-{preset}-fb{fb_threshold:g}-x{flow_scale:g}{tag}_{w}x{h}"
        self.stereo_tol = stereo_tol
        self.sgbm_matches = sgbm_matches
        self.preset = preset
        self.fb_threshold = fb_threshold
        self.flow_scale = flow_scale
        self.hits = 0
        self.misses = 0
        self._count_lock = threading.Lock()
        meta = {"source": source, "size": [w, h], "preset": preset, "fb_threshold": fb_threshold,
                "flow_scale": flow_scale, "stereo_tol": stereo_tol, "sgbm_matches": sgbm_matches}
        if stereo_tol > 0:
            from ..depth.sgbm import MATCHER_VERSION

            meta["sgbm_version"] = MATCHER_VERSION
        meta_path = self.root / "source.json"
        self._valid = False
        if meta_path.is_file():
            try:
                self._valid = json.loads(meta_path.read_text()) == meta
            except (OSError, json.JSONDecodeError):
                self._valid = False
        if not self._valid:
            self.root.mkdir(parents=True, exist_ok=True)
            for old in self.root.glob("*.npz"):
                old.unlink()
            atomic_write_text(meta_path, json.dumps(meta))
            self._valid = True

    @staticmethod
    def key_lr(i: int) -> str:
        return f"lr_{i:06d}"

    @staticmethod
    def key_t(i: int, j: int) -> str:
        return f"t_{i:06d}_{j:06d}"

    def path(self, key: str) -> Path:
        """The cache file of ``key``."""
        return self.root / f"{key}.npz"

    def has(self, key: str) -> bool:
        """True when an entry for ``key`` exists (its content is checked by :meth:`load`)."""
        return self.path(key).is_file()

    def load(self, key: str, shape: tuple[int, int] | None = None) -> PairFlow | None:
        """The cached flow of ``key``, or ``None`` when missing, unreadable or not ``(H, W) = shape``.

        Reads one file; nothing is kept in memory by the cache.
        """
        path = self.path(key)
        if not path.is_file():
            return None
        try:
            with np.load(path) as z:
                pf = PairFlow(z["flow_ab"], z["flow_ba"], z["mask_ab"].astype(bool), z["mask_ba"].astype(bool))
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
            return None  # unreadable cache entry
        if shape is not None and pf.flow_ab.shape[:2] != tuple(shape):
            return None
        return pf

    def put(self, key: str, a: np.ndarray, b: np.ndarray) -> PairFlow:
        """Compute the flow of images ``a``, ``b`` (any size, the same for both) at the
        working size and store it under ``key`` (atomically)."""
        stereo_tol = self.stereo_tol if key.startswith("lr_") else 0.0
        pf = PairFlow.compute(a, b, self.preset, self.fb_threshold, self.size, self.flow_scale, stereo_tol,
                              self.sgbm_matches)
        with atomic_path(self.path(key)) as tmp:
            np.savez_compressed(tmp, flow_ab=pf.flow_ab, flow_ba=pf.flow_ba, mask_ab=pf.mask_ab, mask_ba=pf.mask_ba)
        with self._count_lock:  # put may run on several threads (precompute_flows)
            self.misses += 1
        return pf

    def get(self, key: str, a: np.ndarray, b: np.ndarray) -> PairFlow:
        """Cached flow for ``key`` or compute it from images ``a``, ``b`` and store it."""
        pf = self.load(key, self.size[::-1])
        if pf is not None:
            self.hits += 1
            return pf
        return self.put(key, a, b)


def sequence_flow_cache(work_dir: str | Path, seq, size: tuple[int, int], preset: str = "medium",
                        fb_threshold: float = 1.0, flow_scale: float = 2.0, stereo_tol: float = 1.0,
                        sgbm_matches: bool = True) -> FlowCache:
    """The :class:`FlowCache` of ``seq`` (a :class:`~ecsv_recon.sequence.StereoSequence`) in
    ``work_dir``; its source tag is the sequence root (relative to ``work_dir`` when inside it,
    so a moved run folder keeps its flow), its length and :func:`frames_fingerprint`, so frames
    rewritten under the same names (another clip ingested into the same run folder) are never
    matched with the flow of the old ones. The stereo cross-check (``stereo_tol``) applies only
    when the rig is row-aligned."""
    tol = stereo_tol if seq.rig.row_aligned else 0.0
    root, wd = Path(seq.root).resolve(), Path(work_dir).resolve()
    tag = root.relative_to(wd).as_posix() if root.is_relative_to(wd) else str(root)
    return FlowCache(work_dir, size, preset, fb_threshold, f"{tag}|{len(seq)}|{frames_fingerprint(seq)}", flow_scale,
                     tol, sgbm_matches)


def frames_fingerprint(seq) -> str:
    """A digest of the files the frames of ``seq`` are read from (name, size and modification
    time of each image, or of the videos), without reading them: it changes when a frame is
    rewritten. Empty when the source has no files (a sequence in memory)."""
    src = seq.source
    files = [*getattr(src, "left_paths", []), *getattr(src, "right_paths", [])]
    files += [p for p in (getattr(src, "left_path", None), getattr(src, "right_path", None)) if p is not None]
    stats = []
    for p in files:
        try:
            st = Path(p).stat()
        except OSError:
            continue
        stats.append((Path(p).name, st.st_size, st.st_mtime_ns))
    return hashlib.sha256(json.dumps(stats).encode()).hexdigest()[:16] if stats else ""


FLOW_WORKERS = 2
"""Threads that compute and write flows side by side (:func:`precompute_flows`): on the 2-core
machine the flow stage took 0.7x the wall time of one thread (docs/depth_ttt.md, Speed)."""


def precompute_flows(cache: FlowCache, read_pair: Callable[[int], tuple[np.ndarray, np.ndarray]], n: int,
                     lr: bool, pairs: list[tuple[int, int]], on_entry: Callable[[Path], None] | None = None,
                     lr_frames: Sequence[int] | None = None) -> None:
    """Fill ``cache`` with the left-right flow of frames ``lr_frames`` (default ``0..n-1``;
    when ``lr``) and the temporal (left-left) flow of every pair in ``pairs``; entries
    already there are kept.

    Args:
        read_pair: ``read_pair(i) -> (left, right)`` uint8 images of frame ``i``, best at
            the input resolution so that :attr:`FlowCache.flow_scale` can use it.
        on_entry: called with each entry's file once it is present (progress, file lists).
    """
    jobs = [(cache.key_lr(i), i, None) for i in (range(n) if lr_frames is None else lr_frames)] if lr else []
    jobs += [(cache.key_t(i, j), i, j) for i, j in pairs]
    # the images are read here, in order; the flows are computed and written on FLOW_WORKERS
    # threads (OpenCV and zlib release the GIL), at most 2 * FLOW_WORKERS pairs in flight
    pending: deque[tuple[str, Future | None]] = deque()

    def finish_oldest() -> None:
        key, job = pending.popleft()
        if job is not None:
            job.result()
        if on_entry:
            on_entry(cache.path(key))

    with ThreadPoolExecutor(FLOW_WORKERS) as pool:
        for key, i, j in jobs:
            if cache.has(key):
                cache.hits += 1
                pending.append((key, None))
            else:
                images = read_pair(i) if j is None else (read_pair(i)[0], read_pair(j)[0])
                pending.append((key, pool.submit(cache.put, key, *images)))
            while len(pending) > 2 * FLOW_WORKERS or (pending and pending[0][1] is None):
                finish_oldest()
        while pending:
            finish_oldest()


def resize_image(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize a uint8 image to ``size = (W, H)`` (area filter when shrinking)."""
    w, h = size
    if img.shape[1] == w and img.shape[0] == h:
        return img
    interp = cv2.INTER_AREA if w < img.shape[1] else cv2.INTER_LINEAR
    return cv2.resize(img, (w, h), interpolation=interp)


def parse_size(text: str) -> tuple[int, int]:
    """``"384x112"`` -> ``(384, 112)``; raises :class:`ConfigError` otherwise."""
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"size {text!r} is not WIDTHxHEIGHT (e.g. 384x112)") from None
    if w < 16 or h < 16:
        raise ConfigError(f"size {text!r} is too small (at least 16x16)")
    return w, h
