"""Why does the refiner cost points? Action errors of one trained DRDT3 under several reverse-chain samplers.

Every trained DRDT3 of the study acts worse through its refiner than with its coarse actions alone (the
study's "refiner bypassed" column). This script takes finished study models and measures, on the study's
fixed dataset windows (:func:`common.fixed_windows`, actions in [-1, 1] units), the MSE against the
dataset action of:

- ``coarse``: DT3's coarse action (the refiner bypassed);
- ``ddpm_mean``: the library's deterministic sampler (DDPM reverse chain from a^N = 0, no injected noise);
- ``ddpm_sample``: one stochastic DDPM chain (the paper's Algorithm 2);
- ``ddpm_mean_of_k``: the average of K stochastic chains (a Monte-Carlo estimate of the refiner's
  conditional mean E[a | condition], the MSE-optimal action of the distribution it learnt);
- ``ddim``: the deterministic DDIM chain (eta = 0) from a^N = 0;
- ``x0_first``: the refiner's one-shot estimate of a^0 at the first reverse step from a^N = 0;

plus the per-step noise-prediction error (the diffusion loss at each i, on the same windows, fixed noise)
and the least-squares slope of each sampler's action on the coarse one.

Usage (finished run folders of ``study.py``; read only)::

    python benchmarks/refiner_samplers.py --runs benchmarks/runs/study/main/drdt3_end_state__hopper-medium-replay__s0 \\
        --out benchmarks/results/refiner_samplers.json

It prints a markdown table and, with ``--out``, writes the numbers as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import DATASETS, fixed_windows  # noqa: E402


def ddim_chain(refiner, condition, a_start, first: int | None = None):
    """Deterministic DDIM (eta = 0) from ``a_start`` at step ``first`` (default N) down to a^0."""
    import torch as th

    N = refiner.n_steps
    first = N if first is None else first
    abar = refiner.alphas_cumprod
    a = a_start
    for idx in reversed(range(first)):
        i = th.full((a.shape[0],), idx + 1, dtype=th.long)
        eps = refiner.model(a, i, condition)
        a0 = (a - (1 - abar[idx]).sqrt() * eps) / abar[idx].sqrt()
        if refiner.clip_denoised:
            a0 = a0.clamp(-1.0, 1.0)
            eps = (a - abar[idx].sqrt() * a0) / (1 - abar[idx]).sqrt()
        prev = abar[idx - 1] if idx > 0 else abar.new_tensor(1.0)
        a = prev.sqrt() * a0 + (1 - prev).sqrt() * eps
    return a.clamp(-1.0, 1.0)


def probe(model, n: int, k: int, seed: int) -> dict:
    import torch as th

    policy = model.policy
    refiner = policy.refiner
    if refiner is None:
        raise SystemExit("this model has no refiner (a DT or DT3): nothing to probe")
    g = th.Generator().manual_seed(seed)
    with th.inference_mode():
        states, actions, rtg, ts, mask = fixed_windows(model, n)
        coarse, condition = policy.coarse_and_condition(states, actions, rtg, ts, mask, last_only=True)
        target = actions[:, -1]
        N = refiner.n_steps
        zeros = th.zeros_like(target)
        i_first = th.full((n,), N, dtype=th.long)
        eps0 = refiner.model(zeros, i_first, condition)
        x0_first = (-refiner.sqrt_recipm1_alphas_cumprod[N - 1] * eps0).clamp(-1.0, 1.0)
        samples = th.stack([refiner.sample(condition, generator=g) for _ in range(k)])
        actions_by = {
            "coarse": coarse,
            "ddpm_mean": refiner.sample(condition, deterministic=True),
            "ddpm_sample": samples[0],
            "ddpm_mean_of_k": samples.mean(0),
            "ddim": ddim_chain(refiner, condition, zeros),
            "x0_first": x0_first,
        }
        noise = th.randn(target.shape, generator=g)
        per_step = []
        for i in range(1, N + 1):
            steps = th.full((n,), i, dtype=th.long)
            pred = refiner.model(refiner.q_sample(target, steps, noise), steps, condition)
            per_step.append(float((pred - noise).square().mean()))
    c = coarse.numpy()
    out = {"n_windows": n, "k": k, "mse": {}, "slope_on_coarse": {}, "sample_std": float(samples.std(0).mean()),
           "eps_mse_per_step": per_step}
    for name, a in actions_by.items():
        out["mse"][name] = float((a - target).square().mean())
        a = a.numpy()
        out["slope_on_coarse"][name] = [float(np.polyfit(c[:, j], a[:, j], 1)[0]) for j in range(c.shape[1])]
    return out


def main(argv: list[str] | None = None) -> None:
    import torch as th

    import sb3_drdt3

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", nargs="+", required=True, help="finished study run folders (ALGO__DATASET__sSEED)")
    parser.add_argument("--n", type=int, default=4096, help="dataset windows (the study's diagnostics use 4096)")
    parser.add_argument("--k", type=int, default=32, help="stochastic chains averaged for ddpm_mean_of_k")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="write the results here as JSON")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    results = []
    for folder in map(Path, args.runs):
        algo, dataset, seed = folder.name.split("__")
        cls = sb3_drdt3.DT3 if algo.startswith("dt3") else sb3_drdt3.DRDT3
        model = cls.load(folder / "model.zip", dataset=DATASETS[dataset], device="cpu", compile=False)
        res = {"run": folder.name, "step": int(model.num_timesteps), **probe(model, args.n, args.k, args.seed)}
        results.append(res)
        print(f"{folder.name} (step {res['step']}): " + ", ".join(f"{k} {v:.4f}" for k, v in res["mse"].items())
              + f"; eps MSE per step {[round(x, 3) for x in res['eps_mse_per_step']]}", flush=True)
    names = list(results[0]["mse"])
    print("\n| run | step | " + " | ".join(names) + " |\n|---|---|" + "---|" * len(names))
    for r in results:
        print(f"| {r['run']} | {r['step']} | " + " | ".join(f"{r['mse'][k]:.4f}" for k in names) + " |")
    if args.out:
        args.out.write_text(json.dumps({"n": args.n, "k": args.k, "seed": args.seed, "results": results}, indent=1))


if __name__ == "__main__":
    main()
