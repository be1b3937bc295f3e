"""Reward feedback for return-conditioned policies.

A Decision-Transformer-style policy conditions on the return-to-go ``g_t = g_{t-1} - r_{t-1}``, so it
must know the reward of the previous step. SB3's ``predict(observation, state, episode_start)`` never
receives rewards, so :class:`VecRewardFeedback` attaches them to the observations it returns: the
observation batch is a :class:`RewardTaggedArray` (a plain ``np.ndarray`` view) or a
:class:`RewardTaggedDict` with an extra attribute ``prev_rewards`` of shape ``(n_envs,)``. The
policy reads that attribute; everything else sees an ordinary array or dict.

DRDT3 applies this wrapper itself (``_wrap_env``), to its own env and to the eval envs of
``EvalCallback``; use ``model.wrap_env(env)`` for an env you evaluate yourself.

The tag must reach the policy, so the wrapper that tags has to be the outermost one: a wrapper on top
that returns new observation arrays (``VecNormalize``, which copies them) drops it. The return-to-go
needs the env's own rewards, not rewards a wrapper in between has changed (``VecNormalize`` scales and
clips them), so the tags carry:

* the rewards of a ``VecRewardFeedback`` further in, when the chain holds one (``model.wrap_env``
  and DRDT3's own wrapping add one more on the outside, which passes the inner one's on);
* else, when the chain holds a ``VecNormalize``, the innermost one's original (unnormalised) rewards;
* else the rewards the wrapped env returns.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecNormalize
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn


class RewardTaggedArray(np.ndarray):
    """An observation batch ``(n_envs, *obs_shape)`` carrying ``prev_rewards`` ``(n_envs,)``."""

    prev_rewards: np.ndarray | None

    def __array_finalize__(self, obj: Any) -> None:
        # Slices and copies made by numpy do not inherit the tag: only the wrapper sets it.
        self.prev_rewards = None


class RewardTaggedDict(dict):
    """A dict observation batch carrying ``prev_rewards`` ``(n_envs,)``."""

    prev_rewards: np.ndarray | None = None


def tag_observation(obs: VecEnvObs, rewards: np.ndarray) -> VecEnvObs:
    """Return ``obs`` with ``prev_rewards`` attached (no copy of the data)."""
    if isinstance(obs, dict):
        tagged: Any = RewardTaggedDict(obs)
    elif isinstance(obs, np.ndarray):
        tagged = obs.view(RewardTaggedArray)
    else:
        raise TypeError(f"Reward feedback supports array and dict observations, got {type(obs).__name__}.")
    tagged.prev_rewards = np.asarray(rewards, dtype=np.float64).copy()
    return tagged


def get_prev_rewards(obs: Any) -> np.ndarray | None:
    """The rewards attached by :class:`VecRewardFeedback`, or ``None`` for an untagged observation."""
    return getattr(obs, "prev_rewards", None)


def innermost_vec_normalize(venv: VecEnv) -> VecNormalize | None:
    """The innermost :class:`~stable_baselines3.common.vec_env.VecNormalize` of ``venv``'s wrapper chain, or None."""
    found = None
    while isinstance(venv, VecEnvWrapper):
        if isinstance(venv, VecNormalize):
            found = venv
        venv = venv.venv
    return found


def inner_reward_feedback(venv: VecEnv) -> VecRewardFeedback | None:
    """The outermost :class:`VecRewardFeedback` in ``venv``'s wrapper chain (``venv`` itself included), or None."""
    while isinstance(venv, VecEnvWrapper):
        if isinstance(venv, VecRewardFeedback):
            return venv
        venv = venv.venv
    return None


class VecRewardFeedback(VecEnvWrapper):
    """Attach the reward of the last step to every observation batch (see the module docstring).

    After ``reset()`` the rewards are zeros (no step was taken); after ``step()`` they are the rewards
    of that step. For envs whose episode just ended the observation is already the reset
    observation, and ``episode_start`` tells the policy to ignore the reward.

    :param venv: the vectorised env to wrap. This wrapper must be the outermost one (a wrapper applied
        on top of it may return untagged observations). If ``venv`` already holds a
        ``VecRewardFeedback`` further in, the tags carry that wrapper's rewards (the rewards before
        any wrapper in between changed them); else, if it holds a ``VecNormalize``, the innermost
        one's original rewards; else the rewards ``venv`` returns.
    """

    def __init__(self, venv: VecEnv) -> None:
        super().__init__(venv)
        self._source = inner_reward_feedback(venv)
        self._normalizer = None if self._source is not None else innermost_vec_normalize(venv)
        self.last_rewards = np.zeros(self.num_envs)

    def reset(self) -> VecEnvObs:
        obs = self.venv.reset()
        self.last_rewards = np.zeros(self.num_envs)
        return tag_observation(obs, self.last_rewards)

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        if self._source is not None:
            source = self._source.last_rewards
        elif self._normalizer is not None:
            source = self._normalizer.get_original_reward()
        else:
            source = rewards
        self.last_rewards = np.asarray(source, dtype=np.float64).copy()
        return tag_observation(obs, self.last_rewards), rewards, dones, infos
