"""What one acting step of eager ``predict`` costs in torch ops: the fast path against the module path.

For DT, DT3 and DRDT3 at the benchmark's size (``speed.make_models``: embed 128, 1 layer, K=6, the
library's heads), one env, a full 6-step context from a real rollout, deterministic: the number of aten
ops one step dispatches (counted with a ``TorchDispatchMode``) and its latency, for
:class:`sb3_drdt3.fast_acting.FastActor` (what ``predict`` runs) and for ``policy.act`` through the
modules (its reference), alternating in one process (best and median of ``--rounds`` rounds of
``--calls`` calls). At one env a step costs per-op overhead, not arithmetic, so the op count is the
number to watch; the latency ratio says what it buys on this machine.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/acting_ops.py [--rounds 15] [--calls 100]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import Counter
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))


def count_ops(fn) -> Counter:
    """The aten ops ``fn()`` dispatches, by name."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class Count(TorchDispatchMode):
        def __init__(self) -> None:
            super().__init__()
            self.ops: Counter = Counter()

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            self.ops[str(func.overloadpacket.__name__)] += 1
            return func(*args, **(kwargs or {}))

    with Count() as counter:
        fn()
    return counter.ops


def measure(model, obs, rew, rounds: int, calls: int) -> dict:
    """Op counts and latencies (ms: best, median) of one step of both paths for ``model`` on a full context."""
    import numpy as np
    import torch as th

    from sb3_drdt3.fast_acting import fast_actor

    policy = model.policy
    state = None
    for t in range(10):  # a full context of real steps
        rewards = rew[t - 1 : t] if t else np.zeros(1, np.float32)
        _, state = model.predict(obs[t], state, np.array([t == 0]), deterministic=True, rewards=rewards)
    k = policy.context_len
    mask = th.as_tensor(np.arange(k)[None, :] >= (k - state.lengths)[:, None])
    inputs = [th.as_tensor(x) for x in state[:4]]
    with th.inference_mode():
        actor = fast_actor(policy)
        paths = {"fast path": lambda: actor(state, True),
                 "module path": lambda: policy.act(*inputs, mask, deterministic=True)}
        for fn in paths.values():
            fn()  # warm: prepared weights and this window pattern's masks are built outside the count
        ops = {path: count_ops(fn) for path, fn in paths.items()}
        times: dict[str, list[float]] = {path: [] for path in paths}
        for _ in range(rounds):
            for path, fn in paths.items():
                t0 = time.perf_counter()
                for _ in range(calls):
                    fn()
                times[path].append((time.perf_counter() - t0) / calls * 1e3)
    return {path: {"ops": ops[path], "best_ms": min(times[path]), "median_ms": float(np.median(times[path]))}
            for path in paths}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--calls", type=int, default=100)
    args = parser.parse_args()

    import torch as th
    from onnx_latency import rollout_inputs
    from speed import make_models

    models = make_models(256, threads=1)
    buffer = models["DRDT3"].setup_dataset()
    obs, rew = rollout_inputs(buffer, 1, 10)
    print(f"torch {th.__version__}, one thread, load {os.getloadavg()[0]:.1f}", flush=True)
    for name, model in models.items():
        model.setup_dataset(buffer)
        result = measure(model, obs, rew, args.rounds, args.calls)
        for path, r in result.items():
            top = ", ".join(f"{op} {n}" for op, n in r["ops"].most_common(6))
            print(f"{name} {path}: {sum(r['ops'].values())} ops ({top}); {r['best_ms']:.3f} ms best, "
                  f"{r['median_ms']:.3f} ms median", flush=True)
        fast, module = result["fast path"], result["module path"]
        print(f"{name}: fast path {module['best_ms'] / fast['best_ms']:.2f}x (best) / "
              f"{module['median_ms'] / fast['median_ms']:.2f}x (median) faster than the module path", flush=True)


if __name__ == "__main__":
    main()
