"""Is bf16 native on this machine? One stacked product of the paper's pendulum shape in fp32 and in bf16, side
by side, and their ratio.

Usage: python benchmarks/bf16_product.py [--seconds S] [--shape 8,16,400,300]

The product is [E, B, H1] x [E, H1, H2] (default E = 8 members, batch 16, a 400-300 member's second layer), on
one torch thread as a worker runs. Where bf16 is emulated (no AVX-512 BF16 or AMX), the bf16 product is many
times slower than fp32; where it is native it is faster. ``wqe.rl.hardware.native_bf16`` says which without
timing anything; this measures it.
"""

from __future__ import annotations

import argparse

import torch

from bench import rate
from wqe.rl.hardware import machine_description, native_bf16


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=1.0, help="seconds per precision")
    ap.add_argument("--shape", default="8,16,400,300", help="E,B,H1,H2")
    args = ap.parse_args()
    torch.set_num_threads(1)
    e, b, h1, h2 = (int(x) for x in args.shape.split(","))
    print(f"machine: {machine_description()}")
    print(f"native_bf16: {native_bf16('cpu')}")
    x, w = torch.randn(e, b, h1), torch.randn(e, h1, h2)
    us = {}
    for name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        xd, wd = x.to(dtype), w.to(dtype)
        us[name] = 1e6 / rate(lambda: torch.bmm(xd, wd), args.seconds, warm=5)
    print(f"[{e},{b},{h1}] x [{e},{h1},{h2}]: fp32 {us['fp32']:.0f} us, bf16 {us['bf16']:.0f} us, "
          f"bf16 / fp32 time {us['bf16'] / us['fp32']:.1f}x")


if __name__ == "__main__":
    main()
