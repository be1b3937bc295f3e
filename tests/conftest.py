"""Shared pytest fixtures (generic: usable by any test module)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread() -> Iterator[None]:
    """Every test runs torch on one thread: the models are tiny (threads only add overhead) and the
    suite shares the machine. (Subprocesses a test starts set their own.)"""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def minari_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Point Minari's local store (``MINARI_DATASETS_PATH``) at a fresh temporary directory.

    Tests that create or load Minari datasets use it so they never touch ``~/.minari``.
    """
    root = tmp_path / "minari_datasets"
    root.mkdir()
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


@pytest.fixture
def rng() -> np.random.Generator:
    """A NumPy generator with a fixed seed."""
    return np.random.default_rng(12345)


@pytest.fixture
def make_d4rl_arrays() -> Callable[..., dict[str, np.ndarray]]:
    """Factory of synthetic D4RL-style flat datasets with many short episodes.

    ``make(n_episodes=30, obs_dim=4, act_dim=2, max_len=12, seed=0, trailing=True)`` returns a dict with
    ``observations (N, obs_dim)``, ``next_observations``, ``actions (N, act_dim)`` in [-1, 1],
    ``rewards (N,)`` float32, ``terminals``/``timeouts (N,)`` bool. Episodes have random lengths in
    ``[1, max_len]`` and end by termination or by timeout at random; with ``trailing=True`` the last
    episode is left unfinished (neither flag on its last step). Column 0 of ``observations`` is the
    global step index, which lets tests identify sampled steps.
    """

    def make(
        n_episodes: int = 30,
        obs_dim: int = 4,
        act_dim: int = 2,
        max_len: int = 12,
        seed: int = 0,
        trailing: bool = True,
    ) -> dict[str, np.ndarray]:
        gen = np.random.default_rng(seed)
        lengths = gen.integers(1, max_len + 1, size=n_episodes)
        n = int(lengths.sum())
        observations = gen.normal(size=(n, obs_dim)).astype(np.float32)
        observations[:, 0] = np.arange(n, dtype=np.float32)
        ends = np.cumsum(lengths) - 1
        terminated = gen.random(n_episodes) < 0.5
        terminals = np.zeros(n, dtype=bool)
        timeouts = np.zeros(n, dtype=bool)
        terminals[ends[terminated]] = True
        timeouts[ends[~terminated]] = True
        if trailing:
            terminals[-1] = timeouts[-1] = False
        return {
            "observations": observations,
            "next_observations": gen.normal(size=(n, obs_dim)).astype(np.float32),
            "actions": gen.uniform(-1, 1, size=(n, act_dim)).astype(np.float32),
            "rewards": gen.normal(1.0, 2.0, size=n).astype(np.float32),
            "terminals": terminals,
            "timeouts": timeouts,
        }

    return make
