"""onnxruntime predict latency per env step (1 and 16 envs), next to torch eager predict of the same model.

Both sides run the same loop, :func:`predict_loop` (``benchmarks/speed.py`` imports it, with
:func:`time_loop` and :func:`rollout_inputs`, for its torch rows): ``predict`` with explicit
rewards, deterministic, warm, rolling a real context (``episode_start`` only on the first call), on
real observation sequences. The ONNX side is :class:`sb3_drdt3.export.OnnxSeqPolicy` (numpy +
onnxruntime, ``threads`` intra-op threads) on the graph :func:`sb3_drdt3.export.export_onnx` writes
(deterministic, fp32).

For ``benchmarks/speed.py``: :func:`time_onnx_predict` returns, per ``n_envs``, the same keys as
its ``time_predict`` (``ms_per_call``, ``ms_per_env_step``, ``cpu_ms_per_call``, ``all_ms_per_call``,
``calls``), plus ``16_over_1`` and the one-off ``export_s``.

Usage: ``OMP_NUM_THREADS=1 python benchmarks/onnx_latency.py [--threads 1] [--steps 200] [--models DRDT3 DT]``
(the models are speed.py's size: embed 128, 1 layer, 1 head, K=6, timestep table of 1000 rows, on
Hopper-v5; the dataset is ``d4rl-local/hopper/medium-v0`` when it is installed, else 30 random-action
Hopper episodes: the latency does not depend on the weights).
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

DATASET = "d4rl-local/hopper/medium-v0"

Rollouts = Mapping[int, tuple[np.ndarray, np.ndarray]]


def predict_loop(policy: Any, obs: np.ndarray, rew: np.ndarray) -> None:
    """``policy.predict`` along ``obs`` (n_steps, n_envs, obs_dim) with rewards ``rew`` (n_steps, n_envs)."""
    state = None
    n_envs = obs.shape[1]
    starts = np.ones(n_envs, dtype=bool)
    not_start = np.zeros(n_envs, dtype=bool)
    for t in range(len(obs)):
        rewards = rew[t - 1] if t > 0 else np.zeros(n_envs, dtype=np.float32)
        _, state = policy.predict(obs[t], state, starts if t == 0 else not_start, deterministic=True, rewards=rewards)


def time_loop(policy: Any, obs: np.ndarray, rew: np.ndarray, repeats: int) -> dict[str, Any]:
    """Best of ``repeats`` timed passes of :func:`predict_loop` (after a 20-step warm-up)."""
    n_steps, n_envs = obs.shape[:2]
    predict_loop(policy, obs[:20], rew[:20])  # warm
    per_call, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        predict_loop(policy, obs, rew)
        per_call.append((time.perf_counter() - t0) / n_steps)
        cpu.append((time.process_time() - c0) / n_steps)
    best = float(np.min(per_call))
    return {"ms_per_call": 1000 * best, "ms_per_env_step": 1000 * best / n_envs,
            "cpu_ms_per_call": 1000 * float(np.min(cpu)),
            "all_ms_per_call": [1000 * x for x in per_call], "calls": n_steps}


def synthetic_rollouts(model: Any, n_envs: Sequence[int], n_steps: int, seed: int = 0) -> dict[int, tuple]:
    """Observations drawn around the model's dataset statistics and unit rewards (when no real
    rollouts are given): obs (n_steps, n, obs_dim) float32, rewards (n_steps, n) float32."""
    rng = np.random.default_rng(seed)
    mean = model.policy.obs_mean.cpu().numpy()
    std = model.policy.obs_std.cpu().numpy()
    out = {}
    for n in n_envs:
        obs = (mean + std * rng.standard_normal((n_steps, n, mean.shape[0]))).astype(np.float32)
        out[n] = (obs, np.ones((n_steps, n), dtype=np.float32))
    return out


def time_onnx_predict(
    model: Any,
    rollouts: Rollouts | None = None,
    *,
    n_envs: Sequence[int] = (1, 16),
    n_steps: int = 200,
    repeats: int = 3,
    threads: int = 1,
    path: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """onnxruntime predict latency of ``model`` (a trained DRDT3 / DT3 / DT) at each ``n_envs``.

    :param rollouts: ``{n_envs: (obs (n_steps, n_envs, obs_dim), rewards (n_steps, n_envs))}``, e.g.
        speed.py's ``rollout_inputs(buffer, n, steps)`` for each n (``None``: :func:`synthetic_rollouts`).
    :param n_envs: the batch sizes to time (the keys of ``rollouts`` when given).
    :param n_steps: steps of a synthetic rollout.
    :param repeats: timed passes per batch size (the best is reported).
    :param threads: onnxruntime intra-op threads.
    :param path: where to write the graph (``None``: a temporary file, removed afterwards).
    :return: ``{"n_envs=N": {ms_per_call, ms_per_env_step, cpu_ms_per_call, all_ms_per_call, calls},
        ..., "16_over_1": ratio (when both are timed), "export_s": one-off export time, "threads": threads}``.
    """
    from sb3_drdt3.export import OnnxSeqPolicy, export_onnx

    rollouts = dict(rollouts) if rollouts is not None else synthetic_rollouts(model, n_envs, n_steps)
    with tempfile.TemporaryDirectory() as tmp:
        target = Path(path) if path is not None else Path(tmp) / "policy.onnx"
        t0 = time.perf_counter()
        export_onnx(model, target)
        export_s = time.perf_counter() - t0
        policy = OnnxSeqPolicy(target, num_threads=threads)
        result: dict[str, Any] = {f"n_envs={n}": time_loop(policy, *rollouts[n], repeats) for n in rollouts}
    if "n_envs=1" in result and "n_envs=16" in result:
        result["16_over_1"] = result["n_envs=16"]["ms_per_call"] / result["n_envs=1"]["ms_per_call"]
    result["export_s"] = export_s
    result["threads"] = threads
    return result


def time_torch_predict(model: Any, rollouts: Rollouts, repeats: int = 3) -> dict[str, Any]:
    """torch eager ``model.predict`` latency on the same rollouts (speed.py's ``time_predict`` keys)."""
    result: dict[str, Any] = {f"n_envs={n}": time_loop(model, *rollouts[n], repeats) for n in rollouts}
    if "n_envs=1" in result and "n_envs=16" in result:
        result["16_over_1"] = result["n_envs=16"]["ms_per_call"] / result["n_envs=1"]["ms_per_call"]
    return result


# ---------------------------------------------------------------------- __main__
def _random_hopper_episodes(n_episodes: int = 30, seed: int = 0) -> list[dict]:
    import gymnasium as gym

    env = gym.make("Hopper-v5")
    rng = np.random.default_rng(seed)
    episodes = []
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed + i)
        observations, actions, rewards, terminated = [obs], [], [], False
        for _ in range(1000):
            action = rng.uniform(-1, 1, 3).astype(np.float32)
            obs, reward, terminated, truncated, _ = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(reward)
            if terminated or truncated:
                break
        last = np.eye(len(actions), dtype=bool)[-1]
        episodes.append(dict(observations=np.array(observations), actions=np.array(actions),
                             rewards=np.array(rewards), terminations=last & terminated,
                             truncations=last & (not terminated)))
    return episodes


def _dataset() -> tuple[Any, str]:
    root = Path(os.environ.get("MINARI_DATASETS_PATH", Path.home() / ".minari" / "datasets"))
    if (root / DATASET).exists():
        return DATASET, DATASET
    return _random_hopper_episodes(), "30 random-action Hopper-v5 episodes"


def rollout_inputs(buffer: Any, n_envs: int, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Real observations and rewards: env i follows the buffer's i-th episode of at least
    ``n_steps + 1`` steps from its start (obs (n_steps, n_envs, obs_dim), rewards (n_steps, n_envs))."""
    obs = np.zeros((n_steps, n_envs, buffer.obs_dim), dtype=np.float32)
    rew = np.zeros((n_steps, n_envs), dtype=np.float32)
    long = np.flatnonzero(buffer.episode_lengths >= n_steps + 1)
    for i in range(n_envs):
        start = buffer.episode_starts[long[i % len(long)]]
        obs[:, i] = buffer.observations[start : start + n_steps]
        rew[:, i] = buffer.rewards[start : start + n_steps]
    return obs, rew


def _rollouts_from(model: Any, n_envs: Sequence[int], n_steps: int) -> dict[int, tuple]:
    """Real observation sequences (:func:`rollout_inputs`), synthetic ones when no episode is long enough."""
    buffer = model.setup_dataset()
    if not np.any(buffer.episode_lengths >= n_steps + 1):
        return synthetic_rollouts(model, n_envs, n_steps)
    return {n: rollout_inputs(buffer, n, n_steps) for n in n_envs}


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=1, help="torch and onnxruntime threads")
    parser.add_argument("--steps", type=int, default=200, help="predict calls per timed pass")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--models", nargs="+", default=["DT", "DT3", "DRDT3"], choices=["DT", "DT3", "DRDT3"])
    args = parser.parse_args(argv)

    import gymnasium as gym
    import torch as th

    import sb3_drdt3

    th.set_num_threads(args.threads)
    dataset, source = _dataset()
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {th.__version__}, "
          f"{args.threads} thread(s); load {os.getloadavg()[0]:.2f}; data: {source}", flush=True)
    results: dict[str, Any] = {}
    rows = []
    for name in args.models:
        cls: Callable[..., Any] = getattr(sb3_drdt3, name)
        model = cls("MlpSeqPolicy", gym.make("Hopper-v5"), dataset=dataset, batch_size=64, context_len=6,
                    warmup_steps=1, seed=0, target_return=3600, return_scale=1000.0, device="cpu",
                    policy_kwargs=dict(embed_dim=128, n_layers=1, n_heads=1, dropout=0.1, max_timestep=1000))
        model.learn(1)  # sets the dataset statistics
        rollouts = _rollouts_from(model, (1, 16), args.steps)
        eager = time_torch_predict(model, rollouts, args.repeats)
        onnx = time_onnx_predict(model, rollouts, repeats=args.repeats, threads=args.threads)
        results[name] = {"torch eager": eager, "onnxruntime": onnx}
        for n in (1, 16):
            e, o = eager[f"n_envs={n}"], onnx[f"n_envs={n}"]
            rows.append((name, n, e["ms_per_call"], o["ms_per_call"], o["ms_per_env_step"],
                         e["ms_per_call"] / o["ms_per_call"]))
        print(f"  {name}: exported in {onnx['export_s']:.1f} s", flush=True)
    print("\n| model | n_envs | torch eager ms/call | onnxruntime ms/call | onnxruntime ms/env step | speed-up |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for name, n, eager_ms, onnx_ms, per_env, ratio in rows:
        print(f"| {name} | {n} | {eager_ms:.3f} | {onnx_ms:.3f} | {per_env:.3f} | {ratio:.1f}x |")
    return results


if __name__ == "__main__":
    main()
