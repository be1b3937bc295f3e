"""Acting behaves as training assumes: predict's context against the training windows, asymmetric
action bounds, reward feedback inside a user's wrapper chain, explicit devices.

Tiny random data and tiny models; every check compares with a computation written out here.
"""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnvWrapper, VecNormalize

from sb3_drdt3 import DRDT3, DT3, VecRewardFeedback
from sb3_drdt3.data import TrajectoryBuffer

th.set_num_threads(1)
TINY = dict(embed_dim=16, n_heads=2, dropout=0.0)
K = 4
OBS_SPACE = spaces.Box(-5.0, 5.0, (3,), np.float32)
# Asymmetric bounds (low != -high) in both dimensions.
ACT_SPACE = spaces.Box(np.array([-2.0, 0.5], np.float32), np.array([1.0, 3.0], np.float32), dtype=np.float32)


class RandomEnv(gym.Env):
    """Gaussian observations, reward -|a_0|, episodes of ``ep_len`` steps."""

    observation_space = OBS_SPACE
    action_space = ACT_SPACE

    def __init__(self, ep_len: int = 8) -> None:
        self.ep_len, self._t = ep_len, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._t = 0
        return self.np_random.normal(size=3).astype(np.float32), {}

    def step(self, action):
        self._t += 1
        obs = self.np_random.normal(size=3).astype(np.float32)
        return obs, -abs(float(np.asarray(action).reshape(-1)[0])), False, self._t >= self.ep_len, {}


def random_episodes(n: int = 20, length: int = 8, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    return [
        dict(
            observations=rng.normal(size=(length, 3)).astype(np.float32),
            actions=rng.uniform(ACT_SPACE.low, ACT_SPACE.high, (length, 2)).astype(np.float32),
            rewards=rng.normal(size=length).astype(np.float32),
        )
        for _ in range(n)
    ]


def make(cls=DRDT3, env=None, **kwargs) -> DRDT3:
    defaults = dict(batch_size=16, context_len=K, warmup_steps=1, learning_rate=1e-3, seed=0, return_scale=10.0)
    model = cls("MlpSeqPolicy", env or RandomEnv(), dataset=random_episodes(), policy_kwargs=TINY,
                **{**defaults, **kwargs})
    model.learn(2)
    return model


def randomise_weights(model, seed: int = 0) -> None:
    """Linear and Embedding weights ~ N(0, 1 / fan_in), so that every context entry moves the action."""
    gen = th.Generator().manual_seed(seed)
    with th.no_grad():
        for module in model.policy.modules():
            if isinstance(module, (th.nn.Linear, th.nn.Embedding)):
                module.weight.copy_(th.randn(module.weight.shape, generator=gen) / math.sqrt(module.weight.shape[1]))


def scale(actions: np.ndarray) -> np.ndarray:
    """Env bounds -> [-1, 1]: low -> -1, high -> +1, linear."""
    return 2.0 * (actions - ACT_SPACE.low) / (ACT_SPACE.high - ACT_SPACE.low) - 1.0


class FixedStarts:
    """A stand-in for the sampler's generator that draws the given window starts."""

    def __init__(self, starts: list[int]) -> None:
        self.starts = np.asarray(starts)

    def integers(self, low, high, size):
        assert size == len(self.starts) and np.all((low <= self.starts) & (self.starts < high))
        return self.starts.copy()


# ---------------------------------------------------------------------------------------------
def test_predict_context_is_the_training_window_of_the_same_episode():
    """Over an episode longer than K, the context predict builds at every step (rolling window,
    left padding, timesteps, return-to-go, previous actions) is the window TrajectoryBuffer.sample
    gives for the same steps of the same episode, and the network acting on that training window
    takes the action predict took (the newest action slot, a placeholder at acting time, is unused)."""
    model = make()
    randomise_weights(model)
    target = model.target_return
    rng = np.random.default_rng(1)
    n_steps = 9
    obs = rng.normal(size=(n_steps, 3)).astype(np.float32)
    rewards = rng.normal(size=n_steps)
    contexts, actions, scaled_taken = [], [], []
    state, start, previous = None, np.array([True]), np.zeros(1)
    for t in range(n_steps):
        action, state = model.predict(obs[t][None], state, start, deterministic=True, rewards=previous)
        contexts.append([np.array(x, copy=True) for x in state])
        actions.append(action[0])
        scaled_taken.append(state.actions[0, -1].copy())
        start, previous = np.array([False]), np.array([rewards[t]])
    actions = np.array(actions, dtype=np.float32)

    def episode(length: int) -> dict:
        # The dataset episode's last reward makes its return the target, so that the dataset's
        # return-to-go (a suffix sum) equals the target minus the rewards received, as when acting.
        rew = np.append(rewards[: length - 1], target - rewards[: length - 1].sum()).astype(np.float32)
        return dict(observations=obs[:length], actions=actions[:length], rewards=rew)

    # The whole episode, and its prefixes of 1..K-1 steps for the windows with padding.
    buffer = TrajectoryBuffer.from_episodes(
        [episode(n_steps), *(episode(n) for n in range(1, K))], OBS_SPACE, ACT_SPACE
    )
    starts = [
        int(buffer.episode_starts[0]) + t - K + 1 if t >= K - 1 else int(buffer.episode_starts[1 + t])
        for t in range(n_steps)
    ]
    batch = buffer.sample(n_steps, K, rng=FixedStarts(starts))
    states, scaled_prev, rtg, timesteps, lengths = (np.stack([c[i][0] for c in contexts]) for i in range(5))
    mask = np.arange(K)[None, :] >= (K - lengths)[:, None]
    np.testing.assert_array_equal(batch.mask, mask)
    np.testing.assert_array_equal(lengths, np.minimum(np.arange(1, n_steps + 1), K))
    np.testing.assert_array_equal(batch.states, states)
    np.testing.assert_array_equal(batch.timesteps, timesteps)
    np.testing.assert_allclose(batch.returns_to_go, rtg, rtol=0, atol=1e-5)
    # Previous actions: the context keeps them in [-1, 1]; the dataset holds them in the env's bounds.
    real = mask[:, :-1]
    np.testing.assert_allclose(scale(batch.actions)[:, :-1][real], scaled_prev[:, :-1][real], rtol=0, atol=1e-5)
    assert np.all(scaled_prev[~mask] == 0) and np.all(batch.actions[~mask] == 0)  # padding
    policy = model.policy
    policy.set_training_mode(False)
    inputs = (batch.states, scale(batch.actions).astype(np.float32), batch.returns_to_go, batch.timesteps, batch.mask)
    with th.no_grad():
        acted = policy.act(*(th.as_tensor(x) for x in inputs), deterministic=True).numpy()
    np.testing.assert_allclose(acted, np.array(scaled_taken), rtol=0, atol=1e-5)


def test_asymmetric_action_bounds_round_trip():
    """Training scales actions with the policy's own function, predict unscales with SB3's: both are
    the linear map low <-> -1, high <-> +1 on a Box with low != -high, and they invert each other."""
    model = make()
    policy = model.policy
    env_actions = np.array([ACT_SPACE.low, ACT_SPACE.high, [0.0, 1.0], [-0.5, 2.5]], np.float32)
    scaled = policy.scale_actions(th.as_tensor(env_actions)).numpy()
    np.testing.assert_allclose(scaled, scale(env_actions), rtol=0, atol=1e-6)
    np.testing.assert_allclose(scaled[:2], [[-1.0, -1.0], [1.0, 1.0]], atol=1e-6)
    np.testing.assert_allclose(policy.unscale_action(scaled), env_actions, rtol=0, atol=1e-6)
    np.testing.assert_allclose(policy.unscale_actions(th.as_tensor(scaled)).numpy(), env_actions, atol=1e-6)
    # End to end: predict returns the network's [-1, 1] output mapped to the bounds by hand.
    randomise_weights(model)
    obs = np.array([[0.3, -1.0, 2.0]], np.float32)
    action, state = model.predict(obs, None, np.array([True]), deterministic=True)
    network = state.actions[0, -1]
    expected = ACT_SPACE.low + 0.5 * (np.clip(network, -1, 1) + 1.0) * (ACT_SPACE.high - ACT_SPACE.low)
    np.testing.assert_allclose(action[0], expected, rtol=0, atol=1e-6)
    assert np.all(action >= ACT_SPACE.low) and np.all(action <= ACT_SPACE.high)


def test_a_constant_dataset_action_is_reproduced_within_asymmetric_bounds():
    """DT3 trained on data whose every action is the same point of an asymmetric Box acts (close to)
    that point: training's scaling and predict's unscaling agree."""
    rng = np.random.default_rng(0)
    constant = np.array([-1.5, 2.6], np.float32)  # neither the centre nor symmetric
    episodes = [
        dict(observations=rng.normal(size=(8, 3)).astype(np.float32), actions=np.tile(constant, (8, 1)),
             rewards=rng.normal(size=8).astype(np.float32))
        for _ in range(10)
    ]
    model = DT3("MlpSeqPolicy", RandomEnv(), dataset=episodes, batch_size=32, context_len=K, warmup_steps=1,
                learning_rate=3e-3, seed=0, return_scale=10.0, policy_kwargs=TINY)
    model.learn(150)
    obs = rng.normal(size=(5, 3)).astype(np.float32)
    action, _ = model.predict(obs, None, np.ones(5, bool), deterministic=True)
    np.testing.assert_allclose(action, np.tile(constant, (5, 1)), rtol=0, atol=0.05)


class CopyObservations(VecEnvWrapper):
    """A user's wrapper that returns new observation arrays (as VecNormalize, frame stacking... do)."""

    def reset(self):
        return np.array(self.venv.reset())

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        return np.array(obs), rewards, dones, infos


@pytest.mark.parametrize("outer", ["copy", "vecnormalize", "vecnormalize_alone"])
def test_reward_feedback_inside_a_users_wrapper_chain(outer):
    """VecRewardFeedback not outermost: the wrappers on top drop its tag. wrap_env adds one more on
    the outside that passes on the inner one's rewards (the env's rewards, not VecNormalize's scaled
    ones), so predict works and acts exactly as a hand loop on the raw env that feeds the raw rewards.
    A VecNormalize without an inner VecRewardFeedback: the tags carry its original rewards."""
    model = make()
    randomise_weights(model)
    n_steps, seed = 20, 5
    base = DummyVecEnv([lambda: RandomEnv(ep_len=6)])
    if outer == "vecnormalize_alone":
        chain = VecNormalize(base, norm_obs=False, norm_reward=True)
    else:
        inner = VecRewardFeedback(base)
        chain = CopyObservations(inner) if outer == "copy" else VecNormalize(inner, norm_obs=False, norm_reward=True)
    chain.seed(seed)
    action, state = model.predict(chain.reset(), None, np.array([True]))
    obs, *_ = chain.step(action)
    with pytest.raises(RuntimeError, match="wrap_env"):  # untagged: predict cannot continue the episode
        model.predict(obs, state, np.array([False]))
    venv = model.wrap_env(chain)
    assert isinstance(venv, VecRewardFeedback) and venv.venv is chain and model.wrap_env(venv) is venv
    venv.seed(seed)
    obs = venv.reset()
    state, start, taken, scaled_rewards = None, np.array([True]), [], []
    for _ in range(n_steps):
        action, state = model.predict(obs, state, start, deterministic=True)  # rewards from the tag
        taken.append(action[0])
        obs, reward, done, _ = venv.step(action)
        scaled_rewards.append(reward[0])
        start = done
    env = RandomEnv(ep_len=6)
    obs, _ = env.reset(seed=seed)
    state, start, previous, by_hand, raw_rewards = None, np.array([True]), np.zeros(1), [], []
    for _ in range(n_steps):
        action, state = model.predict(obs[None], state, start, deterministic=True, rewards=previous)
        by_hand.append(action[0])
        obs, reward, terminated, truncated, _ = env.step(action[0])
        raw_rewards.append(reward)
        previous, start = np.array([reward]), np.array([terminated or truncated])
        if terminated or truncated:
            obs, _ = env.reset()
    np.testing.assert_allclose(taken, by_hand, rtol=0, atol=1e-6)
    if outer != "copy":  # the chain's rewards were not the raw ones the context used
        assert not np.allclose(scaled_rewards, raw_rewards)


def test_a_vecnormalize_that_normalises_observations_gets_a_warning():
    model = make()
    with pytest.warns(UserWarning, match="norm_obs=True"):
        model.wrap_env(VecNormalize(DummyVecEnv([RandomEnv]), norm_obs=True, norm_reward=False))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model.wrap_env(VecNormalize(DummyVecEnv([RandomEnv]), norm_obs=False, norm_reward=True))


def test_explicit_cpu_device_and_load_on_a_device(tmp_path):
    model = make(device="cpu")
    assert model.device == th.device("cpu")
    assert all(p.device.type == "cpu" for p in model.policy.parameters())
    assert all(b.device.type == "cpu" for b in model.policy.buffers())
    obs = np.array([[0.1, 0.2, 0.3]], np.float32)
    before = model.predict(obs, None, np.array([True]), deterministic=True)[0]
    model.save(tmp_path / "m")
    for device in ("cpu", th.device("cpu")):
        loaded = DRDT3.load(tmp_path / "m", device=device)
        assert loaded.device == th.device("cpu") and next(loaded.policy.parameters()).device.type == "cpu"
        np.testing.assert_array_equal(loaded.predict(obs, None, np.array([True]), deterministic=True)[0], before)
