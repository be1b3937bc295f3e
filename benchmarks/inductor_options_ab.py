"""Inductor options for ``compile=True`` on CPU: a one-process A/B of the compiled training step.

Every variant compiles the same model's ``compute_losses`` (as ``compile=True`` does, with its own dynamo
cache) with other inductor options; all are timed in rounds that alternate variants, so load from other
processes hits them alike. A cell is CPU ms per step (``time.process_time``, median of ``--iters``
steps per round); the summary gives each variant's best round and the first variant's best over it.

- ``default``: the library's options on CPU (``fallback_random``: torch's own random kernels);
- ``autotune``: plus ``max_autotune`` with inductor's C++ GEMM templates (``CPP,ATEN``: every matmul
  is benchmarked against ATen's at compile time);
- ``aggressive_fusion``: plus ``aggressive_fusion``;
- ``simd256``: plus ``cpp.simdlen=256`` (AVX2-width vectors instead of this CPU's AVX-512);
- ``coordinate_descent``: plus ``coordinate_descent_tuning``;
- ``eager`` / ``fp32eager``: the uncompiled bf16 / fp32 step, for reference.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/inductor_options_ab.py [--model DRDT3] [--batch-size 256]
        [--variants default autotune aggressive_fusion simd256] [--rounds 5] [--iters 8]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from train_speed import DATASET, cpu_ms_per_step, make_model  # noqa: E402

LIBRARY = {"fallback_random": True}
OPTIONS = {
    "default": LIBRARY,
    "autotune": {**LIBRARY, "max_autotune": True, "max_autotune_gemm_backends": "CPP,ATEN"},
    "aggressive_fusion": {**LIBRARY, "aggressive_fusion": True},
    "simd256": {**LIBRARY, "cpp.simdlen": 256},
    "coordinate_descent": {**LIBRARY, "coordinate_descent_tuning": True},
}
UNCOMPILED = ("eager", "fp32eager")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="DRDT3", choices=["DT", "DT3", "DRDT3"])
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--variants", nargs="+", default=["default", "autotune", "aggressive_fusion", "simd256"],
                        choices=[*OPTIONS, *UNCOMPILED])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--iters", type=int, default=8)
    args = parser.parse_args()

    import torch as th

    from sb3_drdt3.compiling import compile_method
    from sb3_drdt3.data import load_trajectories

    th.set_num_threads(1)
    buffer = load_trajectories(DATASET, seed=0)
    models = {}
    for variant in args.variants:
        compiled = variant not in UNCOMPILED
        model = make_model(args.model, args.batch_size, "fp32" if variant == "fp32eager" else "bf16", compiled, buffer)
        if compiled:
            model._compiled_losses = compile_method(model.compute_losses, options=OPTIONS[variant])
        t0 = time.perf_counter()
        for _ in range(2):
            model.train_step(buffer)
        print(f"built {variant}: first 2 steps {time.perf_counter() - t0:.1f} s", flush=True)
        models[variant] = model
    cells: dict[str, list[float]] = {v: [] for v in models}
    for rnd in range(args.rounds):
        for variant, model in models.items():
            cells[variant].append(cpu_ms_per_step(model, buffer, args.iters))
        print(f"round {rnd}: " + ", ".join(f"{v} {c[-1]:.1f} ms" for v, c in cells.items())
              + f" (load {os.getloadavg()[0]:.1f})", flush=True)
    first = min(cells[args.variants[0]])
    for variant, c in cells.items():
        print(f"{variant}: best {min(c):.1f} ms, median {np.median(c):.1f} ms; {args.variants[0]} / this "
              f"{first / min(c):.2f}x")


if __name__ == "__main__":
    main()
