"""The kernel micro-benchmarks behind docs/bench/avx2.md: what one call of each small op costs here.

    python scripts/avx2_kernels.py            # 1 thread; prints a markdown table and the machine line

Best of 3 repetitions of N calls each; timings are reported, never asserted.
"""
from __future__ import annotations

import time

import numpy as np
import torch

from trainer.machine import describe, machine_info
from trainer.precision import aten_elementwise_kernels


def best_us(fn, calls: int) -> float:
    for _ in range(min(calls, 50)):
        fn()
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t0) / calls * 1e6)
    return best


def rows() -> list[tuple[str, float]]:
    small, big = torch.randn(8, 256), torch.randn(256, 256)
    w, b = torch.randn(256, 256) * 0.05, torch.zeros(256)
    wt = w.t()
    out = [("GELU (erf), 8 x 256, torch default (oneDNN)", best_us(lambda: torch._C._nn.gelu(small), 4000))]
    with aten_elementwise_kernels():
        out.append(("GELU (erf), 8 x 256, ATen kernel (oneDNN off)", best_us(lambda: torch._C._nn.gelu(small), 4000)))
        out.append(("GELU (tanh), 256 x 256, ATen", best_us(lambda: torch._C._nn.gelu(big, approximate="tanh"), 500)))
        out.append(("GELU (erf), 256 x 256, ATen", best_us(lambda: torch._C._nn.gelu(big), 500)))
        out.append(("MKL addmm + ATen GELU, 256 x 256 x 256",
                    best_us(lambda: torch._C._nn.gelu(torch.addmm(b, big, wt)), 500)))
    if torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise"):
        out.append(("oneDNN fused linear + GELU, 256 x 256 x 256",
                    best_us(lambda: torch.ops.mkldnn._linear_pointwise(big, w, b, "gelu", [], "none"), 500)))
    out.append(("MKL addmm, 8 x 256 x 256", best_us(lambda: torch.addmm(b, small, wt), 4000)))
    x, wn = small.numpy(), w.numpy()
    res = np.empty((8, 256), np.float32)
    out.append(("numpy (OpenBLAS) matmul, 8 x 256 x 256", best_us(lambda: np.matmul(x, wn, out=res), 4000)))
    return out


def main() -> None:
    torch.set_num_threads(1)
    print(f"Machine: {describe(machine_info(1))}\n")
    print("| op | µs per call |\n|---|---|")
    for name, us in rows():
        print(f"| {name} | {us:.1f} |")


if __name__ == "__main__":
    main()
