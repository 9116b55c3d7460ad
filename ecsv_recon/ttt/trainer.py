"""Test-time training (TTT) of a stereo backbone on one sequence, and depth inference.

Pipeline (:func:`run_ttt`): resize every stereo pair to the working size, compute DIS flow
and consistency masks for the left-right pairs and the temporal pairs (cached in
``work_dir/flow``), predict the initial depth ``D^0`` with the frozen starting weights
(cached in ``work_dir/ttt/d0.npz``), fix the edge masks from ``D^0``, then optimise the
enabled losses with Adam for ``epochs`` epochs, writing a checkpoint after every epoch.

Convention
----------
- Depth ``D = f * B / d`` (metres) from the backbone's left disparity ``d`` at the working
  resolution, ``f`` the scaled left focal length, ``B`` the baseline.
- Right-view depth (for the disparity term of L^LR, NOTES point 2): the backbone run on the
  horizontally flipped, swapped pair, ``d_r = flip(net(flip(R), flip(L)))``, converted with
  the right focal length: ``D_r = f_r * B / d_r``. Flipping turns the right view into a
  "left" view whose matches lie to its left, which is what the network was trained on.
  By default it is a target without gradient (``right_view_grad=False``).
- ``Q_ij = inv(T_wc[j]) @ T_wc[i]`` maps camera ``i`` into camera ``j``; a temporal pair is
  scored in both directions (``i -> j`` and ``j -> i``). Frames with a non-finite pose are
  left out of L^T (they still get L^LR, L^MS and L^C).
- A step is a group of ``pairs_per_step`` neighbouring temporal pairs (group order shuffled
  with the seed each epoch) and the frames they touch: every frame's depth is computed once
  per step and reused by all its pairs. Each frame's L^LR, L^MS and L^C are counted once per epoch, in
  the first step that contains it. The step loss is
  ``w_lr * mean(L^LR) + w_t * mean(L^T) + w_ms * mean(L^MS) + w_c * mean(L^C)`` over the
  items of the step.
- The model runs in ``eval()`` mode during TTT (no batch statistics, no dropout); the
  gradients still flow to every parameter.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..errors import ConfigError, InputError
from ..io.atomic import atomic_path
from ..io.images import to_rgb
from ..progress import NullProgress, Progress
from ..rig import StereoRig
from ..sequence import StereoSequence
from . import losses as L
from .flow import FlowCache, PairFlow, make_pairs, resize_image

LOSS_NAMES = ("lr", "t", "ms", "c")


@dataclass
class TTTConfig:
    """Settings of one test-time-training run (paper defaults; see ``docs/depth_ttt.md``)."""

    losses: tuple[str, ...] = ("lr", "t", "ms", "c")
    """Enabled losses, a subset of ``lr`` (L^LR), ``t`` (L^T), ``ms`` (L^MS), ``c`` (L^C)."""
    w_lr: float = 1.0
    w_t: float = 1.0
    w_ms: float = 1.0
    w_c: float = 1.0
    lam: float = 0.1
    """lambda: weight of the disparity term inside L^LR and L^T."""
    epochs: int = 20
    lr: float = 4e-5
    """Adam learning rate."""
    size: tuple[int, int] = (384, 112)
    """Working resolution ``(W, H)``."""
    pairs: str = "consecutive"
    """Temporal pair scheme: ``consecutive`` or ``hierarchical``."""
    pairs_per_step: int = 4
    seed: int = 0
    device: str = "cpu"
    flow_preset: str = "medium"
    fb_threshold: float = 1.0
    joint_mask: bool = True
    """L^T pixels must also be consistent in the left-right flow (the paper's joint mask M)."""
    scales: tuple[int, ...] = L.DEFAULT_SCALES
    edge_share: float = 0.05
    """alpha: share of pixels per scale taken as edges (global quantile of D^0's gradients)."""
    ms_alpha_floor: float = 0.02
    c_alpha_floor: float = 1.05
    contrastive: str = "hinge"
    """L^C form: ``hinge`` (keep edges at least alpha) or ``squared`` (paper's literal formula)."""
    min_disparity: float = 0.05
    """Disparities are clamped to at least this (pixels) before ``D = f B / d``."""
    right_view_grad: bool = False
    """Backpropagate through the right-view depth too (the target of L^LR's disparity term).
    Off by default: the right view is then a forward pass without gradient, ~40 % less work."""

    def validate(self) -> "TTTConfig":
        bad = [x for x in self.losses if x not in LOSS_NAMES]
        if bad:
            raise ConfigError(f"unknown loss(es) {', '.join(bad)}; choose from {', '.join(LOSS_NAMES)}")
        if self.epochs < 0:
            raise ConfigError(f"epochs must be >= 0, not {self.epochs}")
        if self.lr <= 0 or not np.isfinite(self.lr):
            raise ConfigError(f"learning rate must be positive, not {self.lr}")
        if self.pairs_per_step < 1:
            raise ConfigError("pairs_per_step must be >= 1")
        if not 0 < self.edge_share < 0.5:
            raise ConfigError(f"edge_share must be in (0, 0.5), not {self.edge_share}")
        if self.contrastive not in ("hinge", "squared"):
            raise ConfigError(f"contrastive must be 'hinge' or 'squared', not {self.contrastive!r}")
        if self.pairs not in ("consecutive", "hierarchical"):
            raise ConfigError(f"pairs must be 'consecutive' or 'hierarchical', not {self.pairs!r}")
        return self

    def key(self) -> str:
        """Hash of the settings that change the result (not the device)."""
        d = asdict(self)
        d.pop("device")
        return hashlib.sha1(json.dumps(d, sort_keys=True, default=list).encode()).hexdigest()[:12]


@dataclass
class TTTResult:
    """What :func:`run_ttt` returns.

    ``epochs``: one dict per epoch (``epoch``, ``loss``, ``lr``/``t``/``ms``/``c`` means,
    ``steps``, ``skipped``, ``seconds``). ``d0``: ``(N, H, W)`` float32 initial depth.
    ``state_dict``: the final weights (CPU tensors).
    """

    epochs: list[dict]
    skipped_steps: int
    timings: dict[str, float]
    state_dict: dict
    d0: np.ndarray
    temporal_pairs: list[tuple[int, int]]
    edge_share: dict[int, tuple[float, float]]
    resumed_from: int | None = None
    notes: list[str] = field(default_factory=list)


# ----------------------------------------------------------------------------- helpers
def load_frames(seq: StereoSequence, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """All frames resized to ``size`` as uint8 RGB ``(N, H, W, 3)`` (left, right)."""
    lefts, rights = [], []
    for i in range(len(seq)):
        f = seq.frame(i)
        lefts.append(to_rgb(resize_image(f.left, size)))
        rights.append(to_rgb(resize_image(f.right, size)))
    return np.stack(lefts), np.stack(rights)


def _to_tensor(imgs: np.ndarray, device) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(imgs.transpose(0, 3, 1, 2))).to(device).float() / 255.0


def disparity_to_depth_t(disp: torch.Tensor, focal: float, baseline: float, min_disp: float) -> torch.Tensor:
    """``D = f B / max(d, min_disp)`` for ``(B, 1, H, W)`` tensors."""
    return focal * baseline / disp.clamp(min=min_disp)


def predict_right_disparity(model: torch.nn.Module, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """Right-view disparity ``flip(net(flip(R), flip(L)))`` (``(B, 1, H, W)``, pixels, > 0)."""
    return torch.flip(model(torch.flip(right, dims=[-1]), torch.flip(left, dims=[-1])), dims=[-1])


def valid_pose_mask(T_wc: np.ndarray) -> np.ndarray:
    """``(N,)`` True where the pose is finite."""
    return np.all(np.isfinite(T_wc.reshape(len(T_wc), -1)), axis=1)


def _check_poses(T_wc: np.ndarray, n: int) -> np.ndarray:
    T_wc = np.asarray(T_wc, dtype=np.float64)
    if T_wc.shape != (n, 4, 4):
        raise InputError(f"poses have shape {T_wc.shape}, expected ({n}, 4, 4) for this sequence")
    return T_wc


@torch.no_grad()
def _predict_all(model, imgs_l: torch.Tensor, imgs_r: torch.Tensor, batch: int = 4) -> torch.Tensor:
    out = []
    for k in range(0, len(imgs_l), batch):
        out.append(model(imgs_l[k : k + batch], imgs_r[k : k + batch]))
    return torch.cat(out)


def weights_fingerprint(model: torch.nn.Module) -> str:
    """Short hash of a model's weights (so caches of D^0 and checkpoints follow the start weights)."""
    h = hashlib.sha1()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:12]


def _atomic_torch_save(obj, path: Path) -> None:
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def _plan_epoch(n: int, tpairs: list[tuple[int, int]], cfg: TTTConfig, rng: np.random.Generator) -> list[tuple[list[int], list[tuple[int, int]], list[int]]]:
    """Steps of one epoch: ``(frames, temporal pairs, frames scored for LR/MS/C)``.

    The pairs (sorted by frame) are rotated by a random offset and cut into groups of
    ``pairs_per_step`` neighbouring pairs, so a group of 4 consecutive pairs touches 5
    frames (random groups would touch up to 8); the group order is shuffled.
    """
    frame_losses = any(x in cfg.losses for x in ("lr", "ms", "c"))
    steps = []
    seen: set[int] = set()
    if "t" in cfg.losses and tpairs:
        ordered = sorted(tpairs)
        off = int(rng.integers(0, cfg.pairs_per_step)) if len(ordered) > cfg.pairs_per_step else 0
        ordered = ordered[off:] + ordered[:off]
        groups = [ordered[k : k + cfg.pairs_per_step] for k in range(0, len(ordered), cfg.pairs_per_step)]
        for g in rng.permutation(len(groups)):
            group = groups[g]
            frames = sorted({f for p in group for f in p})
            own = [f for f in frames if f not in seen] if frame_losses else []
            seen.update(frames)
            steps.append((frames, group, own))
    if frame_losses:
        rest = sorted(int(f) for f in range(n) if f not in seen)
        per = cfg.pairs_per_step + 1
        chunks = [rest[k : k + per] for k in range(0, len(rest), per)]
        for c in rng.permutation(len(chunks)) if chunks else []:
            steps.append((chunks[c], [], chunks[c]))
    return steps


# ----------------------------------------------------------------------------- TTT
def run_ttt(
    seq: StereoSequence,
    T_wc: np.ndarray | None,
    model: torch.nn.Module,
    config: TTTConfig,
    work_dir: str | Path,
    progress: Progress | None = None,
) -> TTTResult:
    """Fine-tune ``model`` in place on ``seq`` with the losses of ``config``.

    Args:
        seq: the stereo sequence (its rig is used, scaled to ``config.size``).
        T_wc: ``(N, 4, 4)`` camera-to-world poses of the left camera (NaN rows = unknown);
            required when ``"t"`` is among the losses.
        model: a backbone (``forward(left, right) -> (B, 1, H, W)`` left disparity).
        config: :class:`TTTConfig`.
        work_dir: run folder; ``flow/`` and ``ttt/`` (D^0, checkpoints) go below it.
        progress: receives ``start("ttt", total_steps)`` and ``advance(loss=...)``.

    Returns:
        :class:`TTTResult`. An existing checkpoint for the same settings and sequence is
        resumed at the next epoch. A step whose loss or gradient is not finite is skipped
        (no optimiser step) and counted in ``skipped_steps``.
    """
    cfg = config.validate()
    progress = progress or NullProgress()
    work_dir = Path(work_dir)
    device = torch.device(cfg.device)
    n = len(seq)
    if n == 0:
        raise InputError("sequence has no frames", seq.root)
    if "t" in cfg.losses:
        if T_wc is None:
            raise InputError("the temporal loss needs poses (give poses or drop 't' from the losses)", seq.root)
        T_wc = _check_poses(T_wc, n)
    torch.manual_seed(cfg.seed)
    timings: dict[str, float] = {}
    notes: list[str] = []
    W, H = cfg.size
    rig = seq.rig.scaled(W, H)

    # --- preprocessing: frames, flows, masks
    t0 = time.perf_counter()
    lefts, rights = load_frames(seq, cfg.size)
    timings["read_frames_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    cache = FlowCache(work_dir, cfg.size, cfg.flow_preset, cfg.fb_threshold, f"{seq.root}|{n}")
    lr_flow: dict[int, PairFlow] = {}
    if "lr" in cfg.losses or ("t" in cfg.losses and cfg.joint_mask):
        for i in range(n):
            lr_flow[i] = cache.get(cache.key_lr(i), lefts[i], rights[i])
    tpairs: list[tuple[int, int]] = []
    t_flow: dict[tuple[int, int], PairFlow] = {}
    if "t" in cfg.losses:
        ok = valid_pose_mask(T_wc)
        all_pairs = make_pairs(n, cfg.pairs)
        tpairs = [(i, j) for i, j in all_pairs if ok[i] and ok[j]]
        if len(tpairs) < len(all_pairs):
            notes.append(f"{len(all_pairs) - len(tpairs)} temporal pair(s) dropped: a frame has no pose")
        for i, j in tpairs:
            t_flow[(i, j)] = cache.get(cache.key_t(i, j), lefts[i], lefts[j])
    timings["flow_s"] = time.perf_counter() - t0
    timings["flow_cache_hits"] = float(cache.hits)

    imgs_l = _to_tensor(lefts, device)
    imgs_r = _to_tensor(rights, device)
    f_l, f_r, base = float(rig.K_left[0, 0]), float(rig.K_right[0, 0]), rig.baseline

    # --- D^0 (frozen) and edge masks
    model.eval()
    run_key = f"{cfg.key()}|{weights_fingerprint(model)}|{seq.root}|{n}"
    ttt_dir = work_dir / "ttt"
    d0_path = ttt_dir / "d0.npz"
    t0 = time.perf_counter()
    d0 = None
    if d0_path.is_file():
        try:
            with np.load(d0_path) as z:
                if str(z["key"]) == run_key and z["depth"].shape == (n, H, W):
                    d0 = z["depth"]
        except (OSError, KeyError, ValueError):
            d0 = None
    if d0 is None:
        disp0 = _predict_all(model, imgs_l, imgs_r)
        d0 = disparity_to_depth_t(disp0, f_l, base, cfg.min_disparity)[:, 0].cpu().numpy().astype(np.float32)
        with atomic_path(d0_path) as tmp:
            np.savez_compressed(tmp, depth=d0, key=np.array(run_key))
    timings["d0_s"] = time.perf_counter() - t0
    d0_t = torch.from_numpy(d0)[:, None].to(device)
    thr = L.edge_thresholds(d0_t.cpu(), cfg.scales, cfg.edge_share, cfg.ms_alpha_floor, cfg.c_alpha_floor)
    masks_all = L.edge_masks(d0_t, thr)
    edge_share = masks_all.share()

    def flow_t(pf_flow: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(pf_flow).to(device)

    lr_t = {i: (flow_t(pf.flow_ab), torch.from_numpy(pf.mask_ab).to(device)) for i, pf in lr_flow.items()}
    tt: dict[tuple[int, int], tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}
    for (i, j), pf in t_flow.items():
        m_ij, m_ji = pf.mask_ab, pf.mask_ba
        if cfg.joint_mask:
            m_ij = m_ij & lr_flow[i].mask_ab
            m_ji = m_ji & lr_flow[j].mask_ab
        Q_ji = np.linalg.inv(T_wc[j]) @ T_wc[i]  # camera i -> camera j
        tt[(i, j)] = (flow_t(pf.flow_ab), torch.from_numpy(m_ij).to(device), torch.as_tensor(Q_ji, dtype=torch.float32, device=device))
        tt[(j, i)] = (flow_t(pf.flow_ba), torch.from_numpy(m_ji).to(device), torch.as_tensor(np.linalg.inv(Q_ji), dtype=torch.float32, device=device))
    K_l = torch.as_tensor(rig.K_left, dtype=torch.float32, device=device)[None]
    K_r = torch.as_tensor(rig.K_right, dtype=torch.float32, device=device)[None]
    T_rl = torch.as_tensor(rig.T_rl, dtype=torch.float32, device=device)[None]

    # --- optimiser, resume
    optim = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    ckpt_path = ttt_dir / "checkpoint.pt"
    ckpt_key = run_key
    history: list[dict] = []
    start_epoch = 0
    resumed_from = None
    skipped_total = 0
    if ckpt_path.is_file():
        try:
            ck = torch.load(ckpt_path, map_location=device, weights_only=False)
        except Exception:  # an unreadable checkpoint is ignored and overwritten
            ck = None
        if ck is not None and ck.get("key") == ckpt_key:
            model.load_state_dict(ck["model"])
            optim.load_state_dict(ck["optim"])
            history = list(ck["history"])
            start_epoch = int(ck["epoch"]) + 1
            skipped_total = int(ck.get("skipped", 0))
            resumed_from = start_epoch
    rng_plan = [np.random.default_rng([cfg.seed, e]) for e in range(cfg.epochs)]
    plans = [_plan_epoch(n, tpairs, cfg, r) for r in rng_plan]
    total = sum(len(p) for p in plans[start_epoch:])
    progress.start("ttt", total=total)
    t_train = time.perf_counter()
    params = [p for p in model.parameters() if p.requires_grad]
    for epoch in range(start_epoch, cfg.epochs):
        torch.manual_seed(cfg.seed * 1000 + epoch)
        te = time.perf_counter()
        sums = {k: 0.0 for k in ("loss", *LOSS_NAMES)}
        counts = {k: 0 for k in sums}
        skipped = 0
        for frames, group, own in plans[epoch]:
            idx = {f: k for k, f in enumerate(frames)}
            need_right = "lr" in cfg.losses and bool(own)
            disp = model(imgs_l[frames], imgs_r[frames])
            depth = disparity_to_depth_t(disp, f_l, base, cfg.min_disparity)
            terms: dict[str, list[torch.Tensor]] = {k: [] for k in LOSS_NAMES}
            if need_right:
                own_idx = [idx[f] for f in own]
                with torch.set_grad_enabled(cfg.right_view_grad):
                    disp_r = predict_right_disparity(model, imgs_l[own], imgs_r[own])
                depth_r = disparity_to_depth_t(disp_r, f_r, base, cfg.min_disparity)
                fl = torch.stack([lr_t[f][0] for f in own])
                ml = torch.stack([lr_t[f][1] for f in own])
                b = len(own)
                pt = L.pair_loss(depth[own_idx], depth_r, fl, ml, K_l.expand(b, 3, 3), K_r.expand(b, 3, 3), T_rl.expand(b, 4, 4), cfg.lam)
                terms["lr"].append(pt.loss)
            if group:
                src, tgt, fls, mks, Qs = [], [], [], [], []
                for i, j in group:
                    for a, c in ((i, j), (j, i)):
                        fl, mk, Q = tt[(a, c)]
                        src.append(idx[a]); tgt.append(idx[c]); fls.append(fl); mks.append(mk); Qs.append(Q)
                b = len(src)
                pt = L.pair_loss(depth[src], depth[tgt], torch.stack(fls), torch.stack(mks), K_l.expand(b, 3, 3), K_l.expand(b, 3, 3), torch.stack(Qs), cfg.lam)
                terms["t"].append(pt.loss)
            if own and ("ms" in cfg.losses or "c" in cfg.losses):
                own_idx = [idx[f] for f in own]
                em = masks_all.select(own)
                d_own = depth[own_idx]
                if "ms" in cfg.losses:
                    terms["ms"].append(L.ms_gradient_loss(d_own, d0_t[own], em))
                if "c" in cfg.losses:
                    terms["c"].append(L.contrastive_loss(d_own, em, thr, cfg.contrastive))
            weights = {"lr": cfg.w_lr, "t": cfg.w_t, "ms": cfg.w_ms, "c": cfg.w_c}
            loss = depth.new_zeros(())
            parts = {}
            for k, v in terms.items():
                if v:
                    m = torch.cat(v).mean()
                    parts[k] = m
                    loss = loss + weights[k] * m
            optim.zero_grad(set_to_none=True)
            ok = bool(torch.isfinite(loss)) and loss.requires_grad
            if ok:
                loss.backward()
                ok = all(p.grad is None or bool(torch.isfinite(p.grad).all()) for p in params)
            if ok:
                optim.step()
                sums["loss"] += float(loss.detach()); counts["loss"] += 1
                for k, v in parts.items():
                    sums[k] += float(v.detach()); counts[k] += 1
            else:
                optim.zero_grad(set_to_none=True)
                skipped += 1
            progress.advance(1, epoch=epoch + 1, loss=float(loss.detach()) if ok else float("nan"))
        rec = {"epoch": epoch + 1, "steps": len(plans[epoch]), "skipped": skipped, "seconds": time.perf_counter() - te}
        for k in sums:
            rec[k] = sums[k] / counts[k] if counts[k] else None
        history.append(rec)
        skipped_total += skipped
        _atomic_torch_save(
            {"key": ckpt_key, "epoch": epoch, "model": model.state_dict(), "optim": optim.state_dict(),
             "history": history, "skipped": skipped_total},
            ckpt_path,
        )
    progress.end()
    timings["train_s"] = time.perf_counter() - t_train
    if skipped_total:
        progress.warn(f"{skipped_total} TTT step(s) skipped: non-finite loss or gradient")
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    return TTTResult(history, skipped_total, timings, state, d0, tpairs, edge_share, resumed_from, notes)


# ----------------------------------------------------------------------------- inference
@torch.no_grad()
def infer_depth(
    model: torch.nn.Module,
    seq: StereoSequence,
    size: tuple[int, int] = (384, 112),
    rig: StereoRig | None = None,
    device: str = "cpu",
    min_disparity: float = 0.05,
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Metric depth of every frame at the working resolution.

    Args:
        model: a backbone; ``seq``: the sequence; ``size``: ``(W, H)``.
        rig: the rig at full resolution (default ``seq.rig``); it is scaled to ``size``.

    Yields:
        ``(depth, disparity)`` per frame, each ``(H, W)`` float32: ``depth = f_s * B / d``
        in metres, ``d`` the left disparity in pixels of the resized image.
    """
    model.eval()
    rig = (rig or seq.rig).scaled(*size)
    dev = torch.device(device)
    for i in range(len(seq)):
        f = seq.frame(i)
        l = _to_tensor(to_rgb(resize_image(f.left, size))[None], dev)
        r = _to_tensor(to_rgb(resize_image(f.right, size))[None], dev)
        d = model(l, r)
        depth = disparity_to_depth_t(d, rig.focal, rig.baseline, min_disparity)
        yield depth[0, 0].cpu().numpy().astype(np.float32), d[0, 0].cpu().numpy().astype(np.float32)
