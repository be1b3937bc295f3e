"""Training fast path: fp32 vs bf16 autocast, eager vs ``compile=True``, for DT, DT3 and DRDT3.

One process, same data (``d4rl-local/hopper/medium-v0``), same size (embed 128, 1 layer, K=6,
dropout 0.1): every (model, batch, precision, compile) configuration is timed in ``--rounds`` rounds
that alternate configurations, so load from other processes hits all of them alike; a cell is the
best round's median CPU time per step (``time.process_time``: this process's own CPU, the least
load-sensitive measure on a shared machine), and the table gives each configuration's speed-up over
the fp32 eager step of the same model and batch. It also reports:

- the compile time of each compiled configuration and after how many steps compiling pays off;
- the FLOP-bound estimate: the step's FLOPs (``torch.utils.flop_counter``) at the matmul rate this
  machine reaches on a large (4608 x 128) @ (128 x 512) product in fp32 and in bf16, measured here;
- a per-op table (``torch.profiler``, self CPU time) of the fp32 and bf16 eager DRDT3 step and the compiled one
  (bf16; fp32 on a CPU without bf16 kernels, where only fp32 is timed).

Writes ``results/train_speed.json`` and ``.md``. Usage::

    OMP_NUM_THREADS=1 python benchmarks/train_speed.py [--batch-sizes 256 2048] [--no-compile]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parent
RESULTS = ROOT / "results"
DATASET = "d4rl-local/hopper/medium-v0"
MODELS = ("DT", "DT3", "DRDT3")


def make_model(name: str, batch_size: int, precision: str, compile: bool, buffer, env=None, device: str = "cpu"):
    """The benchmark's model of ``name`` on ``buffer``; ``env`` defaults to Hopper-v5 (needs MuJoCo)."""
    import gymnasium as gym

    import sb3_drdt3

    model = getattr(sb3_drdt3, name)(
        "MlpSeqPolicy", env if env is not None else gym.make("Hopper-v5"), dataset=buffer, batch_size=batch_size,
        context_len=6, learning_rate=3e-4, warmup_steps=100, seed=0, target_return=3600, device=device,
        precision=precision, compile=compile, policy_kwargs=dict(embed_dim=128, n_layers=1, dropout=0.1),
    )
    model.setup_dataset() if hasattr(model, "setup_dataset") else model._init_from_buffer(buffer)
    return model


def cpu_ms_per_step(model, buffer, iters: int) -> float:
    times = []
    for _ in range(iters):
        c0 = time.process_time()
        model.train_step(buffer)
        times.append(time.process_time() - c0)
    return 1000 * float(np.median(times))


def matmul_rate(dtype) -> float:
    """FLOP/s of a (4608 x 128) @ (128 x 512) matmul in ``dtype`` (best of 5 x 20)."""
    import torch as th

    a, b = th.randn(4608, 128, dtype=dtype), th.randn(128, 512, dtype=dtype)
    for _ in range(5):
        a @ b
    best = float("inf")
    for _ in range(5):
        c0 = time.process_time()
        for _ in range(20):
            a @ b
        best = min(best, (time.process_time() - c0) / 20)
    return 2 * 4608 * 128 * 512 / best


def step_flops(model, buffer) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        model.train_step(buffer)
    return int(counter.get_total_flops())


def op_table(model, buffer, steps: int = 5, rows: int = 15) -> list[dict]:
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            model.train_step(buffer)
    events = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
    total = sum(e.self_cpu_time_total for e in events)
    return [{"op": e.key, "calls_per_step": e.count / steps, "self_ms_per_step": e.self_cpu_time_total / 1000 / steps,
             "share": e.self_cpu_time_total / total} for e in events[:rows]]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[256, 2048])
    parser.add_argument("--models", nargs="+", default=list(MODELS), choices=MODELS)
    parser.add_argument("--iters", type=int, default=10)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--no-compile", action="store_true")
    parser.add_argument("--compile-models", nargs="+", default=list(MODELS), choices=MODELS,
                        help="models whose compiled configurations are timed (compiling takes minutes each)")
    parser.add_argument("--out", type=Path, default=RESULTS / "train_speed.json")
    parser.add_argument("--markdown-only", action="store_true")
    args = parser.parse_args()
    if args.markdown_only:
        args.out.with_suffix(".md").write_text(to_markdown(json.loads(args.out.read_text())))
        return

    import torch as th

    from sb3_drdt3.data import load_trajectories
    from sb3_drdt3.drdt3 import bf16_support

    th.set_num_threads(1)
    buffer = load_trajectories(DATASET, seed=0)
    # (a CPU without bf16 kernels trains precision="bf16" in fp32: timing it again would only relabel fp32)
    bf16, why_not = bf16_support(th.device("cpu"))
    precisions = ("fp32", "bf16") if bf16 else ("fp32",)
    eager = [(p, False) for p in precisions]
    compiled = [] if args.no_compile else [(p, True) for p in precisions]
    result = {"dataset": DATASET, "torch": th.__version__, "python": platform.python_version(),
              "bf16_supported": bf16, **({} if bf16 else {"bf16_missing": why_not}),
              "loadavg_start": os.getloadavg(), "iters": args.iters, "rounds": args.rounds,
              "matmul_gflops": {"fp32": matmul_rate(th.float32) / 1e9, "bf16": matmul_rate(th.bfloat16) / 1e9},
              "cells": {}}
    models, compile_s = {}, {}
    for name in args.models:
        for bs in args.batch_sizes:
            for precision, comp in eager + (compiled if name in args.compile_models else []):
                key = f"{name}@{bs}/{precision}/{'compiled' if comp else 'eager'}"
                model = make_model(name, bs, precision, comp, buffer)
                t0 = time.perf_counter()
                for _ in range(2):  # compiles the step (and warms eager caches)
                    model.train_step(buffer)
                compile_s[key] = time.perf_counter() - t0
                models[key] = model
                print(f"built {key} ({compile_s[key]:.1f} s for the first 2 steps)", flush=True)
    rounds: dict[str, list[float]] = {k: [] for k in models}
    for rnd in range(args.rounds):
        for key, model in models.items():
            rounds[key].append(cpu_ms_per_step(model, buffer, args.iters))
        print(f"round {rnd}: " + ", ".join(f"{k} {v[-1]:.0f}" for k, v in rounds.items()), flush=True)
    for key, times in rounds.items():
        name_bs, precision, mode = key.split("/")
        base = min(rounds[f"{name_bs}/fp32/eager"])
        best = min(times)
        cell = {"cpu_ms_per_step": best, "all_rounds_ms": times, "speedup_vs_fp32_eager": base / best,
                "first_two_steps_s": compile_s[key]}
        if mode == "compiled":
            eager = min(rounds[f"{name_bs}/{precision}/eager"])
            gain = (eager - best) / 1000
            cell["pays_off_after_steps"] = (compile_s[key] / gain) if gain > 0 else None
        result["cells"][key] = cell
    for name in args.models:
        for bs in args.batch_sizes:
            flops = step_flops(models[f"{name}@{bs}/fp32/eager"], buffer)
            result["cells"][f"{name}@{bs}/fp32/eager"]["flops_per_step"] = flops
            for precision in precisions:
                result["cells"][f"{name}@{bs}/{precision}/eager"]["flop_bound_ms"] = (
                    1000 * flops / (result["matmul_gflops"][precision] * 1e9))
    bs0 = args.batch_sizes[0]
    if "DRDT3" in args.models:
        profiled = (("fp32", "eager"), ("bf16", "eager"), ("bf16" if bf16 else "fp32", "compiled"))
    result["op_tables"] = {f"{p} {m}": op_table(models[f"DRDT3@{bs0}/{p}/{m}"], buffer)
                               for p, m in profiled if f"DRDT3@{bs0}/{p}/{m}" in models}
    result["loadavg_end"] = os.getloadavg()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    args.out.with_suffix(".md").write_text(to_markdown(result))
    print(to_markdown(result))


def to_markdown(r: dict) -> str:
    mm = r["matmul_gflops"]
    lines = [
        "# Training fast path: precision x compile", "",
        f"torch {r['torch']} CPU, one thread, dataset {r['dataset']}, embed 128, 1 layer, K=6, dropout 0.1. Cell: best "
        f"of {r['rounds']} rounds of the median CPU time per step over {r['iters']} steps (sample + forward + backward "
        f"+ clip + AdamW); all configurations alternate within each round. Load average at start "
        f"{r['loadavg_start'][0]:.1f}, at end {r['loadavg_end'][0]:.1f}. Matmul rate measured here: fp32 "
        f"{mm['fp32']:.0f} GFLOP/s, bf16 {mm['bf16']:.0f} GFLOP/s ({mm['bf16'] / mm['fp32']:.1f}x)."
        + ("" if r.get("bf16_supported", True) else f" No bf16 kernels here ({r['bf16_missing']}): fp32 only "
           "(precision='bf16' would train in fp32)."), "",
        "| model | batch | precision | mode | CPU ms / step | vs fp32 eager | FLOP-bound ms | first 2 steps (s) | compile pays off after |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for key, c in r["cells"].items():
        name_bs, precision, mode = key.split("/")
        name, bs = name_bs.split("@")
        flops = r["cells"].get(f"{name_bs}/fp32/eager", {}).get("flops_per_step")
        bound = f"{1000 * flops / (mm[precision] * 1e9):.1f}" if flops else "-"
        pays = c.get("pays_off_after_steps", "-")
        pays = "never (not faster)" if pays is None else (f"{pays:.0f} steps" if pays != "-" else "-")
        lines.append(f"| {name} | {bs} | {precision} | {mode} | {c['cpu_ms_per_step']:.1f} | "
                     f"{c['speedup_vs_fp32_eager']:.2f}x | {bound} | {c['first_two_steps_s']:.1f} | {pays} |")
    for label, rows in r.get("op_tables", {}).items():
        precision, mode = label.split() if " " in label else (label, "eager")  # (older files: "fp32", "bf16")
        lines += ["", f"Per-op self CPU time of the {mode} DRDT3 step, {precision} (torch.profiler, per step; "
                  "`CompiledFxGraph` rows are inductor's fused kernels):" if mode == "compiled" else
                  f"Per-op self CPU time of the {mode} DRDT3 step, {precision} (torch.profiler, per step):", "",
                  "| op | calls / step | ms / step | share |", "|---|---|---|---|"]
        lines += [f"| `{o['op']}` | {o['calls_per_step']:.0f} | {o['self_ms_per_step']:.2f} | {100 * o['share']:.1f}% |"
                  for o in rows]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
