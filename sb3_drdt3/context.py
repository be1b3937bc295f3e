"""The rolling K-step context of the sequence policies: numpy only (no torch, no SB3, no gymnasium).

One home for the context rule that :class:`sb3_drdt3.policies.SeqPolicy` (torch) and
:class:`sb3_drdt3.export.OnnxSeqPolicy` (onnxruntime) both follow, so that either accepts the
other's context. Windows are left-padded like the training windows: the real steps of row ``b``
occupy the last ``lengths[b]`` of its K slots, the newest step is at position K-1.

Each step (:func:`advance_context`) shifts every window left by one slot and writes the new step
into the last one. A row that starts an episode (``episode_start``, or a row that has seen no step
yet) forgets everything before the new step and starts at the target return and timestep 0; a
continuing row's return-to-go drops by the previous step's reward and its timestep grows by one.

Like ``sb3_drdt3/export/_runtime.py``, this file imports nothing from the rest of the package, so
the two can be copied together onto a machine without torch (see the runtime's docstring).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

#: ``check_rewards(rewards, fresh, last_rtg) -> next_rtg``: checks the previous rewards ``(n_envs,)``
#: (never ``None``; ignored in ``fresh`` rows) and returns ``last_rtg - rewards`` as float64, or raises.
RewardCheck = Callable[[Any, np.ndarray, np.ndarray], np.ndarray]

#: The error of :func:`advance_context` when a continuing row gets no reward (the ONNX runtime's wording).
MISSING_REWARDS = (
    "The policy needs the previous step's reward to update the return-to-go, but none was "
    "given: pass `rewards=` (the rewards returned with this observation) to predict, or "
    "wrap a VecEnv with sb3_drdt3.wrappers.VecRewardFeedback."
)


class SeqContext(NamedTuple):
    """The rolling K-step context of ``n_envs`` episodes, left-padded like the training windows.

    Real steps occupy the last ``lengths[b]`` of the K slots of row ``b``; the newest step is at
    position K-1. All arrays are numpy, so SB3's evaluation loops can pass them back verbatim.
    """

    states: np.ndarray  # (n_envs, K, obs_dim) float32 raw (flattened) observations
    actions: np.ndarray  # (n_envs, K, act_dim) float32 actions taken, scaled to [-1, 1]
    returns_to_go: np.ndarray  # (n_envs, K) float32 raw (unscaled) returns-to-go
    timesteps: np.ndarray  # (n_envs, K) int64 step index within the episode
    lengths: np.ndarray  # (n_envs,) int64 number of real steps in the window (0 = no step yet)


def initial_context(n_envs: int, context_len: int, obs_dim: int, act_dim: int) -> SeqContext:
    """An empty context for ``n_envs`` episodes (no step seen yet) of K = ``context_len`` slots."""
    k = context_len
    return SeqContext(
        states=np.zeros((n_envs, k, obs_dim), dtype=np.float32),
        actions=np.zeros((n_envs, k, act_dim), dtype=np.float32),
        returns_to_go=np.zeros((n_envs, k), dtype=np.float32),
        timesteps=np.zeros((n_envs, k), dtype=np.int64),
        lengths=np.zeros(n_envs, dtype=np.int64),
    )


def window_mask(lengths: np.ndarray, context_len: int) -> np.ndarray:
    """``(n, K)`` bool, True on the real steps of left-padded windows holding ``lengths`` ``(n,)`` steps."""
    k = context_len
    return np.arange(k)[None, :] >= (k - np.asarray(lengths))[:, None]


def next_returns_to_go(rewards: Any, fresh: np.ndarray, last_rtg: np.ndarray) -> np.ndarray:
    """The default :data:`RewardCheck` (the ONNX runtime's): one finite reward per env.

    :raises ValueError: a wrong number of rewards, or a non-finite reward in a continuing row.
    """
    rewards = np.asarray(rewards, dtype=np.float64).reshape(-1)
    if rewards.shape[0] != len(fresh):
        raise ValueError(f"rewards has {rewards.shape[0]} entries for {len(fresh)} envs: pass one per env.")
    rewards = np.where(fresh, 0.0, rewards)  # a fresh row ignores its reward
    bad = np.flatnonzero(~np.isfinite(rewards))
    if bad.size:
        raise ValueError(f"A non-finite reward (envs {bad.tolist()}) would make the return-to-go non-finite.")
    return last_rtg - rewards


def advance_context(
    context: SeqContext,
    observations: np.ndarray,
    episode_start: np.ndarray,
    rewards: Any,
    target_return: float,
    *,
    check_rewards: RewardCheck = next_returns_to_go,
    missing_rewards: str = MISSING_REWARDS,
) -> SeqContext:
    """Append the new step to every row, resetting rows where ``episode_start`` is True.

    :param context: the context of ``n_envs`` rows (K is its window length); it is not modified.
    :param observations: ``(n_envs, obs_dim)`` flattened raw observations.
    :param episode_start: ``(n_envs,)`` bool.
    :param rewards: ``(n_envs,)`` rewards of the previous step (needed for continuing rows; the
        rewards of rows that start an episode are ignored), or ``None`` when every row starts one.
    :param target_return: the return-to-go a fresh row starts from.
    :param check_rewards: checks ``rewards`` and computes the continuing rows' return-to-go
        (:func:`next_returns_to_go` by default; the torch policy passes its stricter check).
    :param missing_rewards: the ``RuntimeError``'s message when ``rewards`` is ``None`` but a row continues.
    :return: the new context; the newest action slot holds a zero placeholder.
    """
    fresh = episode_start | (context.lengths == 0)
    if rewards is None:
        if not np.all(fresh):
            raise RuntimeError(missing_rewards)
        rewards = np.zeros(len(fresh))
    last_rtg = context.returns_to_go[:, -1].astype(np.float64)
    next_rtg = check_rewards(rewards, fresh, last_rtg)
    # Shift every window left by one and write the new step into the last slot (all four are set below).
    states, actions, rtg, timesteps = (_shifted_left(x) for x in context[:4])
    lengths = np.minimum(context.lengths + 1, context.states.shape[1])

    rtg[:, -1] = np.where(fresh, target_return, next_rtg)
    timesteps[:, -1] = np.where(fresh, 0, context.timesteps[:, -1] + 1)
    states[:, -1] = observations
    actions[:, -1] = 0.0
    if np.any(fresh):
        # A fresh row forgets everything before the new step.
        old = ~fresh
        states[fresh, :-1] = 0.0
        actions[fresh, :-1] = 0.0
        rtg[fresh, :-1] = 0.0
        timesteps[fresh, :-1] = 0
        lengths = np.where(old, lengths, 1)
    return SeqContext(states, actions, rtg, timesteps, lengths)


def _shifted_left(window: np.ndarray) -> np.ndarray:
    """A new array with ``window``'s steps ``(n_envs, K, ...)`` moved one slot left; the last slot is
    left unset (``np.roll`` without its copies)."""
    out = np.empty_like(window)
    out[:, :-1] = window[:, 1:]
    return out
