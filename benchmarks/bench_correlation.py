"""The compact net's correlation volume: the batched matrix product (``correlation_volume``, since
session 8) against the per-candidate loop it replaced, in one process, one torch thread.

Times forward + backward of the volume alone (feature maps of a 384x112 and a 640x192 pair,
batch 2), then the whole net's forward + backward and forward without gradient under bf16
autocast with either volume patched in, and prints the ratios. Also checks that both give the
same volume (float64).

    .venv/bin/python benchmarks/bench_correlation.py [--repeats 8]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F

import ecsv_recon.depth.compact as compact
from ecsv_recon.depth import load_backbone


def loop_correlation(fl: torch.Tensor, fr: torch.Tensor, disparities: int) -> torch.Tensor:
    """The volume as it was computed before: one product and channel sum per candidate."""
    fl, fr = F.normalize(fl, dim=1), F.normalize(fr, dim=1)
    w = fl.shape[-1]
    vols = []
    for d in range(disparities):
        if d == 0:
            vols.append((fl * fr).sum(1))
        elif d < w:
            vols.append(F.pad((fl[..., d:] * fr[..., : w - d]).sum(1), (d, 0)))
        else:
            vols.append(fl.new_zeros(fl.shape[0], *fl.shape[2:]))
    return torch.stack(vols, 1)


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2] * 1000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=8)
    args = ap.parse_args()
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    current = compact.correlation_volume
    fl, fr = (torch.randn(2, 32, 28, 96, generator=g, dtype=torch.float64) for _ in range(2))
    diff = float((current(fl, fr, 48) - loop_correlation(fl, fr, 48)).abs().max())
    print(f"1 torch thread, median of {args.repeats}; volumes differ by {diff:.1e} at most (float64)")
    for w, h in ((384, 112), (640, 192)):
        a, b = (torch.randn(2, 32, h // 4, w // 4, generator=g).requires_grad_() for _ in range(2))
        t = {name: median_ms(lambda f=f: f(a, b, 48).square().sum().backward(), args.repeats)
             for name, f in (("loop", loop_correlation), ("matrix product", current))}
        print(f"  volume of a {w}x{h} pair, batch 2, forward + backward: loop {t['loop']:.1f} ms, "
              f"matrix product {t['matrix product']:.1f} ms ({t['matrix product'] / t['loop']:.2f}x)")
    net = load_backbone("compact").train().to(memory_format=torch.channels_last)
    left, right = (torch.rand(1, 3, 112, 384, generator=g).contiguous(memory_format=torch.channels_last)
                   for _ in range(2))

    def train_pass() -> None:
        net.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            d = net(left, right)
        d.float().mean().backward()

    def forward() -> None:
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            net(left, right)

    rows = {}
    try:
        for name, f in (("loop", loop_correlation), ("matrix product", current)):
            compact.correlation_volume = f
            rows[name] = (median_ms(train_pass, args.repeats), median_ms(forward, args.repeats))
    finally:
        compact.correlation_volume = current
    (lt, lf), (mt, mf) = rows["loop"], rows["matrix product"]
    print(f"  whole net, 384x112, batch 1, bf16, channels-last: forward + backward {lt:.1f} -> {mt:.1f} ms "
          f"({mt / lt:.2f}x); forward without gradient {lf:.1f} -> {mf:.1f} ms ({mf / lf:.2f}x)")


if __name__ == "__main__":
    main()
