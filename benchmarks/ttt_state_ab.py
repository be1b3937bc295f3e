"""One-process A/B of TTT's shared-state product in the compiled bf16 DRDT3 training step.

``sb3_drdt3.nn.ttt._apply_state`` computes ``x @ W0`` per head as ``einsum("bhcd,hde->bhce")``; the variant
copies ``x`` to a contiguous (H, B*C, d) tensor and calls ``bmm``, so that the backward's weight gradient gets a
BLAS-friendly transposed operand instead of a strided one. Both models are compiled first (the variant is
patched in before its model's first step, so dynamo traces it), then timed in interleaved rounds: CPU ms per
step, median of ``--iters`` steps per round, best and median over rounds, and their ratio (einsum / bmm: above
1 means the variant is faster). Session 13: 0.97x best, 1.00x median (not kept).

Usage::

    OMP_NUM_THREADS=1 python benchmarks/ttt_state_ab.py [--batch-size 256] [--rounds 6] [--iters 8]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch as th  # noqa: E402
from train_speed import DATASET, cpu_ms_per_step, make_model  # noqa: E402

import sb3_drdt3.nn.ttt as ttt  # noqa: E402


def bmm_state(x: th.Tensor, W: th.Tensor) -> th.Tensor:
    """``_apply_state`` with a contiguous (H, B*C, d) copy of ``x`` and ``bmm`` for a shared (H, d, d) ``W``."""
    if W.dim() == 4 or not (th.is_grad_enabled() and W.requires_grad):
        return x @ W
    B, H, C, d = x.shape
    xh = x.transpose(0, 1).reshape(H, B * C, d)
    return th.bmm(xh, W.to(xh.dtype)).view(H, B, C, d).transpose(0, 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--iters", type=int, default=8)
    args = parser.parse_args()
    from sb3_drdt3.data import load_trajectories

    buffer = load_trajectories(DATASET, seed=0)
    variants = {"einsum": ttt._apply_state, "bmm": bmm_state}
    models = {}
    for name, fn in variants.items():
        ttt._apply_state = fn
        model = make_model("DRDT3", args.batch_size, "bf16", True, buffer)
        start = time.time()
        model.train_step(buffer)
        model.train_step(buffer)
        print(f"{name}: compile + 2 steps {time.time() - start:.1f} s", flush=True)
        models[name] = model
    times: dict[str, list[float]] = {name: [] for name in models}
    for r in range(args.rounds):
        for name, model in models.items():
            ttt._apply_state = variants[name]
            times[name].append(cpu_ms_per_step(model, buffer, args.iters))
        print(f"round {r}: " + ", ".join(f"{k} {v[-1]:.1f} ms" for k, v in times.items()), flush=True)
    best = {k: min(v) for k, v in times.items()}
    median = {k: float(np.median(v)) for k, v in times.items()}
    print(f"best: {best}; median: {median}")
    print(f"einsum / bmm: {best['einsum'] / best['bmm']:.3f}x best, {median['einsum'] / median['bmm']:.3f}x median")


if __name__ == "__main__":
    main()
