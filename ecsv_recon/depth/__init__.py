"""Stereo depth backbones behind one interface, and helpers to run them on numpy images.

Interface of every backbone (a ``torch.nn.Module``)
---------------------------------------------------
- ``forward(left, right) -> disparity``: ``left``, ``right`` are ``(B, 3, H, W)`` float in
  ``[0, 1]`` (grey images replicated to 3 channels, RGB as is), a rectified pair, any
  ``H, W``; the output is ``(B, 1, H, W)`` **left-view** disparity in pixels at the input
  resolution, strictly positive, so ``D = f * B / d`` (metres) is finite.
- ``max_disparity``: the largest disparity it can output (pixels at input resolution).
- Deterministic; the learned nets are differentiable end to end and have no batch-norm
  statistics that change in train mode (test-time training at batch size 1 is safe).

Registry :data:`BACKBONES`:
- ``compact`` (default): :class:`~ecsv_recon.depth.compact.CompactStereoNet`, the project's
  net (~0.4M parameters), with weights shipped in ``ecsv_recon/data/backbone_compact.pt``
  (reproduced by ``ecsv-recon train-backbone``).
- ``compact-sgbm``: :class:`~ecsv_recon.depth.refine.SGBMRefineNet`, OpenCV SGBM refined
  by a small learned U-Net (differentiable w.r.t. its parameters, correction only where SGBM
  matched), with weights shipped in ``ecsv_recon/data/backbone_compact_sgbm.pt`` (synthetic
  pairs + self-supervised on the KITTI clip's frames, so not zero-shot on that clip; on the
  two real GT pairs at SGBM's level, by margins of 0.0001-0.03 px, docs/backbone.md).
- ``psmnet``: :class:`~ecsv_recon.depth.psmnet.PSMNet` (stacked hourglass, 5.2M
  parameters, for GPUs); no weights ship, bring them with ``weights=`` (the official
  PSMNet checkpoints load as they are).
- ``sgbm``: :class:`~ecsv_recon.depth.sgbm.SGBMStereo`, OpenCV semi-global matching, no
  parameters, no gradient.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
import numpy as np
import torch

from ..errors import InputError, UserError

DATA_DIR = Path(__file__).resolve().parents[1] / "data"
SHIPPED_COMPACT = DATA_DIR / "backbone_compact.pt"
SHIPPED_COMPACT_SGBM = DATA_DIR / "backbone_compact_sgbm.pt"
WEIGHTS_FORMAT = "ecsv-backbone-v1"


@dataclass(frozen=True)
class BackboneSpec:
    """A registry entry: how to build the net and whether it needs / ships weights."""

    name: str
    summary: str
    learned: bool
    shipped_weights: Path | None


BACKBONES: dict[str, BackboneSpec] = {
    "compact": BackboneSpec("compact", "2D-correlation net, ~0.4M params, CPU test-time training", True, SHIPPED_COMPACT),
    "compact-sgbm": BackboneSpec("compact-sgbm", "SGBM + gated learned U-Net refinement, ~0.14M params", True,
                                 SHIPPED_COMPACT_SGBM),
    "psmnet": BackboneSpec("psmnet", "PSMNet stacked hourglass, 5.2M params, bring weights (GPU)", True, None),
    "sgbm": BackboneSpec("sgbm", "OpenCV StereoSGBM, non-learned baseline", False, None),
}


def build_backbone(name: str = "compact", **kwargs) -> torch.nn.Module:
    """A freshly initialised (untrained) backbone; ``kwargs`` go to its constructor."""
    if name == "compact":
        from .compact import CompactConfig, CompactStereoNet

        cfg = kwargs.pop("config", None)
        if isinstance(cfg, dict):
            cfg = CompactConfig(**cfg)
        return CompactStereoNet(cfg, **kwargs)
    if name == "compact-sgbm":
        from .refine import SGBMRefineNet

        return SGBMRefineNet(kwargs.pop("config", None), **kwargs)
    if name == "psmnet":
        from .psmnet import PSMNet

        return PSMNet(**kwargs)
    if name == "sgbm":
        from .sgbm import SGBMStereo

        return SGBMStereo(**kwargs)
    raise UserError(f"unknown backbone '{name}' (choose from {', '.join(BACKBONES)})")


def load_backbone(name: str = "compact", weights: Path | None = None, device: str = "cpu") -> torch.nn.Module:
    """Build backbone ``name`` with its weights, on ``device``, in eval mode.

    Args:
        name: a key of :data:`BACKBONES`.
        weights: a weights file; ``None`` loads the shipped weights (``compact``,
            ``compact-sgbm``), is
            required for ``psmnet`` and must be ``None`` for ``sgbm``.
        device: ``"cpu"`` or a torch device string such as ``"cuda"``.
    Raises:
        UserError: unknown name, missing weights, unusable device; InputError for a weights
            file that does not exist or does not fit the network.
    """
    if name not in BACKBONES:
        raise UserError(f"unknown backbone '{name}' (choose from {', '.join(BACKBONES)})")
    dev = _device(device)
    spec = BACKBONES[name]
    if not spec.learned:
        if weights is not None:
            raise UserError(f"backbone '{name}' takes no weights file", weights)
        return build_backbone(name).to(dev).eval()
    path = Path(weights) if weights is not None else spec.shipped_weights
    if path is None:
        raise UserError(
            f"backbone '{name}' ships without weights: give a weights file, e.g. the official "
            "PSMNet KITTI-2015 checkpoint"
        )
    if not path.is_file():
        if weights is None:
            raise UserError(f"shipped weights of backbone '{name}' are missing (scripts and docs/backbone.md "
                            "reproduce them)", path)
        raise InputError("weights file not found", path)
    model = _load_weights_file(name, path)
    return model.to(dev).eval()


def _load_weights_file(name: str, path: Path) -> torch.nn.Module:
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a bad file
        raise InputError(f"cannot read weights file ({type(exc).__name__}: {exc})", path) from exc
    if not isinstance(ckpt, dict):
        raise InputError("weights file does not hold a state dict", path)
    if ckpt.get("format") == WEIGHTS_FORMAT:
        if ckpt.get("arch") != name:
            raise InputError(f"weights are for backbone '{ckpt.get('arch')}', not '{name}'", path)
        config = ckpt.get("config")
        if name == "compact-sgbm" and config and "gate" not in config:
            config = {**config, "gate": "none"}  # written before the gate option: correction everywhere
        model = build_backbone(name, **({"config": config} if config else {}))
        state = ckpt["state_dict"]
    else:  # a foreign checkpoint: {'state_dict': ...} or a bare state dict
        model = build_backbone(name)
        state = ckpt.get("state_dict", ckpt)
        state = {k[len("module."):] if k.startswith("module.") else k: v for k, v in state.items()}
    ref = model.state_dict()
    missing = [k for k in ref if k not in state and not k.endswith("num_batches_tracked")]
    unexpected = [k for k in state if k not in ref]
    if missing or unexpected:
        raise InputError(
            f"weights do not fit backbone '{name}': {len(missing)} missing keys (e.g. {missing[:2]}), "
            f"{len(unexpected)} unexpected (e.g. {unexpected[:2]})",
            path,
        )
    bad = [k for k in ref if k in state and tuple(ref[k].shape) != tuple(state[k].shape)]
    if bad:
        raise InputError(f"weights do not fit backbone '{name}': shape mismatch at {bad[:3]}", path)
    full = {k: state[k].to(ref[k].dtype) if k in state else ref[k] for k in ref}
    model.load_state_dict(full)
    return model


def save_weights(model: torch.nn.Module, path: Path, meta: dict | None = None, half: bool = True) -> None:
    """Write ``model``'s weights (float16 if ``half``) with its architecture, atomically."""
    from ..io.atomic import atomic_path

    desc = model.describe() if hasattr(model, "describe") else {"arch": type(model).__name__, "config": None}
    state = {k: (v.half() if half and v.is_floating_point() else v).detach().cpu().clone() for k, v in model.state_dict().items()}
    payload = {"format": WEIGHTS_FORMAT, **desc, "state_dict": state, "meta": meta or {}}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def _device(device: str) -> torch.device:
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise UserError(f"unknown device '{device}'") from exc
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise UserError(f"device '{device}' requested but torch sees no CUDA GPU")
    return dev


# ----------------------------------------------------------------------------- numpy helpers


def image_to_tensor(image: np.ndarray) -> torch.Tensor:
    """uint8 or uint16 ``(H, W)`` grey or ``(H, W, 3)`` RGB (or float in [0, 1]) -> ``(1, 3, H, W)``
    float32 in ``[0, 1]``; grey is replicated to 3 channels.

    Raises:
        TypeError: another dtype; ValueError: float values outside [0, 1] (a 0-255 image held
            as float: pass it as uint8), another shape.
    """
    a = np.asarray(image)
    if a.dtype in (np.uint8, np.uint16):
        a = a.astype(np.float32) / float(np.iinfo(a.dtype).max)
    elif np.issubdtype(a.dtype, np.floating):
        a = a.astype(np.float32)
        if a.size and not (np.nanmin(a) >= -1e-6 and np.nanmax(a) <= 1 + 1e-6):
            raise ValueError(f"a float image must hold values in [0, 1], not {np.nanmin(a):g}..{np.nanmax(a):g} "
                             "(a 0-255 image: pass it as uint8)")
    else:
        raise TypeError(f"image must be uint8, uint16 or float in [0, 1], not {a.dtype}")
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"image must be (H, W) or (H, W, 3), got {a.shape}")
    return torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1)))[None]


def predict_disparity(
    model: torch.nn.Module,
    left: np.ndarray,
    right: np.ndarray,
    size: tuple[int, int] | None = None,
) -> np.ndarray:
    """Left disparity of a rectified numpy pair, at ``size``.

    Args:
        model: a backbone (see the module docstring).
        left, right: uint8 ``(H, W)`` grey or ``(H, W, 3)`` RGB images of the same size.
        size: ``(W, H)`` to resize both images to before predicting (``cv2.INTER_AREA`` when
            shrinking, linear when enlarging); ``None`` keeps the input size.
    Returns:
        ``(H_size, W_size)`` float32 disparity in pixels **of the resized image**. Disparity
        scales with the width: ``d_size = d_original * W_size / W_original`` (and the focal
        length scales the same way, so ``D = f_size * B / d_size`` is unchanged).
    """
    import cv2

    if left.shape != right.shape:
        raise ValueError(f"left {left.shape} and right {right.shape} differ in size")
    if size is not None:
        w, h = int(size[0]), int(size[1])
        if (w, h) != (left.shape[1], left.shape[0]):
            interp = cv2.INTER_AREA if w < left.shape[1] else cv2.INTER_LINEAR
            left = cv2.resize(left, (w, h), interpolation=interp)
            right = cv2.resize(right, (w, h), interpolation=interp)
    dev = next((p.device for p in model.parameters()), torch.device("cpu"))
    with torch.no_grad():
        d = model(image_to_tensor(left).to(dev), image_to_tensor(right).to(dev))
    return d[0, 0].float().cpu().numpy().astype(np.float32)


def right_view_disparity(model: torch.nn.Module, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """Disparity of the **right** view ``(B, 1, H, W)`` (pixels, > 0; ``x_right + d`` is the
    matching left column), from the same left-view network run on the horizontally flipped,
    swapped pair. Differentiable like the forward pass."""
    flip = lambda t: torch.flip(t, dims=[-1])  # noqa: E731
    return flip(model(flip(right), flip(left)))


__all__: list[str] = [
    "BACKBONES",
    "BackboneSpec",
    "build_backbone",
    "image_to_tensor",
    "load_backbone",
    "predict_disparity",
    "right_view_disparity",
    "save_weights",
]
