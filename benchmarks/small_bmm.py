"""The small batched matmuls of the training step, in isolation: layouts, dtypes, and grouping windows.

TTT's and attention's products at the benchmark's size (batch 256 x 4 heads = 1024 matrices, 18 tokens,
head dim 32) in fp32 and bf16, with either operand contiguous (N) or a transposed view (T), as the
backward pass hands them to ``bmm``; then the same products with G windows grouped into one
block-diagonal matrix of 18 G rows (G times the FLOPs, G times fewer matrices). CPU ms per call, best of
5 rounds, one thread, printed.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/small_bmm.py
"""

from __future__ import annotations

import functools
import itertools
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch as th  # noqa: E402

BATCH, TOKENS, HEAD = 1024, 18, 32


def cpu_ms(fn, calls: int = 40) -> float:
    fn()
    best = float("inf")
    for _ in range(5):
        t0 = time.process_time()
        for _ in range(calls):
            fn()
        best = min(best, (time.process_time() - t0) / calls * 1e3)
    return best


def operand(rows: int, cols: int, transposed: bool, dtype: th.dtype, batch: int = BATCH) -> th.Tensor:
    """A (batch, rows, cols) operand, contiguous or as the transposed view of a (batch, cols, rows) one."""
    if transposed:
        return th.randn(batch, cols, rows, dtype=dtype).transpose(1, 2)
    return th.randn(batch, rows, cols, dtype=dtype)


def main() -> None:
    th.set_num_threads(1)
    print(f"torch {th.__version__}, one thread, load {os.getloadavg()[0]:.1f}")
    L, d = TOKENS, HEAD
    for (m, k, n), dtype in itertools.product([(L, L, d), (L, d, L), (d, L, L), (d, L, d)], (th.float32, th.bfloat16)):
        cells = []
        for ta, tb in itertools.product((False, True), repeat=2):
            a, b = operand(m, k, ta, dtype), operand(k, n, tb, dtype)
            cells.append(f"{'T' if ta else 'N'}{'T' if tb else 'N'} {cpu_ms(functools.partial(th.bmm, a, b)):.2f}")
        print(f"({BATCH}, {m}, {k}) x ({BATCH}, {k}, {n}) {str(dtype)[6:]:8s} " + "  ".join(cells), flush=True)
    for dtype in (th.float32, th.bfloat16):
        cells = []
        for group in (1, 2, 4, 8, 16):
            batch, rows = BATCH // group, L * group
            q, kt, s = operand(rows, d, False, dtype, batch), operand(d, rows, False, dtype, batch), operand(
                rows, rows, False, dtype, batch)
            cells.append(f"G={group}: q k^T {cpu_ms(functools.partial(th.bmm, q, kt)):.2f}, s v {cpu_ms(functools.partial(th.bmm, s, q)):.2f}")
        print(f"grouped {str(dtype)[6:]:8s} " + " | ".join(cells), flush=True)


if __name__ == "__main__":
    main()
