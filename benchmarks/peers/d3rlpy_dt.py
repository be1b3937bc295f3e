"""d3rlpy peers (DecisionTransformer, TD3+BC, IQL), run in d3rlpy's own venv.

d3rlpy 2.8.1 pins gymnasium 1.0, so it cannot share sb3_drdt3's venv: ``benchmarks/speed.py`` and
``benchmarks/scores.py`` export a dataset as npz (``observations``, ``actions``, ``rewards``,
``terminals``, ``timeouts``: one row per step, D4RL layout) and call this script with
``benchmarks/peers/.venv-d3rlpy/bin/python``. It writes JSON to ``--out``.

Modes:

- ``speed``: gradient steps per second (dataset sampling + ``algo.update``, as in d3rlpy's own
  ``fit`` loop) at each ``--batch-sizes``, and the parameter count;
- ``score``: train ``--steps`` gradient steps at ``--batch-size``, then evaluate ``--eval-episodes``
  episodes on Hopper-v5 (gymnasium 1.0's; DT through d3rlpy's stateful wrapper at ``--target-return``).

The DT configuration mirrors d3rlpy's reproduction script for D4RL MuJoCo (state MLP encoder
``VectorEncoderFactory([embed], exclude_last_activation=True)``, standard observation scaler, rewards
x 0.001, GPT AdamW with weight decay 1e-4, grad-norm clip 0.25, linear warm-up), with the width,
depth, context, learning rate and warm-up set to ours.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402


def load_dataset(npz_path: str):
    import d3rlpy

    data = np.load(npz_path)
    return d3rlpy.dataset.MDPDataset(
        observations=data["observations"].astype(np.float32),
        actions=data["actions"].astype(np.float32),
        rewards=data["rewards"].astype(np.float32),
        terminals=data["terminals"].astype(np.float32),
        timeouts=data["timeouts"].astype(np.float32),
    )


def make_algo(args):
    import d3rlpy

    if args.algo == "dt":
        config = d3rlpy.algos.DecisionTransformerConfig(
            batch_size=args.batch_size,
            learning_rate=args.learning_rate,
            optim_factory=d3rlpy.optimizers.GPTAdamWFactory(
                weight_decay=1e-4,
                clip_grad_norm=0.25,
                lr_scheduler_factory=d3rlpy.optimizers.WarmupSchedulerFactory(warmup_steps=max(1, args.warmup_steps)),
            ),
            encoder_factory=d3rlpy.models.VectorEncoderFactory([args.embed_dim], exclude_last_activation=True),
            observation_scaler=d3rlpy.preprocessing.StandardObservationScaler(),
            reward_scaler=d3rlpy.preprocessing.MultiplyRewardScaler(0.001),
            context_size=args.context_len,
            num_heads=args.n_heads,
            num_layers=args.n_layers,
            max_timestep=1000,
            position_encoding_type=d3rlpy.PositionEncodingType.SIMPLE,
        )
    elif args.algo == "td3bc":
        config = d3rlpy.algos.TD3PlusBCConfig(
            batch_size=args.batch_size,
            observation_scaler=d3rlpy.preprocessing.StandardObservationScaler(),
        )
    elif args.algo == "iql":
        config = d3rlpy.algos.IQLConfig(
            batch_size=args.batch_size,
            observation_scaler=d3rlpy.preprocessing.StandardObservationScaler(),
            reward_scaler=d3rlpy.preprocessing.ReturnBasedRewardScaler(multiplier=1000.0),
        )
    else:
        raise ValueError(f"unknown algo {args.algo}")
    return config.create(device="cpu:0")


def build(algo, dataset, is_transformer: bool) -> None:
    from d3rlpy.algos.utility import (
        build_scalers_with_trajectory_slicer,
        build_scalers_with_transition_picker,
    )

    if is_transformer:
        build_scalers_with_trajectory_slicer(algo, dataset)
    else:
        build_scalers_with_transition_picker(algo, dataset)
    algo.build_with_dataset(dataset)


def one_step(algo, dataset, batch_size: int, args, is_transformer: bool) -> dict:
    # What d3rlpy's fit loop does per step: sample a batch, then update.
    if is_transformer:
        batch = dataset.sample_trajectory_batch(batch_size, length=args.context_len)
    else:
        batch = dataset.sample_transition_batch(batch_size)
    return algo.update(batch)


def n_params(algo) -> int:
    modules = algo.impl.modules
    seen, total = set(), 0
    for name in dir(modules):
        mod = getattr(modules, name, None)
        if isinstance(mod, torch.nn.Module):
            for p in mod.parameters():
                if id(p) not in seen:
                    seen.add(id(p))
                    total += p.numel()
    return total


def run_speed(args) -> dict:
    dataset = load_dataset(args.npz)
    out = {"algo": args.algo, "threads": torch.get_num_threads(), "batch": {}}
    for bs in args.batch_sizes:
        args.batch_size = bs
        torch.manual_seed(0)
        algo = make_algo(args)
        build(algo, dataset, args.algo == "dt")
        out["n_params"] = n_params(algo)
        for _ in range(args.warmup_iters):
            one_step(algo, dataset, bs, args, args.algo == "dt")
        times, cpu = [], []
        for _ in range(args.iters):
            t0, c0 = time.perf_counter(), time.process_time()
            one_step(algo, dataset, bs, args, args.algo == "dt")
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        times = np.asarray(times)
        t0 = time.perf_counter()
        for _ in range(10):
            dataset.sample_trajectory_batch(bs, length=args.context_len)
        sample_s = (time.perf_counter() - t0) / 10
        out["batch"][str(bs)] = {
            "sample_s": sample_s,
            "median_step_s": float(np.median(times)),
            "median_cpu_s": float(np.median(cpu)),
            "mean_step_s": float(times.mean()),
            "steps_per_s": float(1.0 / np.median(times)),
            "samples_per_s": float(bs / np.median(times)),
            "iters": args.iters,
        }
    # Predict latency of the stateful wrapper (one env; d3rlpy has no batched DT inference).
    if args.algo == "dt":
        wrapper = algo.as_stateful_wrapper(target_return=args.target_return)
        obs = np.asarray(dataset.episodes[0].observations[: args.predict_iters + 20], dtype=np.float32)
        for i in range(20):
            wrapper.predict(obs[i], 1.0)
        t0, c0 = time.perf_counter(), time.process_time()
        for i in range(args.predict_iters):
            if i % 200 == 0:
                wrapper.reset()
            wrapper.predict(obs[20 + i], 1.0)
        out["predict_ms_per_step_1env"] = 1000 * (time.perf_counter() - t0) / args.predict_iters
        out["predict_cpu_ms_per_step_1env"] = 1000 * (time.process_time() - c0) / args.predict_iters
    return out


def evaluate(algo, args) -> tuple[list[float], list[int]]:
    import gymnasium as gym

    env = gym.make("Hopper-v5")
    returns, lengths = [], []
    for ep in range(args.eval_episodes):
        obs, _ = env.reset(seed=args.eval_seed + ep)
        wrapper = algo.as_stateful_wrapper(target_return=args.target_return) if args.algo == "dt" else None
        reward, total, length, done = 0.0, 0.0, 0, False
        while not done:
            if wrapper is not None:
                action = wrapper.predict(obs.astype(np.float32), reward)
            else:
                action = algo.predict(obs[None].astype(np.float32))[0]
            obs, reward, terminated, truncated, _ = env.step(action)
            reward = float(reward)
            total += reward
            length += 1
            done = terminated or truncated
        returns.append(total)
        lengths.append(length)
    return returns, lengths


def run_score(args) -> dict:
    import d3rlpy

    d3rlpy.seed(args.seed)
    dataset = load_dataset(args.npz)
    algo = make_algo(args)
    is_transformer = args.algo == "dt"
    build(algo, dataset, is_transformer)
    losses, curve = [], []
    train_s = eval_s = 0.0
    t0 = time.perf_counter()
    for step in range(args.steps):
        loss = one_step(algo, dataset, args.batch_size, args, is_transformer)
        if step % max(1, args.steps // 20) == 0 or step == args.steps - 1:
            losses.append({"step": step + 1, **{k: float(v) for k, v in loss.items()}})
        if args.eval_every and (step + 1) % args.eval_every == 0 and step + 1 < args.steps:
            train_s += time.perf_counter() - t0
            e0 = time.perf_counter()
            r, _ = evaluate(algo, args)
            eval_s += time.perf_counter() - e0
            curve.append({"step": step + 1, "returns": r})
            t0 = time.perf_counter()
    train_s += time.perf_counter() - t0
    e0 = time.perf_counter()
    returns, lengths = evaluate(algo, args)
    eval_s += time.perf_counter() - e0
    curve.append({"step": args.steps, "returns": returns})
    return {
        "returns": returns,
        "lengths": lengths,
        "curve": curve,
        "train_s": train_s,
        "eval_s": eval_s,
        "losses": losses,
        "n_params": n_params(algo),
        "d3rlpy_version": d3rlpy.__version__,
        "threads": torch.get_num_threads(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--mode", choices=["speed", "score"], required=True)
    parser.add_argument("--npz", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--algo", choices=["dt", "td3bc", "iql"], default="dt")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[256, 2048])
    parser.add_argument("--iters", type=int, default=30)
    parser.add_argument("--warmup-iters", type=int, default=5)
    parser.add_argument("--predict-iters", type=int, default=300)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--eval-every", type=int, default=0, help="also evaluate every this many steps (curve)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--eval-seed", type=int, default=10_000)
    parser.add_argument("--target-return", type=float, default=3600.0)
    parser.add_argument("--context-len", type=int, default=6)
    parser.add_argument("--embed-dim", type=int, default=128)
    parser.add_argument("--n-layers", type=int, default=1)
    parser.add_argument("--n-heads", type=int, default=1)
    parser.add_argument("--learning-rate", type=float, default=3e-4)
    parser.add_argument("--warmup-steps", type=int, default=200)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    result = run_speed(args) if args.mode == "speed" else run_score(args)
    with open(args.out, "w") as file:
        json.dump(result, file, indent=2)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
