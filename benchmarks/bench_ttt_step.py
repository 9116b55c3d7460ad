"""Where the time of one TTT step goes: the network pass against the losses.

Times, on random data at the working size (default 384x112, batch 2 = one temporal pair),
with one torch thread:

- the compact net's forward + backward pass (the baseline every row is divided by);
- its forward pass without gradient (the right-view target);
- L^LR / L^T (:func:`pair_loss`), L^MS and L^C, forward + backward;
- L^MS and L^C evaluated densely over whole maps (the formula as written, what the
  project did before it gathered the edge pixels), to show what the gathering saves.

Run::

    .venv/bin/python benchmarks/bench_ttt_step.py [--size 384x112] [--batch 2] [--repeats 10]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import torch

from ecsv_recon.depth import SHIPPED_COMPACT, build_backbone, load_backbone
from ecsv_recon.ttt import losses as L
from ecsv_recon.ttt.flow import parse_size


def _dense_ms(d: torch.Tensor, d0: torch.Tensor, masks: L.EdgeMasks) -> torch.Tensor:
    total = d.new_zeros(d.shape[0])
    for h, m in masks.ms.items():
        gx, gy = L.si_gradient(d, h)
        with torch.no_grad():
            g0x, g0y = L.si_gradient(d0, h)
        total = total + (torch.sqrt((gx - g0x) ** 2 + (gy - g0y) ** 2 + 1e-12) * m).sum((1, 2, 3)) / d[0, 0].numel()
    return total


def _dense_contrastive(d: torch.Tensor, masks: L.EdgeMasks, thr: L.EdgeThresholds) -> torch.Tensor:
    total = d.new_zeros(d.shape[0])
    for h in thr.scales:
        rx, ry = L.ratio_gradient(d, h)
        ex, ey = (thr.c[h] - rx).clamp(min=0), (thr.c[h] - ry).clamp(min=0)
        total = total + ((ex**2) * masks.cx[h] + (ey**2) * masks.cy[h]).sum((1, 2, 3)) / d[0, 0].numel()
    return total


def _seconds(fn: Callable[[], None], repeats: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="384x112")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args()
    torch.set_num_threads(1)
    w, h = parse_size(args.size)
    b = args.batch
    g = torch.Generator().manual_seed(0)
    model = load_backbone("compact", None, "cpu") if SHIPPED_COMPACT.is_file() else build_backbone("compact").eval()
    left, right = torch.rand(b, 3, h, w, generator=g), torch.rand(b, 3, h, w, generator=g)
    d0 = 5.0 + 40.0 * torch.rand(b, 1, h, w, generator=g)
    d0[..., h // 2:, :] *= 2.0
    d = (d0 * (1.0 + 0.05 * torch.randn(d0.shape, generator=g))).requires_grad_()
    d_t = d0 * 1.02
    flow = torch.randn(b, h, w, 2, generator=g)
    mask = torch.rand(b, h, w, generator=g) > 0.15
    K = torch.tensor([[0.9 * w, 0.0, w / 2], [0.0, 0.9 * w, h / 2], [0.0, 0.0, 1.0]])[None].expand(b, 3, 3)
    T_ts = torch.eye(4)[None].repeat(b, 1, 1)
    T_ts[:, 0, 3] = -0.5
    thr = L.edge_thresholds(d0)
    masks = L.edge_masks(d0, thr)

    def net() -> None:
        model(left, right).mean().backward()

    def net_no_grad() -> None:
        with torch.no_grad():
            model(right, left)

    rows = [
        ("network forward + backward", net),
        ("network forward, no gradient", net_no_grad),
        ("pair loss (L^LR or L^T)", lambda: L.pair_loss(d, d_t, flow, mask, K, K, T_ts).loss.sum().backward()),
        ("L^MS, edge pixels", lambda: L.ms_gradient_loss(d, d0, masks).sum().backward()),
        ("L^C, edge pixels", lambda: L.contrastive_loss(d, masks, thr).sum().backward()),
        ("L^MS, dense maps", lambda: _dense_ms(d, d0, masks).sum().backward()),
        ("L^C, dense maps", lambda: _dense_contrastive(d, masks, thr).sum().backward()),
    ]
    times = {name: _seconds(fn, args.repeats) for name, fn in rows}
    base = times[rows[0][0]]
    print(f"{w}x{h}, batch {b}, 1 torch thread; forward + backward unless said")
    for name, t in times.items():
        print(f"  {name:32s} {t * 1000:8.1f} ms  {t / base:6.3f}x the network pass")
    edge_gathered = times["L^MS, edge pixels"] + times["L^C, edge pixels"]
    edge_dense = times["L^MS, dense maps"] + times["L^C, dense maps"]
    print(f"  edge losses gathered / dense: {edge_gathered / edge_dense:.3f}x")


if __name__ == "__main__":
    main()
