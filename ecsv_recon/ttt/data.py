"""Data access of test-time training: frames read on demand, D^0 maps on disk, poses.

Nothing per frame is held for the whole sequence: :class:`FrameReader` keeps a small LRU
of uint8 frames, :class:`DepthStore` reads one map with a seek and a read.
"""

from __future__ import annotations

import json
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np
import torch

from ..errors import InputError
from ..io.atomic import atomic_path, atomic_write_text
from ..io.images import to_rgb
from ..sequence import StereoSequence
from .flow import resize_image


def images_to_tensor(imgs: np.ndarray, device) -> torch.Tensor:
    """uint8 ``(B, H, W, 3)`` RGB -> ``(B, 3, H, W)`` float in [0, 1] on ``device``."""
    return torch.from_numpy(np.ascontiguousarray(imgs.transpose(0, 3, 1, 2))).to(device).float() / 255.0


class MapSequence(Sequence):
    """``n`` per-frame maps read on access (``read(i) -> (H, W)`` array or None), so a whole
    run's depth is never held at once."""

    def __init__(self, n: int, read: Callable[[int], np.ndarray | None]) -> None:
        self.n, self.read = n, read

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i):  # type: ignore[override]
        if not 0 <= i < self.n:
            raise IndexError(i)
        return self.read(i)


def valid_pose_mask(T_wc: np.ndarray) -> np.ndarray:
    """``(N,)`` True where the camera-to-world pose ``T_wc (N, 4, 4)`` is finite."""
    return np.all(np.isfinite(T_wc.reshape(len(T_wc), -1)), axis=1)


def check_poses(T_wc: np.ndarray, n: int) -> np.ndarray:
    """``T_wc`` as float64 ``(n, 4, 4)``; InputError for another shape."""
    T_wc = np.asarray(T_wc, dtype=np.float64)
    if T_wc.shape != (n, 4, 4):
        raise InputError(f"poses have shape {T_wc.shape}, expected ({n}, 4, 4) for this sequence")
    return T_wc


class FrameReader:
    """Working-size uint8 RGB frames ``(H, W, 3)`` read on demand from ``seq`` (resized to
    ``size``; ``None`` keeps the input size), with a small LRU of the last ``capacity`` frames: memory O(capacity), not O(N).
    ``seconds`` accumulates the reading time."""

    def __init__(self, seq: StereoSequence, size: tuple[int, int] | None, capacity: int = 12) -> None:
        self.seq, self.size, self.capacity = seq, size, max(1, capacity)
        self._lru: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self.seconds = 0.0

    def pair(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """``(left, right)`` of frame ``i``."""
        if i in self._lru:
            self._lru.move_to_end(i)
            return self._lru[i]
        t0 = time.perf_counter()
        f = self.seq.frame(i)
        if self.size is None:
            p = (to_rgb(f.left), to_rgb(f.right))
        else:
            p = (to_rgb(resize_image(f.left, self.size)), to_rgb(resize_image(f.right, self.size)))
        self.seconds += time.perf_counter() - t0
        self._lru[i] = p
        while len(self._lru) > self.capacity:
            self._lru.popitem(last=False)
        return p

    def tensors(self, frames: list[int], device) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, 3, H, W)`` float tensors in [0, 1] (left, right) of ``frames``."""
        return pairs_to_tensors([self.pair(i) for i in frames], device)


def pairs_to_tensors(pairs: list[tuple[np.ndarray, np.ndarray]], device) -> tuple[torch.Tensor, torch.Tensor]:
    """``(left, right)`` ``(B, 3, H, W)`` float tensors in [0, 1] of ``B`` uint8 RGB image pairs."""
    return (images_to_tensor(np.stack([p[0] for p in pairs]), device),
            images_to_tensor(np.stack([p[1] for p in pairs]), device))


def _nbytes(value: object) -> int:
    """Bytes of the numpy arrays and torch tensors in ``value`` (one, a tuple, list or dict of
    them, or an object whose attributes hold them, at any depth)."""
    if isinstance(value, np.ndarray):
        return value.nbytes
    if isinstance(value, torch.Tensor):
        return value.element_size() * value.nelement()
    if isinstance(value, dict):
        return sum(_nbytes(v) for v in value.values())
    if isinstance(value, (tuple, list)):
        return sum(_nbytes(v) for v in value)
    return _nbytes(vars(value)) if hasattr(value, "__dict__") else 0


class MemoryCache:
    """Values made once and kept by key, the least recently used dropped beyond ``budget_bytes``
    (counted by the bytes of their numpy arrays; 0: nothing is kept). One thread at a time."""

    def __init__(self, budget_bytes: int) -> None:
        self.budget = max(0, int(budget_bytes))
        self._items: OrderedDict[object, tuple[object, int]] = OrderedDict()
        self.bytes = 0
        self.hits = 0
        self.misses = 0

    def get(self, key: object, make: Callable[[], object]) -> object:
        """The value of ``key``, made by ``make()`` (and kept, if it fits) when not held."""
        if key in self._items:
            self._items.move_to_end(key)
            self.hits += 1
            return self._items[key][0]
        self.misses += 1
        value = make()
        size = _nbytes(value)
        if 0 < size <= self.budget:
            self._items[key] = (value, size)
            self.bytes += size
            while self.bytes > self.budget:
                _, (_, dropped) = self._items.popitem(last=False)
                self.bytes -= dropped
        return value


class DepthStore:
    """``(N, H, W)`` float32 maps in one uncompressed ``.npy`` file, written in order batch by
    batch and read back frame by frame (a seek and a read, nothing mapped), so neither side
    holds more than a batch. A side file ``<name>.json`` records the run key and the shape;
    it is written after the array, so an interrupted write is never taken as complete."""

    def __init__(self, path: Path, shape: tuple[int, int, int]) -> None:
        self.path = Path(path)
        self.meta_path = self.path.with_suffix(".json")
        self.shape = tuple(int(x) for x in shape)
        self._offset: int | None = None

    def valid(self, key: str) -> bool:
        """True when the stored maps belong to ``key`` and have this shape, complete."""
        try:
            meta = json.loads(self.meta_path.read_text())
            if meta.get("key") != key or tuple(meta.get("shape", ())) != self.shape:
                return False
            off = self._header_offset()
        except (OSError, ValueError, KeyError):
            return False
        n, h, w = self.shape
        return self.path.stat().st_size == off + n * h * w * 4

    def _header_offset(self) -> int:
        if self._offset is None:
            with open(self.path, "rb") as f:
                version = np.lib.format.read_magic(f)
                read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                shape, fortran, dtype = read_header(f)
                if tuple(shape) != self.shape or fortran or dtype != np.dtype("<f4"):
                    raise ValueError(f"{self.path}: unexpected array {shape} {dtype}")
                self._offset = f.tell()
        return self._offset

    def write(self, key: str, batches: Iterator[np.ndarray]) -> None:
        """Write the maps from ``batches`` (each ``(b, H, W)``, in frame order), then the key."""
        n, h, w = self.shape
        self.meta_path.unlink(missing_ok=True)
        self._offset = None
        written = 0
        with atomic_path(self.path) as tmp:
            with open(tmp, "wb") as f:
                np.lib.format.write_array_header_1_0(f, {"descr": "<f4", "fortran_order": False, "shape": (n, h, w)})
                for b in batches:
                    b = np.ascontiguousarray(b, dtype="<f4")
                    if b.shape[1:] != (h, w):
                        raise ValueError(f"depth batch of shape {b.shape}, expected (b, {h}, {w})")
                    f.write(b.tobytes())
                    written += len(b)
            if written != n:
                raise ValueError(f"{written} depth maps written, expected {n}")
        atomic_write_text(self.meta_path, json.dumps({"key": key, "shape": list(self.shape)}))

    def read(self, frames: list[int]) -> np.ndarray:
        """``(len(frames), H, W)`` float32 maps of ``frames``."""
        n, h, w = self.shape
        off = self._header_offset()
        out = np.empty((len(frames), h, w), np.float32)
        with open(self.path, "rb") as f:
            for k, i in enumerate(frames):
                f.seek(off + int(i) * h * w * 4)
                out[k] = np.frombuffer(f.read(h * w * 4), "<f4").reshape(h, w)
        return out

    def array(self) -> np.ndarray:
        """All maps as a read-only memory map ``(N, H, W)`` (pages load as they are touched)."""
        return np.load(self.path, mmap_mode="r")
