"""Acting on CPU with several torch threads: one-process A/B of ``predict`` with and without the
single-thread guard (``sb3_drdt3.policies.acting_threads``).

For DT and DRDT3 (library default sizes, untrained: latency does not depend on the weights), with
``torch.set_num_threads(--threads)``, it times ``policy.predict`` for 1, 16, 64 and 256 envs on random
observations, the guard on (the library's behaviour: few envs act on one thread) and off
(``SINGLE_THREAD_ACTING_ENVS = 0``: every op may use all threads). Both variants alternate within
each round; cells are the median over rounds of wall and CPU milliseconds per call. The data is the
quickstart's local InvertedPendulum dataset (built in seconds when missing).

    python benchmarks/acting_threads.py [--threads 2] [--calls 200] [--rounds 5]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

import sb3_drdt3.policies as policies_module

RESULTS = Path(__file__).resolve().parent / "results"


def time_predict(policy, n_envs: int, calls: int, rng: np.random.Generator) -> tuple[float, float]:
    """(wall ms, CPU ms) per ``predict`` call over one ``calls``-step rollout of ``n_envs`` envs."""
    obs = rng.standard_normal((calls, n_envs, policy.obs_dim)).astype(np.float32)
    rewards = np.ones(n_envs, dtype=np.float32)
    starts = np.zeros(n_envs, dtype=bool)
    state = None
    _, state = policy.predict(obs[0], state, np.ones(n_envs, dtype=bool), deterministic=True, rewards=rewards)
    w0, c0 = time.perf_counter(), time.process_time()
    for t in range(calls):
        if t % 50 == 0:  # new episodes now and then: contexts of every length are timed
            state = None
        _, state = policy.predict(obs[t], state, starts if state is not None else None, deterministic=True,
                                  rewards=rewards)
    return 1000 * (time.perf_counter() - w0) / calls, 1000 * (time.process_time() - c0) / calls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--calls", type=int, default=200)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 16, 64, 256])
    args = parser.parse_args()
    import gymnasium as gym
    import minari

    from sb3_drdt3 import DRDT3, DT
    from sb3_drdt3.data import load_trajectories
    from sb3_drdt3.quickstart import QUICKSTART_DATASET, QUICKSTART_ENV, build_quickstart_dataset

    if QUICKSTART_DATASET not in minari.list_local_datasets():
        build_quickstart_dataset()  # (seconds)
    buffer = load_trajectories(QUICKSTART_DATASET)
    torch.set_num_threads(args.threads)
    models = {name: cls("MlpSeqPolicy", gym.make(QUICKSTART_ENV), dataset=buffer, seed=0, device="cpu")
              for name, cls in (("DT", DT), ("DRDT3", DRDT3))}
    default_limit = policies_module.SINGLE_THREAD_ACTING_ENVS
    variants = {"guard on (library)": default_limit, "guard off": 0}
    cells: dict[tuple, list[tuple[float, float]]] = {}
    rng = np.random.default_rng(0)
    load_before = os.getloadavg()
    try:
        for round_ in range(args.rounds):
            for name, model in models.items():
                for n_envs in args.envs:
                    order = list(variants.items())
                    for variant, limit in order if round_ % 2 == 0 else order[::-1]:  # (alternating order)
                        policies_module.SINGLE_THREAD_ACTING_ENVS = limit
                        cells.setdefault((name, n_envs, variant), []).append(
                            time_predict(model.policy, n_envs, args.calls, rng))
    finally:
        policies_module.SINGLE_THREAD_ACTING_ENVS = default_limit
    rows = []
    print(f"torch {torch.__version__}, {args.threads} torch threads, {os.cpu_count()} CPUs, load "
          f"{load_before[0]:.1f} -> {os.getloadavg()[0]:.1f}; median of {args.rounds} rounds of {args.calls} calls")
    print(f"{'model':6s} {'envs':>4s} {'variant':20s} {'wall ms':>8s} {'CPU ms':>8s}")
    for (name, n_envs, variant), values in cells.items():
        wall, cpu = (float(np.median([v[i] for v in values])) for i in (0, 1))
        rows.append(dict(model=name, n_envs=n_envs, variant=variant, wall_ms=wall, cpu_ms=cpu))
        print(f"{name:6s} {n_envs:4d} {variant:20s} {wall:8.2f} {cpu:8.2f}")
    for name in models:
        for n_envs in args.envs:
            on, off = (next(r for r in rows if (r["model"], r["n_envs"], r["variant"]) == (name, n_envs, v))
                       for v in variants)
            print(f"{name} {n_envs} env(s): guard on is {off['wall_ms'] / on['wall_ms']:.2f}x faster in wall time, "
                  f"{off['cpu_ms'] / on['cpu_ms']:.2f}x less CPU")
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "acting_threads.json").write_text(json.dumps(dict(
        threads=args.threads, calls=args.calls, rounds=args.rounds, load_before=load_before,
        load_after=os.getloadavg(), torch=torch.__version__, rows=rows), indent=1))


if __name__ == "__main__":
    main()
