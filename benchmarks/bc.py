"""Behaviour cloning baseline of the score benchmarks (``scores.py``, ``study.py``).

MLP obs-256-256-act (ReLU, tanh output); states normalised with the dataset's mean/std; MSE on
actions scaled to [-1, 1]; Adam at ``learning_rate``; transitions sampled uniformly. Evaluated on
Hopper-v5 like every other algorithm (episode ``i`` reset with seed ``eval_seed + i``).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np


def evaluate_bc(net, buf, n_episodes: int, eval_seed: int, make_eval_env: Callable) -> tuple[list, list]:
    """Returns and lengths of ``n_episodes`` deterministic episodes (10 envs batched at most)."""
    import torch as th

    n_envs = min(n_episodes, 10)
    venv = make_eval_env(n_envs, eval_seed)
    low, high = buf.action_low, buf.action_high
    returns, lengths = [], []
    net.eval()
    while len(returns) < n_episodes:
        # One episode per env per round (like evaluate_policy's even split).
        o = venv.reset()
        running = np.zeros(n_envs)
        steps = np.zeros(n_envs, dtype=int)
        alive = np.ones(n_envs, dtype=bool)
        while alive.any():
            with th.inference_mode():
                a = net(th.as_tensor(((o - buf.obs_mean) / buf.obs_std).astype(np.float32))).numpy()
            o, r, done, _ = venv.step(low + 0.5 * (a + 1.0) * (high - low))
            running += r * alive
            steps += alive
            for i in np.flatnonzero(done & alive):
                alive[i] = False
                if len(returns) < n_episodes:
                    returns.append(float(running[i]))
                    lengths.append(int(steps[i]))
    net.train()
    return returns, lengths


def run_bc(spec: dict, dataset_id: str, make_eval_env: Callable, eval_every: int = 0) -> dict:
    """Train BC for ``spec["steps"]`` steps; evaluate at the end (and every ``eval_every`` steps)."""
    import torch as th
    from torch import nn

    from sb3_drdt3.data import load_trajectories

    th.set_num_threads(spec["threads"])
    th.manual_seed(spec["seed"])
    gen = np.random.default_rng(spec["seed"])
    t0 = time.perf_counter()
    buf = load_trajectories(dataset_id, seed=spec["seed"])
    obs = th.as_tensor((buf.observations - buf.obs_mean) / buf.obs_std)
    low, high = buf.action_low, buf.action_high
    act = th.as_tensor(2.0 * (buf.actions - low) / (high - low) - 1.0).clamp(-1, 1)
    load_s = time.perf_counter() - t0
    net = nn.Sequential(nn.Linear(buf.obs_dim, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(),
                        nn.Linear(256, buf.act_dim), nn.Tanh())
    opt = th.optim.Adam(net.parameters(), lr=spec["learning_rate"])
    every = max(1, spec["steps"] // 20)
    losses, curve = [], []
    train_s = eval_s = 0.0
    t0 = time.perf_counter()
    for step in range(1, spec["steps"] + 1):
        idx = th.as_tensor(gen.integers(0, len(obs), spec["batch_size"]))
        loss = (net(obs[idx]) - act[idx]).square().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % every == 0 or step == 1:
            losses.append({"step": step, "loss": loss.item()})
        if step == spec["steps"] or (eval_every and step % eval_every == 0):
            train_s += time.perf_counter() - t0
            e0 = time.perf_counter()
            returns, lengths = evaluate_bc(net, buf, spec["eval_episodes"], spec["eval_seed"], make_eval_env)
            eval_s += time.perf_counter() - e0
            curve.append({"step": step, "returns": returns})
            t0 = time.perf_counter()
    return {
        "returns": returns,
        "lengths": lengths,
        "curve": curve,
        "normalization": "D4RL constants for hopper",
        "load_s": load_s,
        "train_s": train_s,
        "eval_s": eval_s,
        "n_params": sum(p.numel() for p in net.parameters()),
        "losses": losses,
    }
