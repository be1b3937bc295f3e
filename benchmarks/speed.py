"""Training and inference speed of DT, DT3 and DRDT3 against d3rlpy's DecisionTransformer.

One run, same inputs (the local ``d4rl-local/hopper/medium-v0`` dataset; d3rlpy reads the same data
exported as npz), same size (embed 128, 1 layer, 1 head, K=6, timestep table of 1000 rows):

- training: gradient steps per second at each ``--batch-sizes`` (a step = sample a batch of
  K-step windows + forward + backward + clip + AdamW step, for both libraries: d3rlpy's ``fit``
  loop does ``sample_trajectory_batch`` + ``update``). Timed in ``--rounds`` rounds alternating
  d3rlpy and ours so that load from other users hits both; per config the best round's median is
  reported (every round is in the JSON);
- predict latency per env step at ``n_envs`` 1 and 16: ``model.predict`` with explicit rewards,
  deterministic, warm, rolling a real context (episode_start only on the first call); d3rlpy's
  stateful wrapper (one env, it has no batched inference) for reference;
- the same DRDT3 predict after ``model.policy.compile()`` (torch.compile, inductor; opt-in for users),
  with its one-off compile time per n_envs (``--no-compile`` skips it);
- parameter counts next to the paper's table;
- cProfile of one DRDT3 train step loop and predict loop (top functions by own time).

Writes ``benchmarks/results/speed.json`` and ``speed.md``.

Usage: ``OMP_NUM_THREADS=1 python benchmarks/speed.py [--threads 1] [--batch-sizes 256 2048]``
(``--markdown-only`` rebuilds ``speed.md`` from ``speed.json``).
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import platform
import pstats
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

# The predict loop, its timing and the rollouts are onnx_latency's, so both sides time the same loop.
from onnx_latency import predict_loop, rollout_inputs, time_loop  # noqa: E402

RESULTS = ROOT / "results"
PEER_PYTHON = ROOT / "peers" / ".venv-d3rlpy" / "bin" / "python"
DATASET = "d4rl-local/hopper/medium-v0"
PACKAGE_FILES = ("drdt3.py", "policies.py", "ttt.py", "attention.py", "blocks.py", "dt3.py", "diffusion.py",
                 "buffer.py", "mamba.py")
PAPER_PARAMS = {"DT": "226.8K", "DT3": "234.6K", "DRDT3": "235K"}
TARGETS = {
    "train": "DRDT3 samples/s >= 2x d3rlpy DT samples/s (same size, same batch)",
    "train_ratio": 2.0,
    "predict_1env_ms": 2.0,
    "predict_16env_over_1env": 4.0,
}


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "load average: {:.2f}, {:.2f}, {:.2f}".format(*os.getloadavg())


def make_models(batch_size: int, threads: int, precision: str = "bf16", n_heads: int | None = None,
                compile: bool = False) -> dict:
    """DT, DT3 and DRDT3 at the benchmark's size; names get a " compiled" suffix with ``compile=True``."""
    import gymnasium as gym
    import torch as th

    from sb3_drdt3 import DRDT3, DT, DT3

    th.set_num_threads(threads)
    models = {}
    for cls in (DT, DT3, DRDT3):
        models[cls.__name__ + (" compiled" if compile else "")] = cls(
            "MlpSeqPolicy", gym.make("Hopper-v5"), dataset=DATASET, batch_size=batch_size, context_len=6,
            learning_rate=3e-4, warmup_steps=100, seed=0, target_return=3600, return_scale=1000.0,
            device="cpu", precision=precision, compile=compile,
            policy_kwargs=dict(embed_dim=128, n_layers=1, dropout=0.1, **({"n_heads": n_heads} if n_heads else {})),
        )
    return models


def time_train(model, buffer, iters: int, warmup: int) -> dict:
    for _ in range(warmup):
        model.train_step(buffer)
    times, cpu = [], []
    for _ in range(iters):
        t0, c0 = time.perf_counter(), time.process_time()
        model.train_step(buffer)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    times = np.asarray(times)
    return {"median_step_s": float(np.median(times)), "mean_step_s": float(times.mean()),
            "median_cpu_s": float(np.median(cpu)), "iters": iters}


def time_sample(model, buffer, iters: int) -> float:
    t0 = time.perf_counter()
    for _ in range(iters):
        buffer.sample(model.batch_size, model.context_len, rng=model._rng)
    return (time.perf_counter() - t0) / iters


def time_predict(model, buffer, n_envs: int, n_steps: int, repeats: int) -> dict:
    """Best of ``repeats`` passes of ``predict_loop`` on ``n_envs`` real rollouts (onnx_latency's ``time_loop``)."""
    return time_loop(model, *rollout_inputs(buffer, n_envs, n_steps), repeats)


def profile(fn, top: int = 14) -> list[dict]:
    prof = cProfile.Profile()
    prof.enable()
    fn()
    prof.disable()
    stats = pstats.Stats(prof)
    total = sum(v[2] for v in stats.stats.values())
    rows = []
    for (file, line, name), (_, ncalls, tottime, cumtime, _) in stats.stats.items():
        rows.append({"function": f"{Path(file).name}:{line}({name})", "calls": ncalls,
                     "tottime_s": tottime, "cumtime_s": cumtime, "share_of_total": tottime / total})
    own = sorted(rows, key=lambda r: -r["tottime_s"])[:top]
    # Cumulative view of the package's own functions (where the time goes, inclusive).
    ours = sorted((r for r in rows if any(m in r["function"] for m in PACKAGE_FILES)), key=lambda r: -r["cumtime_s"])
    for r in ours:
        r["cum_share"] = r["cumtime_s"] / total
    return {"total_s": total, "own_time": own, "cumulative_package": ours[:top]}


def run_d3rlpy(npz: Path, batch_sizes: list[int], iters: int, threads: int, n_heads: int = 1) -> dict:
    if not PEER_PYTHON.exists():
        return {"error": f"{PEER_PYTHON} missing (see benchmarks/README.md)"}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "speed.json"
        cmd = [str(PEER_PYTHON), str(ROOT / "peers" / "d3rlpy_dt.py"), "--mode", "speed", "--npz", str(npz),
               "--out", str(out), "--batch-sizes", *map(str, batch_sizes), "--iters", str(iters),
               "--threads", str(threads), "--context-len", "6", "--embed-dim", "128", "--n-layers", "1",
               "--n-heads", str(n_heads)]
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp)
        if proc.returncode != 0:
            return {"error": proc.stderr[-3000:]}
        return json.loads(out.read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[256, 2048])
    parser.add_argument("--iters", type=int, default=20, help="timed train steps per config and round")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--predict-steps", type=int, default=200)
    parser.add_argument("--predict-repeats", type=int, default=3)
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile'd DRDT3 predict")
    parser.add_argument("--precision", choices=["fp32", "bf16"], default="bf16",
                        help="our training path (bf16: the benchmarks' fast path; see train_speed.py for both)")
    parser.add_argument("--train-compile", action=argparse.BooleanOptionalAction, default=True,
                        help="also time the training step of compile=True models (the fast path)")
    parser.add_argument("--n-heads", type=int, default=None, help="attention heads (default: the library's)")
    parser.add_argument("--no-onnx", action="store_true", help="skip onnxruntime's predict latency")
    parser.add_argument("--out", type=Path, default=RESULTS / "speed.json")
    parser.add_argument("--markdown-only", action="store_true", help="rewrite the .md from an existing --out")
    args = parser.parse_args()
    if args.markdown_only:
        args.out.with_suffix(".md").write_text(to_markdown(json.loads(args.out.read_text())))
        return

    import torch as th

    sys.path.insert(0, str(ROOT / "peers"))
    from export import export

    th.set_num_threads(args.threads)
    npz = export(DATASET)
    result: dict = {
        "dataset": DATASET, "threads": args.threads, "torch": th.__version__, "python": platform.python_version(),
        "cpu_count": os.cpu_count(), "uptime_start": uptime(), "config": "",
        "train": {}, "train_rounds": [], "d3rlpy_rounds": [], "targets": TARGETS,
    }
    print(result["uptime_start"], flush=True)

    models = {bs: make_models(bs, args.threads, args.precision, args.n_heads) for bs in args.batch_sizes}
    # The training fast path (compile=True) is timed next to eager; predict rows use the eager models.
    trained = {bs: {**m, **(make_models(bs, args.threads, args.precision, args.n_heads, compile=True)
                            if args.train_compile else {})} for bs, m in models.items()}
    buffer = models[args.batch_sizes[0]]["DRDT3"].setup_dataset()
    for bs_models in trained.values():
        for model in bs_models.values():
            model.setup_dataset(buffer)  # one loaded dataset, same windows distribution for all
    compile_s = {}
    for bs, bs_models in trained.items():
        for name, model in bs_models.items():
            if name.endswith("compiled"):
                t0 = time.perf_counter()
                model.train_step(buffer)  # compiles (once per batch shape)
                compile_s[f"{name}@{bs}"] = time.perf_counter() - t0
                print(f"  compiled {name}@{bs} in {compile_s[f'{name}@{bs}']:.0f} s", flush=True)
    result["train_compile_s"] = compile_s
    n_heads = models[args.batch_sizes[0]]["DRDT3"].policy.n_heads
    result["config"] = f"embed 128, 1 layer, {n_heads} head(s), K=6, dropout 0.1, training precision {args.precision}"

    for rnd in range(args.rounds):
        peer = run_d3rlpy(npz, args.batch_sizes, args.iters, args.threads, n_heads)  # the same size as ours
        result["d3rlpy_rounds"].append({"uptime": uptime(), **peer})
        print("d3rlpy round", rnd, json.dumps(peer.get("batch", peer))[:300], flush=True)
        ours = {}
        for bs in args.batch_sizes:
            for name, model in trained[bs].items():
                ours[f"{name}@{bs}"] = time_train(model, buffer, args.iters, warmup=3)
                ours[f"{name}@{bs}"]["sample_s"] = time_sample(model, buffer, 20)
                print(f"  {name}@{bs}: {ours[f'{name}@{bs}']['median_step_s'] * 1000:.1f} ms/step", flush=True)
        result["train_rounds"].append({"uptime": uptime(), **ours})

    # Best round per config (least disturbed by other users' load).
    table = {}
    for bs in args.batch_sizes:
        rows = {}
        for name in trained[bs]:
            best = min(r[f"{name}@{bs}"]["median_step_s"] for r in result["train_rounds"])
            sample = min(r[f"{name}@{bs}"]["sample_s"] for r in result["train_rounds"])
            cpu = min(r[f"{name}@{bs}"]["median_cpu_s"] for r in result["train_rounds"])
            rows[name] = {"step_s": best, "steps_per_s": 1 / best, "samples_per_s": bs / best, "sample_s": sample,
                          "cpu_step_s": cpu}
        peer_rounds = [r["batch"][str(bs)] for r in result["d3rlpy_rounds"] if "batch" in r]
        if peer_rounds:
            best = min(p["median_step_s"] for p in peer_rounds)
            sample = min(p.get("sample_s", float("nan")) for p in peer_rounds)
            cpu = min(p.get("median_cpu_s", float("nan")) for p in peer_rounds)
            rows["d3rlpy DT"] = {"step_s": best, "steps_per_s": 1 / best, "samples_per_s": bs / best, "sample_s": sample,
                                 "cpu_step_s": cpu}
            for row in rows.values():
                row["speed_vs_d3rlpy_dt"] = rows["d3rlpy DT"]["step_s"] / row["step_s"]
                row["cpu_speed_vs_d3rlpy_dt"] = rows["d3rlpy DT"]["cpu_step_s"] / row["cpu_step_s"]
        table[str(bs)] = rows
    result["train"] = table

    # Predict latency.
    predict = {}
    for name, model in models[args.batch_sizes[0]].items():
        predict[name] = {f"n_envs={n}": time_predict(model, buffer, n, args.predict_steps, args.predict_repeats)
                         for n in (1, 16)}
        one, many = predict[name]["n_envs=1"]["ms_per_call"], predict[name]["n_envs=16"]["ms_per_call"]
        predict[name]["16_over_1"] = many / one
        print(f"  predict {name}: 1 env {one:.2f} ms, 16 envs {many:.2f} ms/call", flush=True)
    peer_predict = [r["predict_ms_per_step_1env"] for r in result["d3rlpy_rounds"] if "predict_ms_per_step_1env" in r]
    if peer_predict:
        peer_cpu = [r.get("predict_cpu_ms_per_step_1env", float("nan")) for r in result["d3rlpy_rounds"] if "batch" in r]
        predict["d3rlpy DT"] = {"n_envs=1": {"ms_per_call": min(peer_predict), "ms_per_env_step": min(peer_predict),
                                             "cpu_ms_per_call": min(peer_cpu)}}
    result["predict"] = predict
    if not args.no_onnx:
        from onnx_latency import time_onnx_predict

        for name, model in models[args.batch_sizes[0]].items():
            rollouts = {n: rollout_inputs(buffer, n, args.predict_steps) for n in (1, 16)}
            onnx = time_onnx_predict(model, rollouts, repeats=args.predict_repeats, threads=args.threads)
            predict[f"{name}, ONNX (onnxruntime)"] = onnx
            print(f"  predict {name} onnxruntime: 1 env {onnx['n_envs=1']['ms_per_call']:.2f} ms", flush=True)

    # Parameters.
    params = {}
    for name, model in models[args.batch_sizes[0]].items():
        total = sum(p.numel() for p in model.policy.parameters())
        timestep = model.policy.dt3.embed_timestep.weight.numel()
        refiner = sum(p.numel() for p in model.policy.refiner.parameters()) if model.policy.refiner is not None else 0
        params[name] = {"total": total, "timestep_embedding": timestep, "refiner": refiner, "paper": PAPER_PARAMS[name]}
    peer_params = [r["n_params"] for r in result["d3rlpy_rounds"] if "n_params" in r]
    if peer_params:
        params["d3rlpy DT"] = {"total": peer_params[0], "paper": "-"}
    result["params"] = params

    # Profiles of DRDT3 (batch 256 and the largest batch) and its one-env predict.
    drdt3 = models[args.batch_sizes[0]]["DRDT3"]
    result["profile"] = {
        f"train_step@{args.batch_sizes[0]}": profile(lambda: [drdt3.train_step(buffer) for _ in range(20)]),
        f"train_step@{args.batch_sizes[-1]}": profile(
            lambda: [models[args.batch_sizes[-1]]["DRDT3"].train_step(buffer) for _ in range(5)]),
        "predict n_envs=1": profile(lambda: predict_loop(drdt3, *rollout_inputs(buffer, 1, 200))),
        "predict n_envs=16": profile(lambda: predict_loop(drdt3, *rollout_inputs(buffer, 16, 200))),
    }
    if not args.no_compile:
        # Last, so that the profiles above are of the default (eager) model.
        drdt3.policy.compile()
        compiled = {}
        for n in (1, 16):
            t0 = time.perf_counter()
            predict_loop(drdt3, *rollout_inputs(buffer, n, 3))  # compiles for this n_envs
            compile_s = time.perf_counter() - t0
            compiled[f"n_envs={n}"] = {**time_predict(drdt3, buffer, n, args.predict_steps, args.predict_repeats),
                                       "compile_s": compile_s}
        compiled["16_over_1"] = compiled["n_envs=16"]["ms_per_call"] / compiled["n_envs=1"]["ms_per_call"]
        predict["DRDT3, policy.compile()"] = compiled
        print(f"  predict DRDT3 compiled: 1 env {compiled['n_envs=1']['ms_per_call']:.2f} ms "
              f"(compile {compiled['n_envs=1']['compile_s']:.0f} s)", flush=True)
    result["uptime_end"] = uptime()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    args.out.with_suffix(".md").write_text(to_markdown(result))
    print(to_markdown(result))


def to_markdown(r: dict) -> str:
    lines = [
        "# Speed: sb3_drdt3 presets vs d3rlpy's DecisionTransformer",
        "",
        f"Dataset {r['dataset']}; {r['config']}; torch {r['torch']} CPU, {r['threads']} thread(s), "
        f"{r['cpu_count']} cores shared with other users. Load at start: `{r['uptime_start']}`; at end: "
        f"`{r['uptime_end']}`. Step = sample a batch of windows + forward + backward + clip + optimizer step "
        f"(both libraries). Best of {len(r['train_rounds'])} rounds (alternating d3rlpy and ours) of the median "
        "step time.",
        "",
        "## Training",
        "",
        "| batch | model | ms / step (wall) | steps / s | samples / s | of which sampling (ms) | speed vs d3rlpy DT (wall) "
        "| CPU ms / step | speed vs d3rlpy DT (CPU time) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for bs, rows in r["train"].items():
        for name, row in rows.items():
            ratio = row.get("speed_vs_d3rlpy_dt")
            lines.append(f"| {bs} | {name} | {row['step_s'] * 1000:.1f} | {row['steps_per_s']:.2f} | "
                         f"{row['samples_per_s']:.0f} | {row['sample_s'] * 1000:.1f} | "
                         f"{'-' if ratio is None else f'{ratio:.2f}x'} | {row['cpu_step_s'] * 1000:.1f} | "
                         f"{row.get('cpu_speed_vs_d3rlpy_dt', float('nan')):.2f}x |")
    lines += ["", "## Predict (deterministic, warm, explicit rewards, rolling context)", "",
              "| model | 1 env: ms / step | 1 env: CPU ms / step | 16 envs: ms / call | 16 envs: ms / env step "
              "| 16-env call / 1-env call |",
              "|---|---|---|---|---|---|"]
    for name, p in r["predict"].items():
        one, one_cpu = p["n_envs=1"]["ms_per_call"], p["n_envs=1"].get("cpu_ms_per_call", float("nan"))
        many = p.get("n_envs=16")
        if many is None:
            lines.append(f"| {name} | {one:.2f} | {one_cpu:.2f} | - | - | - |")
        else:
            lines.append(f"| {name} | {one:.2f} | {one_cpu:.2f} | {many['ms_per_call']:.2f} | {many['ms_per_env_step']:.3f} | "
                         f"{p['16_over_1']:.2f}x |")
    lines += ["", "## Parameters", "", "| model | ours | of which timestep table | of which refiner | paper |",
              "|---|---|---|---|---|"]
    for name, p in r["params"].items():
        lines.append(f"| {name} | {p['total'] / 1e3:.1f}K | {p.get('timestep_embedding', 0) / 1e3:.1f}K | "
                     f"{p.get('refiner', 0) / 1e3:.1f}K | {p['paper']} |")
    # Targets.
    lines += ["", "## Targets", ""]
    need = r.get("targets", {}).get("train_ratio", 1.0)  # (files before session 4: 1x)
    for bs, rows in r["train"].items():
        for ours in (n for n in ("DRDT3", "DRDT3 compiled") if n in rows and "d3rlpy DT" in rows):
            ratio = rows[ours]["speed_vs_d3rlpy_dt"]
            line = (f"- train @ batch {bs}: {ours} {rows[ours]['samples_per_s']:.0f} samples/s vs d3rlpy DT "
                    f"{rows['d3rlpy DT']['samples_per_s']:.0f} (target {need:g}x; wall clock {ratio:.2f}x: "
                    f"{'MET' if ratio >= need else 'NOT met'}")
            cpu = rows[ours].get("cpu_speed_vs_d3rlpy_dt")
            if cpu is not None:
                line += f"; CPU time {cpu:.2f}x: {'MET' if cpu >= need else 'NOT met'}"
            lines.append(line + ")")
    for key, seconds in r.get("train_compile_s", {}).items():
        lines.append(f"- compile time of {key}: {seconds:.0f} s (first step)")
    p = r["predict"]["DRDT3"]
    one, ratio = p["n_envs=1"]["ms_per_call"], p["16_over_1"]
    one_cpu = p["n_envs=1"].get("cpu_ms_per_call")
    lines.append(f"- DRDT3 predict, 1 env: {one:.2f} ms wall (target < 2 ms): {'MET' if one < 2 else 'NOT met'}"
                 + ("" if one_cpu is None else f"; {one_cpu:.2f} ms CPU time: {'MET' if one_cpu < 2 else 'NOT met'}"))
    lines.append(f"- DRDT3 predict, 16 envs: {ratio:.2f}x the 1-env call (target < 4x): {'MET' if ratio < 4 else 'NOT met'}")
    c = r["predict"].get("DRDT3, policy.compile()")
    if c is not None:
        one, one_cpu, ratio = c["n_envs=1"]["ms_per_call"], c["n_envs=1"]["cpu_ms_per_call"], c["16_over_1"]
        lines.append(
            f"- DRDT3 predict after `model.policy.compile()` (one-off compile {c['n_envs=1']['compile_s']:.0f} s for 1 env, "
            f"{c['n_envs=16']['compile_s']:.0f} s more for 16 envs), 1 env: {one:.2f} ms wall: {'MET' if one < 2 else 'NOT met'}; "
            f"{one_cpu:.2f} ms CPU time: {'MET' if one_cpu < 2 else 'NOT met'}; 16 envs {ratio:.2f}x the 1-env call: "
            f"{'MET' if ratio < 4 else 'NOT met'}")
    lines += ["", "## Profile (cProfile, DRDT3)", ""]
    for name, prof in r["profile"].items():
        lines += [f"**{name}** (profiled total {prof['total_s']:.2f} s)", "",
                  "| top by own time | calls | own s | share |", "|---|---|---|---|"]
        for row in prof["own_time"][:8]:
            lines.append(f"| `{row['function']}` | {row['calls']} | {row['tottime_s']:.3f} | {100 * row['share_of_total']:.0f}% |")
        lines += ["", "| sb3_drdt3 functions by inclusive time | calls | cum s | share |", "|---|---|---|---|"]
        for row in prof["cumulative_package"][:10]:
            lines.append(f"| `{row['function']}` | {row['calls']} | {row['cumtime_s']:.3f} | {100 * row['cum_share']:.0f}% |")
        lines.append("")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
