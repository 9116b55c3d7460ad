"""Depth from a stereo backbone at the working resolution: one pair, a whole sequence, or
the frozen initial depth ``D^0`` in batches (the form test-time training starts from).

Convention: depth ``D = f * B / max(d, min_disparity)`` (metres, z in the left camera) from
the backbone's left disparity ``d`` (pixels of the working resolution), ``f`` the scaled left
focal length, ``B`` the baseline.
"""

from __future__ import annotations

import contextlib
import hashlib
from collections.abc import Iterator

import numpy as np
import torch

from ..io.images import to_rgb
from ..rig import StereoRig
from ..sequence import StereoSequence
from .data import FrameReader, images_to_tensor
from .flow import resize_image

D0_BATCH = 4
"""Frames per forward pass of :func:`initial_depth_batches` (results depend on it in the last bits)."""


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """torch's CPU threads set to ``n`` inside the block (0: left as they are), restored after.
    The compact net's results depend on the thread count in the last bits (its correlation
    volume is a matrix product), so a run that fixes the count gives the same bits anywhere."""
    previous = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def disparity_to_depth_t(disp: torch.Tensor, focal: float, baseline: float, min_disp: float) -> torch.Tensor:
    """``D = f B / max(d, min_disp)`` for ``(B, 1, H, W)`` tensors."""
    return focal * baseline / disp.clamp(min=min_disp)


def weights_fingerprint(model: torch.nn.Module) -> str:
    """Short hash of a model's weights (so caches of D^0 and checkpoints follow the start weights)."""
    h = hashlib.sha1()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:12]


@torch.no_grad()
def initial_depth_batches(model: torch.nn.Module, frames: FrameReader, rig: StereoRig, device: str | torch.device,
                          min_disparity: float, batch: int = D0_BATCH) -> Iterator[np.ndarray]:
    """D^0 of every frame of ``frames`` in order, ``batch`` frames per forward pass.

    Yields ``(b, H, W)`` float32 depth in metres at the size of ``rig`` (the working size,
    which ``frames`` must deliver). The model is put in ``eval()`` mode.
    """
    model.eval()
    n = len(frames.seq)
    for b0 in range(0, n, batch):
        il, ir = frames.tensors(list(range(b0, min(b0 + batch, n))), device)
        disp = model(il, ir)
        yield disparity_to_depth_t(disp, rig.focal, rig.baseline, min_disparity)[:, 0].cpu().numpy().astype(np.float32)


@torch.no_grad()
def predict_depth(model: torch.nn.Module, left: np.ndarray, right: np.ndarray, rig: StereoRig, device: str = "cpu",
                  min_disparity: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Metric depth of one stereo pair (puts ``model`` in ``eval()`` mode).

    Args:
        left, right: uint8 images (grey or RGB) of any size; they are resized to the
            size of ``rig``. ``rig``: the rig at the working resolution.

    Returns:
        ``(depth, disparity)``, each ``(H, W)`` float32 at the working resolution:
        ``depth = f * B / max(d, min_disparity)`` in metres, ``d`` the left disparity in pixels
        of the resized image.
    Raises:
        TypeError: images other than uint8.
    """
    if np.asarray(left).dtype != np.uint8 or np.asarray(right).dtype != np.uint8:
        raise TypeError(f"left and right must be uint8 images, not {np.asarray(left).dtype} and {np.asarray(right).dtype}")
    model.eval()
    size = (rig.width, rig.height)
    dev = torch.device(device)
    l = images_to_tensor(to_rgb(resize_image(left, size))[None], dev)
    r = images_to_tensor(to_rgb(resize_image(right, size))[None], dev)
    d = model(l, r)
    depth = disparity_to_depth_t(d, rig.focal, rig.baseline, min_disparity)
    return depth[0, 0].cpu().numpy().astype(np.float32), d[0, 0].cpu().numpy().astype(np.float32)


def infer_depth(
    model: torch.nn.Module,
    seq: StereoSequence,
    size: tuple[int, int] | None = None,
    rig: StereoRig | None = None,
    device: str = "cpu",
    min_disparity: float = 0.05,
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Metric depth of every frame at the working resolution (:func:`predict_depth`).

    Args:
        model: a backbone; ``seq``: the sequence; ``size``: ``(W, H)`` (None: the sequence's).
        rig: the rig at full resolution (default ``seq.rig``); it is scaled to ``size``.

    Yields:
        ``(depth, disparity)`` per frame, each ``(H, W)`` float32.
    """
    rig = rig or seq.rig
    if size is not None:
        rig = rig.scaled(*size)
    for i in range(len(seq)):
        f = seq.frame(i)
        yield predict_depth(model, f.left, f.right, rig, device, min_disparity)
