"""Toy environments, episodes and models shared by the tests (as SB3 ships ``common/envs``).

``ToyEnv``: observations in [-1, 1]^3, actions in the asymmetric box [-2, 1] x [0, 3], 8-step
episodes, reward ``-|a|_1``; ``ToyDictEnv`` the same with Dict observations. ``toy_episodes`` are
random episodes of those spaces; ``tiny_model`` a DRDT3 trained 3 steps on them.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_drdt3 import DRDT3

TINY = dict(embed_dim=16, n_heads=1, dropout=0.0)
EP_LEN = 8
LOW, HIGH = np.array([-2.0, 0.0], np.float32), np.array([1.0, 3.0], np.float32)


class ToyEnv(gym.Env):
    """Observations in [-1, 1]^3, actions in the asymmetric box [-2, 1] x [0, 3]; 8-step episodes."""

    observation_space = spaces.Box(-1.0, 1.0, (3,), np.float32)
    action_space = spaces.Box(LOW, HIGH, dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._t = 0
        return self.np_random.uniform(-1, 1, 3).astype(np.float32), {}

    def step(self, action):
        self._t += 1
        obs = self.np_random.uniform(-1, 1, 3).astype(np.float32)
        return obs, float(-np.abs(action).sum()), False, self._t >= EP_LEN, {}


class ToyDictEnv(ToyEnv):
    """The same task with Dict observations ``observation (2,)``, ``desired_goal (1,)``."""

    observation_space = spaces.Dict(
        {"observation": spaces.Box(-1.0, 1.0, (2,), np.float32), "desired_goal": spaces.Box(-1.0, 1.0, (1,), np.float32)}
    )

    @staticmethod
    def _split(obs: np.ndarray) -> dict[str, np.ndarray]:
        return {"observation": obs[:2], "desired_goal": obs[2:]}

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        return self._split(obs), info

    def step(self, action):
        obs, *rest = super().step(action)
        return (self._split(obs), *rest)


def toy_episodes(n: int = 12, dict_obs: bool = False, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(n):
        obs = rng.uniform(-1, 1, (EP_LEN + 1, 3)).astype(np.float32)
        observations = {"observation": obs[:, :2], "desired_goal": obs[:, 2:]} if dict_obs else obs
        episodes.append(
            dict(
                observations=observations,
                actions=rng.uniform(LOW, HIGH, (EP_LEN, 2)).astype(np.float32),
                rewards=rng.normal(size=EP_LEN),
                truncations=np.eye(EP_LEN, dtype=bool)[-1],
            )
        )
    return episodes


def tiny_model(env: gym.Env | None = None, dict_obs: bool = False, context_len: int = 3, **kwargs) -> DRDT3:
    env = env if env is not None else (ToyDictEnv() if dict_obs else ToyEnv())
    policy_kwargs = {**TINY, **kwargs.pop("policy_kwargs", {})}
    model = DRDT3(
        "MlpSeqPolicy", env, dataset=toy_episodes(dict_obs=dict_obs), batch_size=8, context_len=context_len,
        warmup_steps=1, seed=0, return_scale=10.0, policy_kwargs=policy_kwargs, **kwargs,
    )
    model.learn(3, log_interval=None)
    return model
