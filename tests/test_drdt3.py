"""The DRDT3 algorithm against SB3's machinery and independent computations, on a toy task.

The toy task has a known best action a*(s) = 0.8 * s[0]: reward 1 - |a - a*(s)| per step, 10
steps an episode. Half the dataset's episodes act (nearly) optimally, half at random, so a
return-conditioned policy asked for the best return must recover a*.
"""

from __future__ import annotations

import inspect
import json
import math
import os
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    CheckpointCallback,
    EvalCallback,
    ProgressBarCallback,
    StopTrainingOnMaxEpisodes,
    StopTrainingOnNoModelImprovement,
)
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.utils import LinearSchedule
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_drdt3 import DRDT3, DT, DT3, VecRewardFeedback
from sb3_drdt3.data import DatasetError
from sb3_drdt3.nn import AttentionMambaBlock, AttentionTTTBlock, GPTBlock, MambaLayer, TTTLinear
from sb3_drdt3.nn import diffusion as nn_diffusion

EP_LEN = 10
TINY = dict(embed_dim=32, n_heads=2, dropout=0.0)
th.set_num_threads(1)  # tiny models: threads only add overhead


def best_action(obs: np.ndarray) -> np.ndarray:
    return np.array([0.8 * obs[0]], dtype=np.float32)


class ToyTargetEnv(gym.Env):
    """Observations uniform in [-1, 1]^2; reward 1 - |a - 0.8 s_0|; truncated after ``ep_len`` (10) steps."""

    observation_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, ep_len: int = EP_LEN) -> None:
        self._obs = np.zeros(2, np.float32)
        self._t = 0
        self.ep_len = ep_len

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._t = 0
        self._obs = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return self._obs.copy(), {}

    def step(self, action):
        reward = 1.0 - float(np.abs(np.asarray(action).reshape(-1)[0] - best_action(self._obs)[0]))
        self._t += 1
        self._obs = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return self._obs.copy(), reward, False, self._t >= self.ep_len, {}


def toy_episodes(n_episodes: int = 80, seed: int = 0) -> list[dict]:
    """Roll out half optimal (small noise), half uniform-random episodes in the toy env."""
    rng = np.random.default_rng(seed)
    env = ToyTargetEnv()
    episodes = []
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed + i)
        observations, actions, rewards = [obs], [], []
        for _ in range(EP_LEN):
            if i % 2 == 0:
                act = np.clip(best_action(obs) + rng.normal(0, 0.05, 1), -1, 1).astype(np.float32)
            else:
                act = rng.uniform(-1, 1, 1).astype(np.float32)
            obs, rew, term, trunc, _ = env.step(act)
            observations.append(obs)
            actions.append(act)
            rewards.append(rew)
        episodes.append(
            dict(
                observations=np.array(observations),
                actions=np.array(actions),
                rewards=np.array(rewards),
                terminations=np.zeros(EP_LEN, bool),
                truncations=np.eye(EP_LEN, dtype=bool)[-1],
            )
        )
    return episodes


@pytest.fixture(scope="module")
def episodes() -> list[dict]:
    return toy_episodes()


def make_model(episodes, cls=DRDT3, n_envs: int = 1, env=None, **kwargs) -> DRDT3:
    if env is None:
        env = DummyVecEnv([ToyTargetEnv] * n_envs) if n_envs > 1 else ToyTargetEnv()
    policy_kwargs = {**TINY, **kwargs.pop("policy_kwargs", {})}
    defaults = dict(batch_size=64, context_len=4, warmup_steps=10, learning_rate=1e-3, seed=0, return_scale=10.0)
    defaults.update(kwargs)
    return cls("MlpSeqPolicy", env, dataset=episodes, policy_kwargs=policy_kwargs, **defaults)


def rollout_actions(model, n_steps: int = 25, seed: int = 3) -> np.ndarray:
    """Deterministic actions along one fixed observation/reward sequence (episode restarts at 10)."""
    env = ToyTargetEnv()
    obs, _ = env.reset(seed=seed)
    state, start, reward, out = None, np.array([True]), np.zeros(1), []
    for _ in range(n_steps):
        action, state = model.predict(obs[None], state, start, deterministic=True, rewards=reward)
        out.append(action[0])
        obs, r, term, trunc, _ = env.step(action[0])
        reward, start = np.array([r]), np.array([term or trunc])
        if term or trunc:
            obs, _ = env.reset()
    return np.array(out)


def zip_data(path) -> dict:
    """The ``data`` entry of an SB3 zip: the saved attributes (JSON, pickled objects base64-encoded)."""
    with zipfile.ZipFile(path) as archive:
        assert "policy.optimizer.pth" in archive.namelist()
        return json.loads(archive.read("data"))


def flat_params(model) -> th.Tensor:
    return th.cat([p.detach().flatten() for p in model.policy.parameters()])


def randomise_weights(model, seed: int = 0) -> None:
    """Every Linear and Embedding weight ~ N(0, 1 / fan_in): a network whose action depends visibly on
    every input of the context (a few training steps leave the return and the history almost unused,
    and the refiner's zero-initialised output layers ignore the coarse action), for tests of the
    context plumbing."""
    gen = th.Generator().manual_seed(seed)
    with th.no_grad():
        for module in model.policy.modules():
            if isinstance(module, (th.nn.Linear, th.nn.Embedding)):
                weight = module.weight
                weight.copy_(th.randn(weight.shape, generator=gen) / math.sqrt(weight.shape[1]))


# ---------------------------------------------------------------------------------------------
def test_loss_decreases(episodes, tmp_path):
    model = make_model(episodes)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(200, log_interval=20)
    import pandas as pd

    log = pd.read_csv(tmp_path / "progress.csv")
    for key in ("train/loss", "train/diffusion_loss", "train/dt3_loss", "train/learning_rate", "train/grad_norm"):
        assert key in log.columns, key
    loss = log["train/loss"].to_numpy()
    assert loss[-3:].mean() < 0.7 * loss[:2].mean()


def test_recovers_best_action_when_asked_for_the_best_return(episodes):
    model = make_model(episodes, target_return=float(EP_LEN))
    model.learn(600)
    env = ToyTargetEnv()
    errors_best, errors_low = [], []
    for seed in range(5):
        obs, _ = env.reset(seed=100 + seed)
        state, start, reward = None, np.array([True]), np.zeros(1)
        for _ in range(EP_LEN):
            action, state = model.predict(obs[None], state, start, deterministic=True, rewards=reward)
            errors_best.append(abs(action[0, 0] - best_action(obs)[0]))
            obs, r, *_ = env.step(action[0])
            reward, start = np.array([r]), np.array([False])
    # Random actions are off by ~0.6 on average; the data's optimal half by ~0.04.
    assert np.mean(errors_best) < 0.15, np.mean(errors_best)
    # Asking for a low return must give a different (worse) behaviour: return conditioning works.
    model.set_target_return(4.0)
    for seed in range(3):
        obs, _ = env.reset(seed=200 + seed)
        action, _ = model.predict(obs[None], None, np.array([True]), deterministic=True)
        errors_low.append(abs(action[0, 0] - best_action(obs)[0]))
    assert np.mean(errors_low) > np.mean(errors_best)


def test_evaluate_policy_matches_a_hand_written_loop(episodes):
    model = make_model(episodes)
    model.learn(50)
    # SB3's evaluation on the model's own env ...
    mean, std = evaluate_policy(model, model.get_env(), n_eval_episodes=3)
    assert np.isfinite(mean) and std >= 0
    # ... and on a fresh wrapped env, against a loop that feeds the rewards by hand.
    venv = model.wrap_env(ToyTargetEnv())
    venv.seed(7)
    sb3_returns, _ = evaluate_policy(model, venv, n_eval_episodes=3, return_episode_rewards=True)
    env = ToyTargetEnv()
    obs, _ = env.reset(seed=7)
    manual = []
    for _ in range(3):
        state, start, reward, total, done = None, np.array([True]), np.zeros(1), 0.0, False
        while not done:
            action, state = model.predict(obs[None], state, start, deterministic=True, rewards=reward)
            obs, r, term, trunc, _ = env.step(action[0])
            total += r
            reward, start, done = np.array([r]), np.array([False]), term or trunc
        manual.append(total)
        obs, _ = env.reset()
    np.testing.assert_allclose(sb3_returns, manual, rtol=1e-5)


def hand_loop(model, env: gym.Env, seed: int, n_episodes: int) -> tuple[list[float], list[tuple]]:
    """``n_episodes`` consecutive episodes of one env (reset with ``seed`` once), rewards fed by hand:
    the returns, and the newest context entry (return-to-go, timestep, length) after every predict."""
    obs, _ = env.reset(seed=seed)
    returns, contexts = [], []
    for _ in range(n_episodes):
        state, start, reward, total, done = None, np.array([True]), np.zeros(1), 0.0, False
        while not done:
            action, state = model.predict(obs[None], state, start, deterministic=True, rewards=reward)
            contexts.append((float(state.returns_to_go[0, -1]), int(state.timesteps[0, -1]), int(state.lengths[0])))
            obs, r, term, trunc, _ = env.step(action[0])
            total += r
            reward, start, done = np.array([r]), np.array([False]), term or trunc
        returns.append(total)
        obs, _ = env.reset()
    return returns, contexts


def test_evaluate_policy_with_four_envs_of_different_episode_lengths(episodes):
    """Four envs whose episodes end at different steps (3, 5, 7, 10), so envs reset mid-batch while
    the others continue: each env's returns, and its context at every step, equal those of the same
    env run alone by hand."""
    lengths = (3, 5, 7, 10)
    venv = DummyVecEnv([lambda n=n: ToyTargetEnv(ep_len=n) for n in lengths])
    model = make_model(episodes, env=venv)
    model.learn(5)
    randomise_weights(model)
    assert model.get_env().num_envs == 4
    contexts: dict[int, list[tuple]] = {i: [] for i in range(4)}

    def record(local_vars, _globals):  # evaluate_policy calls it per env and step, while the env counts
        i, state = local_vars["i"], local_vars["states"]
        contexts[i].append((float(state.returns_to_go[i, -1]), int(state.timesteps[i, -1]), int(state.lengths[i])))

    model.get_env().seed(11)  # env i resets with seed 11 + i
    returns, ep_lengths = evaluate_policy(
        model, model.get_env(), n_eval_episodes=8, return_episode_rewards=True, callback=record
    )
    assert sorted(ep_lengths) == sorted(2 * lengths)
    for i, n in enumerate(lengths):  # the episode length tells which env an episode came from
        from_env = [r for r, length in zip(returns, ep_lengths) if length == n]
        alone, alone_contexts = hand_loop(model, ToyTargetEnv(ep_len=n), seed=11 + i, n_episodes=2)
        # (batched and one-row matmuls round differently on some CPUs, e.g. 1.03e-5 on a 10-step return on an
        # AMD EPYC; a bookkeeping error moves the return-to-go by a whole step's reward, order 0.1-1 here)
        np.testing.assert_allclose(from_env, alone, rtol=0, atol=1e-4, err_msg=f"env {i} ({n}-step episodes)")
        np.testing.assert_allclose(contexts[i], alone_contexts, rtol=0, atol=1e-4, err_msg=f"env {i} contexts")


def test_raw_env_without_reward_feedback_gives_a_clear_error(episodes):
    model = make_model(episodes)
    raw = DummyVecEnv([ToyTargetEnv])
    with pytest.raises(RuntimeError, match="wrap_env"):
        evaluate_policy(model, raw, n_eval_episodes=1)
    assert isinstance(model.wrap_env(raw), VecRewardFeedback)
    # wrapping is idempotent
    wrapped = model.wrap_env(raw)
    assert model.wrap_env(wrapped) is wrapped


def test_callbacks_eval_checkpoint_stop_custom_and_progress_bar(episodes, tmp_path):
    """EvalCallback (with a stop callback), CheckpointCallback, a custom callback and the progress bar
    together; best_model.zip holds the weights of the evaluation that evaluations.npz says was best.

    The eval env adds a bonus to every reward, set before each evaluation (0, +5, -5 at steps 20, 40,
    60), so the best evaluation is the middle one whatever the model does."""
    calls, snapshots, bonus = [], {}, {"per_step": 0.0}

    class BonusEnv(ToyTargetEnv):
        def step(self, action):
            obs, reward, terminated, truncated, info = super().step(action)
            return obs, reward + bonus["per_step"], terminated, truncated, info

    class CounterAndSnapshot(BaseCallback):  # runs before the EvalCallback of the same step
        def _on_step(self) -> bool:
            calls.append(self.num_timesteps)
            if self.num_timesteps % 20 == 0:
                snapshots[self.num_timesteps] = flat_params(self.model).clone()
                bonus["per_step"] = {20: 0.0, 40: 5.0, 60: -5.0}[self.num_timesteps]
            return True

    model = make_model(episodes)
    stop = StopTrainingOnNoModelImprovement(max_no_improvement_evals=100, min_evals=1)
    eval_cb = EvalCallback(
        BonusEnv(), eval_freq=20, n_eval_episodes=2, best_model_save_path=str(tmp_path / "best"),
        log_path=str(tmp_path / "eval"), callback_after_eval=stop, verbose=0,
    )
    ckpt = CheckpointCallback(save_freq=30, save_path=str(tmp_path / "ckpt"), name_prefix="drdt3")
    model.learn(60, callback=CallbackList([CounterAndSnapshot(), eval_cb, ckpt]), progress_bar=True)
    assert calls == list(range(1, 61))
    evaluations = np.load(tmp_path / "eval" / "evaluations.npz")
    assert list(evaluations["timesteps"]) == [20, 40, 60]
    best_step = int(evaluations["timesteps"][np.argmax(evaluations["results"].mean(axis=1))])
    assert best_step == 40
    assert sorted(os.listdir(tmp_path / "ckpt")) == ["drdt3_30_steps.zip", "drdt3_60_steps.zip"]
    best = DRDT3.load(tmp_path / "best" / "best_model.zip")
    th.testing.assert_close(flat_params(best), snapshots[best_step], rtol=0, atol=0)
    assert not th.equal(snapshots[20], snapshots[40]) and not th.equal(snapshots[60], snapshots[40])
    assert best.predict(np.zeros(2, np.float32))[0].shape == (1,)


def test_stop_training_callback_stops_early(episodes):
    class StopAt(BaseCallback):
        def _on_step(self) -> bool:
            return self.num_timesteps < 7

    model = make_model(episodes)
    model.learn(100, callback=StopAt())
    assert model.num_timesteps == 7


def test_save_load_round_trip_gives_identical_actions(episodes, tmp_path):
    model = make_model(episodes)
    model.learn(40)
    before = rollout_actions(model)
    model.save(tmp_path / "m")
    data = zip_data(tmp_path / "m.zip")
    # Neither the loaded buffer nor the episode list is in the zip (SB3 would pickle them into "data").
    assert "_buffer" not in data and "dataset" not in data
    # A dataset named by id or path is kept (to resume with the same data), still without its buffer.
    named = DRDT3("MlpSeqPolicy", ToyTargetEnv(), dataset="local/toy/any-v0", policy_kwargs=TINY)
    named._buffer = model._get_buffer()
    named.save(tmp_path / "named")
    data = zip_data(tmp_path / "named.zip")
    assert data["dataset"] == "local/toy/any-v0" and "_buffer" not in data
    loaded = DRDT3.load(tmp_path / "m")  # no env, no dataset
    np.testing.assert_array_equal(rollout_actions(loaded), before)
    assert loaded.target_return == model.target_return
    th.testing.assert_close(loaded.policy.obs_mean, model.policy.obs_mean)


@pytest.mark.parametrize("cls", [DT, DRDT3])
def test_predict_between_learn_calls_acts_on_the_current_weights(episodes, tmp_path, cls):
    """Acting, training on, acting again (what EvalCallback does): the second rollout is the trained
    model's, the same as a copy saved and loaded after training (which has never acted before)."""
    model = make_model(episodes, cls=cls)
    model.learn(20)
    first = rollout_actions(model)
    model.learn(40, reset_num_timesteps=False)
    model.save(tmp_path / "m")
    fresh = cls.load(tmp_path / "m")
    expected = rollout_actions(fresh)
    assert not np.allclose(first, expected)
    np.testing.assert_allclose(rollout_actions(model), expected, rtol=0, atol=1e-6)


def test_optimizer_kwargs_survive_the_policy_rebuild_and_the_zip(episodes, tmp_path):
    """The first learn() rebuilds the policy at the dataset's episode length (the toy env has no time
    limit, so the model guessed 1000): the asked optimizer settings are those of the rebuilt optimizer,
    of the saved kwargs and of a model rebuilt from them."""
    asked = dict(betas=(0.5, 0.6), eps=1e-3, fused=False)
    model = make_model(episodes, policy_kwargs=dict(optimizer_kwargs=asked))
    assert model.policy.max_timestep == 1000
    model.learn(2)
    assert model.policy.max_timestep == EP_LEN  # (rebuilt)
    group = model.policy.optimizer.param_groups[0]
    assert (tuple(group["betas"]), group["eps"], group["fused"]) == ((0.5, 0.6), 1e-3, False)
    model.save(tmp_path / "m")
    loaded = DRDT3.load(tmp_path / "m")
    assert loaded.policy_kwargs["optimizer_kwargs"]["eps"] == 1e-3
    rebuilt = DRDT3("MlpSeqPolicy", ToyTargetEnv(), policy_kwargs=loaded.policy_kwargs)
    group = rebuilt.policy.optimizer.param_groups[0]
    assert (tuple(group["betas"]), group["eps"], group["fused"]) == ((0.5, 0.6), 1e-3, False)


def test_set_random_seed_reseeds_training(episodes):
    """As with SB3's algorithms, ``set_random_seed(s)`` before ``learn`` fixes the training that follows
    (the window sampling and the noise seeds included), whatever the constructor's seed was."""

    def trained(later_seed: int) -> th.Tensor:
        model = make_model(episodes, seed=0, policy_kwargs=dict(dropout=0.1))
        model.set_random_seed(later_seed)
        model.learn(5)
        return flat_params(model)

    assert th.equal(trained(1), trained(1))
    assert not th.equal(trained(1), trained(2))


def test_set_parameters_into_a_fresh_model_before_learn(episodes):
    """Weights move into a model built with the same arguments before it has seen its data (its
    timestep table is still the guessed size): the model takes the weights' size and acts as the
    trained one; a policy compiled before the first learn() stays compiled through the rebuild."""
    trained = make_model(episodes)
    trained.learn(20)
    fresh = make_model(episodes)
    assert fresh.policy.max_timestep != trained.policy.max_timestep
    fresh.set_parameters(trained.get_parameters())
    np.testing.assert_array_equal(rollout_actions(fresh), rollout_actions(trained))
    fresh.learn(1)  # (its data now set up: no second rebuild drops the weights)
    assert fresh.policy.max_timestep == trained.policy.max_timestep
    compiled = make_model(episodes)
    compiled.policy.compile(dynamic=False)
    compiled.learn(1)  # rebuilds the policy at the dataset's episode length
    assert compiled.policy.max_timestep == EP_LEN
    assert getattr(compiled.policy, "_compiled_call_impl", None) is not None
    assert compiled.policy._compile_kwargs == {"dynamic": False}
    # Weights that do not fit (another width) leave the fresh model as it was.
    other, fresh = make_model(episodes, policy_kwargs=dict(embed_dim=16)), make_model(episodes)
    other.learn(1)
    before = fresh.policy
    with pytest.raises(RuntimeError, match="size mismatch"):
        fresh.set_parameters(other.get_parameters())
    assert fresh.policy is before and fresh.policy.max_timestep == fresh.policy_kwargs["max_timestep"] == 1000


@pytest.mark.parametrize("cls", [DRDT3, DT3, DT])
def test_tensorboard_runs_are_named_after_the_algorithm(episodes, tmp_path, cls):
    make_model(episodes, cls=cls, tensorboard_log=str(tmp_path)).learn(2)
    assert sorted(path.name for path in tmp_path.iterdir()) == [f"{cls.__name__}_1"]


class RecordLearningRate(BaseCallback):
    """The learning rate of every gradient step, by step number (1-based)."""

    def __init__(self) -> None:
        super().__init__()
        self.rates: dict[int, float] = {}

    def _on_step(self) -> bool:
        self.rates[self.num_timesteps] = float(self.locals["losses"]["learning_rate"])
        return True


def expected_rate(step: int, total: int, warmup: int, start: float = 1e-3, end: float = 1e-4) -> float:
    """Step ``step`` (1-based) of a call ending at ``total``: linear decay in SB3's progress remaining
    ``1 - (step - 1) / total`` (the steps done before it), times the linear warm-up ``step / warmup``."""
    progress = 1.0 - (step - 1) / total
    return (start + (1.0 - progress) * (end - start)) * min(1.0, step / warmup)


@pytest.mark.parametrize("cls", [DRDT3, DT])
def test_load_takes_the_policy_kwargs_the_model_was_built_with(episodes, tmp_path, cls):
    """As SB3's PPO.load(path, policy_kwargs=same) works: the sizes the data chose (the timestep table) and DT's
    GPT-2 default are not the user's to repeat; a dict that differs is still refused."""
    model = make_model(episodes, cls=cls)
    model.learn(2, log_interval=None)
    model.save(tmp_path / "m")
    loaded = cls.load(tmp_path / "m", policy_kwargs=dict(TINY))
    assert loaded.policy.max_timestep == model.policy.max_timestep
    with pytest.raises(ValueError, match="policy kwargs"):
        cls.load(tmp_path / "m", policy_kwargs={**TINY, "embed_dim": 2 * TINY["embed_dim"]})
    with pytest.raises(ValueError, match="policy kwargs"):  # (a size the user gives is compared, not filled in)
        cls.load(tmp_path / "m", policy_kwargs={**TINY, "max_timestep": model.policy.max_timestep + 1})


def test_resume_after_load_continues_exactly(episodes, tmp_path):
    """A 40-step run with a decaying learning rate and a 30-step warm-up, checkpointed at step 20;
    the checkpoint loaded and trained for the last 20 steps == the 40 steps straight (dropout and
    diffusion noise included), and the resumed steps use the straight run's learning rates."""
    kwargs = dict(policy_kwargs=dict(dropout=0.1), learning_rate=LinearSchedule(1e-3, 1e-4, 1.0), warmup_steps=30)
    straight = make_model(episodes, **kwargs)
    straight_rates = RecordLearningRate()
    checkpoint = CheckpointCallback(save_freq=20, save_path=str(tmp_path), name_prefix="run")
    straight.learn(40, callback=[straight_rates, checkpoint])
    resumed = DRDT3.load(tmp_path / "run_20_steps.zip", env=ToyTargetEnv(), dataset=episodes)
    assert resumed.num_timesteps == 20
    resumed_rates = RecordLearningRate()
    resumed.learn(20, reset_num_timesteps=False, callback=resumed_rates)
    assert resumed.num_timesteps == 40
    th.testing.assert_close(flat_params(resumed), flat_params(straight), rtol=0, atol=1e-6)
    expected = {n: expected_rate(n, 40, 30) for n in range(1, 41)}
    assert straight_rates.rates == pytest.approx(expected, rel=1e-9)
    assert resumed_rates.rates == pytest.approx({n: expected[n] for n in range(21, 41)}, rel=1e-9)


def test_learning_rate_schedule_over_two_learn_calls(episodes):
    """SB3's progress semantics: ``learn(20); learn(20, reset_num_timesteps=False)`` runs the schedule
    over the first call's 20 steps, then over steps 21-40 of 40, so it differs from ``learn(40)`` in
    the first 20 steps only; the warm-up counts gradient steps across both calls."""
    model = make_model(episodes, learning_rate=LinearSchedule(1e-3, 1e-4, 1.0), warmup_steps=30)
    rates = RecordLearningRate()
    model.learn(20, callback=rates)
    model.learn(20, reset_num_timesteps=False, callback=rates)
    expected = {n: expected_rate(n, 20 if n <= 20 else 40, 30) for n in range(1, 41)}
    assert rates.rates == pytest.approx(expected, rel=1e-9)
    # A new call with reset_num_timesteps=True restarts the schedule (not the warm-up, which is over).
    fresh = RecordLearningRate()
    model.learn(10, callback=fresh)
    assert fresh.rates == pytest.approx({n: expected_rate(n, 10, 1) for n in range(1, 11)}, rel=1e-9)


def test_learn_twice_continues(episodes):
    model = make_model(episodes)
    model.learn(10)
    model.learn(15, reset_num_timesteps=False)
    assert model.num_timesteps == 25 and model._n_updates == 25


def test_seeded_runs_are_reproducible(episodes):
    a, b = make_model(episodes, seed=3), make_model(episodes, seed=3)
    a.learn(30)
    b.learn(30)
    th.testing.assert_close(flat_params(a), flat_params(b), rtol=0, atol=0)
    c = make_model(episodes, seed=4)
    c.learn(30)
    assert not th.allclose(flat_params(a), flat_params(c))


def test_a_global_seed_makes_an_unseeded_model_reproducible(episodes):
    """SB3's habit: ``set_random_seed(s)`` (the global generators) before building a model with ``seed=None``
    fixes its training, as it does for SAC; the window sampling and noise seeds must not come from the OS."""
    from stable_baselines3.common.utils import set_random_seed

    def trained(global_seed: int) -> th.Tensor:
        set_random_seed(global_seed)
        model = make_model(episodes, seed=None, policy_kwargs=dict(dropout=0.1))
        model.learn(10)
        return flat_params(model)

    th.testing.assert_close(trained(5), trained(5), rtol=0, atol=0)
    assert not th.equal(trained(5), trained(6))


def test_learn_does_not_rewind_the_callers_global_generators(episodes):
    """The first learn() rebuilds the policy for the dataset's timestep table, seeding torch, numpy and
    ``random`` with the model's seed inside; the caller's draws after learn() go on from where they were."""
    import random

    model = make_model(episodes, seed=0)
    random.seed(123), np.random.seed(123), th.manual_seed(123)
    expected = (random.random(), np.random.rand(), th.rand(1).item())
    random.seed(123), np.random.seed(123), th.manual_seed(123)
    model.learn(2)
    assert (random.random(), np.random.rand(), th.rand(1).item()) == expected


def test_loading_takes_no_draw_from_the_global_generators(episodes, tmp_path):
    """``load`` of an unseeded model builds it and sets the saved generator: numpy's global stream is untouched
    (a seeded model's load seeds the global generators with its seed, as SB3's load does)."""
    make_model(episodes, seed=None).save(tmp_path / "m")
    np.random.seed(1)
    expected = np.random.rand()
    np.random.seed(1)
    DRDT3.load(tmp_path / "m", env=ToyTargetEnv())
    assert np.random.rand() == expected


def test_load_with_a_seed_restarts_the_training_stream(episodes, tmp_path):
    """``load(path)`` resumes the saved random stream exactly; ``load(path, seed=s)`` (rl-zoo's
    ``--trained-agent ... --seed s``) trains as seed ``s`` says: two seeds, two runs; one seed, one run."""
    make_model(episodes, policy_kwargs=dict(dropout=0.1)).learn(5)
    model = make_model(episodes, policy_kwargs=dict(dropout=0.1))
    model.learn(5)
    model.save(tmp_path / "m")

    def continued(**kwargs) -> th.Tensor:
        loaded = DRDT3.load(tmp_path / "m", env=ToyTargetEnv(), dataset=episodes, **kwargs)
        loaded.learn(5, reset_num_timesteps=False)
        return flat_params(loaded)

    model.learn(5, reset_num_timesteps=False)
    th.testing.assert_close(continued(), flat_params(model), rtol=0, atol=0)
    th.testing.assert_close(continued(seed=1), continued(seed=1), rtol=0, atol=0)
    assert not th.equal(continued(seed=1), continued(seed=2))


@pytest.mark.parametrize("name", ["refiner_type", "context_len", "n_diffusion_steps", "return_scale"])
def test_algorithm_arguments_in_policy_kwargs_are_refused(episodes, name):
    """The algorithm passes these to the policy itself: in policy_kwargs too they would clash (a bare
    'multiple values' TypeError); the error names the argument to use."""
    value = {"refiner_type": None, "context_len": 3, "n_diffusion_steps": 2, "return_scale": 5.0}[name]
    with pytest.raises(ValueError, match=rf"policy_kwargs sets {name}.*DRDT3\(\.\.\., {name}=\.\.\.\)"):
        make_model(episodes, policy_kwargs={name: value})


def test_logger_keys_as_sb3_writes_them(episodes):
    """``train/n_updates`` and ``time/time_elapsed`` as SB3's off-policy algorithms record them (kept out of
    TensorBoard), beside the gradient-step rate."""
    from stable_baselines3.common.logger import KVWriter, Logger

    class Capture(KVWriter):
        def __init__(self) -> None:
            self.rows: list[tuple[dict, dict]] = []

        def write(self, key_values, key_excluded, step=0) -> None:
            self.rows.append((dict(key_values), dict(key_excluded)))

    capture = Capture()
    model = make_model(episodes)
    model.set_logger(Logger(folder=None, output_formats=[capture]))
    model.learn(4, log_interval=2)
    values, excluded = capture.rows[-1]
    assert values["train/n_updates"] == 4 and "tensorboard" in excluded["train/n_updates"]
    assert isinstance(values["time/time_elapsed"], int) and "tensorboard" in excluded["time/time_elapsed"]
    assert values["time/gradient_steps_per_s"] > 0


def test_deterministic_predict_is_reproducible_and_stochastic_is_not(episodes):
    model = make_model(episodes)
    model.learn(30)
    obs = np.array([[0.3, -0.2]], np.float32)
    first = model.predict(obs, None, np.array([True]), deterministic=True)[0]
    assert np.array_equal(first, model.predict(obs, None, np.array([True]), deterministic=True)[0])
    samples = {float(model.predict(obs, None, np.array([True]))[0][0, 0]) for _ in range(5)}
    assert len(samples) > 1


def test_compiled_policy_acts_like_the_eager_one(episodes):
    """``model.policy.compile()`` (nn.Module.compile) reaches predict; a counting dynamo backend
    (no inductor code generation, so the test stays fast) proves the compiled graph is used."""
    model = make_model(episodes)
    model.learn(30)
    eager = rollout_actions(model)
    graphs = []

    def counting_backend(gm, example_inputs):
        graphs.append(gm)
        return gm.forward

    th._dynamo.reset()
    model.policy.compile(backend=counting_backend)
    try:
        compiled = rollout_actions(model)
    finally:
        th._dynamo.reset()
    assert graphs, "predict did not go through the compiled module"
    np.testing.assert_allclose(compiled, eager, atol=1e-5, rtol=0)


def test_compiled_policy_samples_for_a_second_number_of_envs(episodes):
    """A compiled policy that acts for a second number of envs is recompiled with a symbolic batch size; the
    paper's stochastic sampler must still draw its noise there (it once failed to trace), and the deterministic
    actions must match the eager policy's."""
    model = make_model(episodes)
    model.learn(30)
    obs = np.random.default_rng(0).normal(size=(5, 2)).astype(np.float32)
    starts = np.ones(5, bool)
    eager = {n: model.predict(obs[:n], None, starts[:n], deterministic=True)[0] for n in (1, 3, 5)}

    th._dynamo.reset()
    model.policy.compile(backend=lambda gm, example_inputs: gm.forward)  # (dynamo only: fast)
    try:
        for n in (1, 3, 5):
            np.testing.assert_allclose(model.predict(obs[:n], None, starts[:n], deterministic=True)[0], eager[n],
                                       atol=1e-5, rtol=0)
            draws = [model.predict(obs[:n], None, starts[:n], deterministic=False)[0] for _ in range(2)]
            assert draws[0].shape == (n, 1) and not np.array_equal(draws[0], draws[1])
    finally:
        th._dynamo.reset()


def predict_sequence(model, obs: np.ndarray, rewards: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Deterministic actions ``(T, n_envs)`` of a predict loop over ``obs (T, n_envs, 2)``, ``rewards
    (T, n_envs)`` (the previous step's) and ``starts (T, n_envs)``."""
    out, state = [], None
    for t in range(len(obs)):
        action, state = model.predict(obs[t], state, starts[t], deterministic=True, rewards=rewards[t])
        out.append(action[:, 0])
    return np.array(out)


def test_context_isolation_between_envs(episodes):
    """Env 1 starts a new episode at step 5 while env 0 continues: each env acts as when run alone
    (env 1 after its reset as a fresh run from step 5). Controls show the check could fail: each
    env's actions depend on its own history and rewards, so leaking them across envs would show."""
    model = make_model(episodes)
    model.learn(5)
    randomise_weights(model)
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (12, 2, 2)).astype(np.float32)  # (T, env, obs_dim)
    rew = rng.uniform(0, 1, (12, 2))
    starts = np.zeros((12, 2), bool)
    starts[0] = True
    starts[5, 1] = True  # env 1 starts a new episode at step 5
    together = predict_sequence(model, obs, rew, starts)
    for env in (0, 1):
        alone = predict_sequence(model, obs[:, env : env + 1], rew[:, env : env + 1], starts[:, env : env + 1])
        # 1e-5: float32 matmuls of another batch size may sum in another order (~1e-6 apart); a leak
        # between envs moves actions by > 1e-3 (the controls below)
        np.testing.assert_allclose(together[:, env], alone[:, 0], rtol=0, atol=1e-5, err_msg=f"env {env}")
    fresh_at_5 = predict_sequence(model, obs[5:, 1:], rew[5:, 1:], starts[5:, 1:] | (np.arange(7) == 0)[:, None])
    np.testing.assert_allclose(together[5:, 1], fresh_at_5[:, 0], rtol=0, atol=1e-5)
    # Controls. History matters: every step after the first differs from acting on a fresh context.
    every_step_fresh = predict_sequence(model, obs[:, :1], rew[:, :1], np.ones((12, 1), bool))
    assert np.abs(every_step_fresh[1:, 0] - together[1:, 0]).min() > 1e-4
    # Env 1's rewards move env 1's later actions and leave env 0's alone.
    other = rew.copy()
    other[1:, 1] += 2.0
    changed = predict_sequence(model, obs, other, starts)
    np.testing.assert_allclose(changed[:, 0], together[:, 0], rtol=0, atol=1e-5)
    assert np.abs(changed[1:5, 1] - together[1:5, 1]).max() > 1e-3
    assert np.abs(changed[6:, 1] - together[6:, 1]).max() > 1e-3
    np.testing.assert_allclose(changed[5, 1], together[5, 1], rtol=0, atol=1e-6)  # the reward fed at a reset is ignored


def test_context_follows_the_return_to_go_rule(episodes):
    model = make_model(episodes, target_return=9.0)
    obs = np.zeros((1, 2), np.float32)
    _, state = model.predict(obs, None, np.array([True]))
    _, state = model.predict(obs, state, np.array([False]), rewards=np.array([0.5]))
    _, state = model.predict(obs, state, np.array([False]), rewards=np.array([0.25]))
    np.testing.assert_allclose(state.returns_to_go[0, -3:], [9.0, 8.5, 8.25])
    np.testing.assert_array_equal(state.timesteps[0, -3:], [0, 1, 2])
    assert state.lengths[0] == 3
    _, state = model.predict(obs, state, np.array([True]), rewards=np.array([0.1]))
    assert state.lengths[0] == 1 and state.returns_to_go[0, -1] == 9.0 and state.timesteps[0, -1] == 0


def scaled_actions(model, actions: np.ndarray) -> np.ndarray:
    """Env-bounds actions -> [-1, 1] (written out here: low -> -1, high -> +1, linear), clipped."""
    low, high = model.action_space.low, model.action_space.high
    return np.clip(2.0 * (actions - low) / (high - low) - 1.0, -1.0, 1.0).astype(np.float32)


def one_train_step(model) -> tuple[dict[str, float], float | None]:
    """One ``train_step``: its logged losses, and the DT3 term computed here from the step's batch and
    the coarse actions of the weights before the step: the L1 or L2 error over real positions, per
    action dimension averaged (``dt3_loss_reduction="mean"``) or summed (``"sum"``)."""
    buffer = model._get_buffer()
    sample, seen = buffer.sample, {}

    def recording_sample(*args, **kwargs):
        batch = sample(*args, **kwargs)
        inputs = (batch.states, scaled_actions(model, batch.actions), batch.returns_to_go, batch.timesteps, batch.mask)
        with th.no_grad():
            seen["coarse"] = model.policy.coarse_actions(*(th.as_tensor(x) for x in inputs)).double().numpy()
        seen["batch"] = batch
        return batch

    buffer.sample = recording_sample
    try:
        losses = {key: float(value) for key, value in model.train_step(buffer).items()}
    finally:
        del buffer.sample
    if model.dt3_loss is None:
        return losses, None
    batch, coarse = seen["batch"], seen["coarse"]
    diff = coarse - scaled_actions(model, batch.actions)
    error = np.abs(diff) if model.dt3_loss == "l1" else diff**2
    total, n_real = (error * batch.mask[..., None]).sum(), batch.mask.sum()
    reduction = getattr(model, "dt3_loss_reduction", "mean")
    return losses, float(total / n_real if reduction == "sum" else total / (n_real * error.shape[-1]))


def check_loss_composition(model) -> None:
    """logged loss == diffusion loss + zeta x DT3 term (DRDT3), == DT3 term (no refiner); no DT3 term
    with dt3_loss=None."""
    losses, dt3 = one_train_step(model)
    if dt3 is None:
        assert "dt3_loss" not in losses
    else:
        assert losses["dt3_loss"] == pytest.approx(dt3, rel=1e-5, abs=1e-7)
    if model.policy.refiner is None:
        assert "diffusion_loss" not in losses
        assert losses["loss"] == pytest.approx(dt3, rel=1e-5, abs=1e-7)
    else:
        expected = losses["diffusion_loss"] + (0.0 if dt3 is None else model.dt3_loss_coef * dt3)
        assert losses["loss"] == pytest.approx(expected, rel=1e-5, abs=1e-7)


def test_the_diffusion_loss_trains_on_each_windows_newest_step(episodes):
    """The refiner's loss is the denoising loss of the newest action (window position K-1, real in every
    left-padded window) given its own condition: the same noise draws give exactly the loss of that position,
    and not the loss of the oldest position (padding in short windows)."""
    model = make_model(episodes, policy_kwargs=dict(dropout=0.0))
    model.setup_dataset()
    g = th.Generator().manual_seed(0)
    with th.no_grad():  # (off adaLN-Zero's init, whose predicted noise is 0 whatever the input)
        for p in model.policy.refiner.parameters():
            p.add_(0.3 * th.randn(p.shape, generator=g))
    batch = model._get_buffer().sample(32, 4, rng=np.random.default_rng(0))
    assert not batch.mask[:, 0].all() and batch.mask[:, -1].all()  # (some windows are short)
    tensors = model.policy.batch_to_tensors(batch)
    actions = tensors[1]
    with th.no_grad():
        _, condition = model.policy.coarse_and_condition(*tensors)
        th.manual_seed(5)
        got = float(model.compute_losses(*tensors)["diffusion_loss"])
        per_position = []
        for k in (3, 0):
            th.manual_seed(5)  # (the refiner draws its steps and noise first: the same draws as above)
            per_position.append(float(model.policy.refiner.loss(actions[:, k], condition[:, k])))
    assert got == pytest.approx(per_position[0], rel=1e-6)
    assert abs(got - per_position[1]) > 1e-3


def test_gradients_are_clipped_to_max_grad_norm_and_weight_decay_reaches_the_optimizer(episodes):
    """After a step the gradients the optimizer used have the global norm max_grad_norm (computed here from the
    parameters' .grad), the logged grad_norm being the norm before clipping; DRDT3(weight_decay=...) is the decay
    of the Linear weights' group, the others none."""
    for clip in (1e-3, 1e6):
        model = make_model(episodes, max_grad_norm=clip, weight_decay=0.03)
        model.setup_dataset()
        out = model.train_step(model._get_buffer())
        norm = float(th.linalg.vector_norm(th.stack([p.grad.norm() for p in model.policy.parameters()
                                                      if p.grad is not None])))
        assert float(out["grad_norm"]) > 1e-2
        assert norm == pytest.approx(min(clip, float(out["grad_norm"])), rel=1e-4)
    decays = sorted(group["weight_decay"] for group in model.policy.optimizer.param_groups)
    assert decays == [0.0, 0.03]
    linear_weights = {id(m.weight) for m in model.policy.modules() if isinstance(m, th.nn.Linear)}
    decayed = next(g for g in model.policy.optimizer.param_groups if g["weight_decay"] == 0.03)["params"]
    assert {id(p) for p in decayed} == linear_weights


def test_train_step_on_its_own_advances_the_warm_up(episodes):
    """Called directly (as benchmarks and tests do), every step counts in _n_updates, the warm-up's clock, as in
    learn: the learning rate ramps (k + 1) / warmup_steps x lr, then stays at lr."""
    model = make_model(episodes, warmup_steps=4, learning_rate=1e-3)
    model.setup_dataset()
    rates = [float(model.train_step(model._get_buffer())["learning_rate"]) for _ in range(6)]
    np.testing.assert_allclose(rates, [2.5e-4, 5e-4, 7.5e-4, 1e-3, 1e-3, 1e-3], rtol=1e-9)
    assert model._n_updates == 6
    model.learn(2)
    assert model._n_updates == 8


def test_weights_copied_between_models_do_not_share_optimizer_state(episodes):
    """b.set_parameters(a.get_parameters()): training b leaves a's AdamW moments as they were (torch's
    load_state_dict keeps the tensors it is given)."""
    a = make_model(episodes)
    a.learn(3)
    b = make_model(episodes)
    b.set_parameters(a.get_parameters())
    before = [t.clone() for state in a.policy.optimizer.state.values() for t in state.values() if th.is_tensor(t)]
    b.learn(3)
    after = [t for state in a.policy.optimizer.state.values() for t in state.values() if th.is_tensor(t)]
    assert len(before) == len(after) > 0 and all(th.equal(x, y) for x, y in zip(before, after))


def sampler_steps(model) -> int:
    """How many times one acting step runs the refiner's noise approximator (N for DRDT3, 0 without).

    Counted on the module path (``policy.act``): predict's eager fast path (sb3_drdt3.fast_acting)
    computes the same chain with functional ops, checked against ``act`` in tests/test_fast_acting.py.
    """
    refiner = model.policy.refiner
    if refiner is None:
        return 0
    calls = []
    denoise = refiner.model.denoise

    def counting(*args, **kwargs):
        calls.append(1)
        return denoise(*args, **kwargs)

    refiner.model.denoise = counting
    policy, k = model.policy, model.context_len
    window = (th.zeros(1, k, policy.obs_dim), th.zeros(1, k, policy.act_dim), th.zeros(1, k),
              th.zeros(1, k, dtype=th.long), th.arange(k)[None] == k - 1)
    try:
        with th.no_grad():
            policy.act(*window, deterministic=True)
    finally:
        del refiner.model.denoise
    return len(calls)


# (class, kwargs, expected: sequence block, TTT inner model, refiner MLP and block, N, DT3 loss)
GATED, PLAIN = nn_diffusion.GatedMLP, nn_diffusion.PlainMLP
ADALN, IN_CONTEXT = nn_diffusion.AdaLNBlock, nn_diffusion.PreNormBlock
ABLATIONS = [
    (DT3, {}, (AttentionTTTBlock, "ln_residual", None, None, 0, "l1")),
    (DT, {}, (GPTBlock, None, None, None, 0, "l2")),
    (DRDT3, dict(policy_kwargs=dict(sequence_model="gpt")), (GPTBlock, None, GATED, ADALN, 5, "l1")),
    (DRDT3, dict(policy_kwargs=dict(sequence_model="attention_mamba")), (AttentionMambaBlock, None, GATED, ADALN, 5, "l1")),
    (DRDT3, dict(policy_kwargs=dict(ttt_inner="wx")), (AttentionTTTBlock, "wx", GATED, ADALN, 5, "l1")),
    (DT3, dict(policy_kwargs=dict(block_mlp=True)), (AttentionTTTBlock, "ln_residual", None, None, 0, "l1")),
    (DRDT3, dict(policy_kwargs=dict(refiner_kwargs=dict(mlp="plain"))), (AttentionTTTBlock, "ln_residual", PLAIN, ADALN, 5, "l1")),
    (DRDT3, dict(policy_kwargs=dict(refiner_kwargs=dict(conditioning="in_context"))),
     (AttentionTTTBlock, "ln_residual", GATED, IN_CONTEXT, 5, "l1")),
    (DRDT3, dict(policy_kwargs=dict(refiner_kwargs=dict(mlp="plain", conditioning="in_context"))),
     (AttentionTTTBlock, "ln_residual", PLAIN, IN_CONTEXT, 5, "l1")),
    (DRDT3, dict(dt3_loss=None), (AttentionTTTBlock, "ln_residual", GATED, ADALN, 5, None)),
    (DRDT3, dict(dt3_loss="l2"), (AttentionTTTBlock, "ln_residual", GATED, ADALN, 5, "l2")),
    (DRDT3, dict(n_diffusion_steps=3), (AttentionTTTBlock, "ln_residual", GATED, ADALN, 3, "l1")),
]


@pytest.mark.parametrize("cls,kwargs,expected", ABLATIONS)
def test_presets_and_ablations_build_and_train(episodes, tmp_path, cls, kwargs, expected):
    """Each preset / ablation builds its variant (module types, N, DT3 loss), its loss is composed as
    it says, it trains, acts in bounds and survives save/load."""
    block, inner, mlp, refiner_block, n_steps, dt3_loss = expected
    model = make_model(episodes, cls=cls, **kwargs)
    blocks = list(model.policy.dt3.blocks)
    assert blocks and all(type(b) is block for b in blocks)
    if block is AttentionTTTBlock:
        assert all(isinstance(b.ttt, TTTLinear) and b.ttt.inner == inner for b in blocks)
        block_mlp = kwargs.get("policy_kwargs", {}).get("block_mlp", False)
        assert all((b.mlp is not None) == block_mlp for b in blocks)
        assert all(hasattr(b.ttt, "ttt_norm_weight") == (inner == "ln_residual") for b in blocks)
    if block is AttentionMambaBlock:
        assert all(isinstance(b.mamba, MambaLayer) for b in blocks)
    refiner = model.policy.refiner
    if mlp is None:
        assert refiner is None
    else:
        assert refiner.n_steps == n_steps and len(refiner.betas) == n_steps
        assert all(type(b) is refiner_block and type(b.mlp) is mlp for b in refiner.model.blocks)
    assert model.dt3_loss == dt3_loss
    before = flat_params(model).clone()
    model.learn(5)
    assert not th.equal(before, flat_params(model))
    check_loss_composition(model)
    assert sampler_steps(model) == n_steps
    actions = rollout_actions(model, n_steps=3)
    assert actions.shape == (3, 1) and np.all(np.abs(actions) <= 1)
    model.save(tmp_path / "m")
    np.testing.assert_array_equal(rollout_actions(cls.load(tmp_path / "m"), n_steps=3), actions)


class TwoActionEnv(ToyTargetEnv):
    """The toy env with a second action dimension and asymmetric bounds (the reward reads a_0)."""

    action_space = spaces.Box(np.array([-2.0, 0.0], np.float32), np.array([1.0, 4.0], np.float32))


def two_action_episodes(n_episodes: int = 20, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    low, high = TwoActionEnv.action_space.low, TwoActionEnv.action_space.high
    return [
        dict(observations=rng.uniform(-1, 1, (EP_LEN + 1, 2)).astype(np.float32),
             actions=rng.uniform(low, high, (EP_LEN, 2)).astype(np.float32),
             rewards=rng.normal(size=EP_LEN).astype(np.float32))
        for _ in range(n_episodes)
    ]


# The DT3-loss reductions this DRDT3 offers (None: no such argument, the per-dimension mean).
REDUCTIONS = ["mean", "sum"] if "dt3_loss_reduction" in inspect.signature(DRDT3.__init__).parameters else [None]


@pytest.mark.parametrize("reduction", REDUCTIONS)
@pytest.mark.parametrize("cls,dt3_loss,zeta", [(DRDT3, "l1", 0.0), (DRDT3, "l1", 0.5), (DRDT3, "l2", 1.0), (DT3, "l1", 0.5)])
def test_dt3_loss_weight_and_reduction_over_two_action_dims(cls, dt3_loss, zeta, reduction):
    """zeta (dt3_loss_coef) weighs the DT3 term of DRDT3's loss (not DT3's, its only term), and the
    term reduces over a 2-D action with asymmetric bounds as the model's reduction says."""
    extra = {} if reduction is None else {"dt3_loss_reduction": reduction}
    model = make_model(two_action_episodes(), cls=cls, env=TwoActionEnv(), dt3_loss=dt3_loss, dt3_loss_coef=zeta, **extra)
    model.learn(3)
    assert model.dt3_loss_coef == zeta
    check_loss_composition(model)


def test_presets_are_what_they_say(episodes):
    dt, dt3, drdt3 = make_model(episodes, cls=DT), make_model(episodes, cls=DT3), make_model(episodes)
    assert dt.policy.refiner is None and dt.policy.sequence_model == "gpt" and dt.dt3_loss == "l2"
    assert dt3.policy.refiner is None and dt3.policy.sequence_model == "attention_ttt" and dt3.dt3_loss == "l1"
    assert drdt3.policy.refiner is not None and drdt3.policy.sequence_model == "attention_ttt"


def test_default_target_return_is_the_paper_rule(episodes):
    model = make_model(episodes, rtg_scale_factor=1.5)
    model.learn(1)
    best = max(ep["rewards"].sum() for ep in episodes)
    assert model.target_return == pytest.approx(1.5 * best)
    assert float(model.policy.target_return) == pytest.approx(1.5 * best)


def test_default_target_return_when_the_best_return_is_negative():
    """The paper's rule for negative returns: target = best dataset return / eta (still above the best)."""
    rng = np.random.default_rng(0)
    episodes = [
        dict(observations=rng.uniform(-1, 1, (EP_LEN + 1, 2)).astype(np.float32),
             actions=rng.uniform(-1, 1, (EP_LEN, 1)).astype(np.float32),
             rewards=-rng.uniform(0.1, 1.0, EP_LEN).astype(np.float32))
        for _ in range(6)
    ]
    best = max(float(np.sum(ep["rewards"], dtype=np.float64)) for ep in episodes)
    assert best < 0
    model = make_model(episodes, rtg_scale_factor=1.5)
    model.learn(1)
    assert model.target_return == pytest.approx(best / 1.5, rel=1e-6) and model.target_return > best
    assert float(model.policy.target_return) == pytest.approx(best / 1.5, rel=1e-6)
    _, state = model.predict(np.zeros((1, 2), np.float32), None, np.array([True]))
    assert state.returns_to_go[0, -1] == pytest.approx(best / 1.5, rel=1e-6)


@pytest.mark.parametrize("condition", ["coarse", "coarse_state", "coarse_hidden"])
def test_refiner_stop_gradient_keeps_the_diffusion_loss_out_of_the_sequence_model(episodes, condition):
    """With refiner_stop_gradient the diffusion loss reaches the refiner only (DT3's parameters get no
    gradient from it); without it, it reaches both. Together with dt3_loss=None nothing would train
    DT3: refused."""
    grads = {}
    for stop in (False, True):
        model = make_model(episodes, refiner_stop_gradient=stop, policy_kwargs=dict(refiner_condition=condition))
        model.setup_dataset()
        randomise_weights(model)  # (at init the refiner's adaLN-Zero output ignores its condition)
        batch = model._get_buffer().sample(16, model.context_len, rng=np.random.default_rng(0))
        model.policy.zero_grad(set_to_none=True)
        model.compute_losses(*model.policy.batch_to_tensors(batch))["diffusion_loss"].backward()
        grads[stop] = [
            0.0 if p.grad is None else float(p.grad.abs().sum()) for p in model.policy.dt3.parameters()
        ], [0.0 if p.grad is None else float(p.grad.abs().sum()) for p in model.policy.refiner.parameters()]
    assert sum(grads[False][0]) > 0 and sum(grads[True][0]) == 0
    assert sum(grads[True][1]) > 0
    with pytest.raises(ValueError, match="refiner_stop_gradient"):
        make_model(episodes, refiner_stop_gradient=True, dt3_loss=None)


@pytest.mark.parametrize("k", [0, -2, 2.5])
def test_bad_context_len_is_named(episodes, k):
    with pytest.raises(ValueError, match="context_len"):
        make_model(episodes, context_len=k)


@pytest.mark.parametrize("name, value", [("return_scale", 0.0), ("return_scale", -1000.0), ("return_scale", float("nan")),
                                         ("rtg_scale_factor", 0), ("rtg_scale_factor", float("inf")),
                                         ("n_diffusion_steps", 0), ("n_diffusion_steps", 2.5),
                                         # (YAML 1.1 reads 1e-4 as a string: it failed deep in torch or the loop)
                                         ("weight_decay", "1e-4"), ("weight_decay", -0.1), ("dt3_loss_coef", "2e-1"),
                                         ("dt3_loss_coef", float("nan")), ("max_grad_norm", "1e0"),
                                         ("max_grad_norm", 0.0), ("warmup_steps", "1e1"), ("warmup_steps", 10.5),
                                         ("warmup_steps", -1), ("target_return", "3.6e3"),
                                         ("target_return", float("inf")), ("batch_size", "64"), ("batch_size", 0)])
def test_bad_scales_and_diffusion_steps_are_named(episodes, name, value):
    # (return_scale=0 used to train to NaN weights, n_diffusion_steps=0 to end in a ZeroDivisionError)
    yaml_hint = "in a YAML file write" if isinstance(value, str) else ""
    with pytest.raises(ValueError, match=f"{name} .*must be .*{yaml_hint}"):
        make_model(episodes, **{name: value})
    if name == "n_diffusion_steps":
        make_model(episodes, cls=DT3, **{name: value})  # (no refiner: the number is unused, as before)


def test_a_stop_gradient_with_a_zero_dt3_weight_is_refused(episodes):
    """The sequence model would get no gradient at all (as with dt3_loss=None, refused too)."""
    with pytest.raises(ValueError, match="dt3_loss_coef=0 weighs it 0"):
        make_model(episodes, refiner_stop_gradient=True, dt3_loss_coef=0.0)
    make_model(episodes, refiner_stop_gradient=True, dt3_loss_coef=0.1)
    make_model(episodes, cls=DT3, refiner_stop_gradient=True, dt3_loss_coef=0.0)  # (no refiner: zeta unused)


def test_edge_values_of_the_numeric_arguments_are_taken(episodes):
    """The bounds the checks draw: no decay, no warm-up, a zero DT3 weight and a negative target are valid."""
    model = make_model(episodes, weight_decay=0, warmup_steps=0, dt3_loss_coef=0.0, target_return=-5.0,
                       max_grad_norm=np.float32(1.0))
    model.learn(2)
    assert model.target_return == -5.0
    # torch's "no clipping", an integral float warm-up (rl-zoo's -params warmup_steps:1e4), a 0-d array target
    model = make_model(episodes, max_grad_norm=float("inf"), warmup_steps=10.0, target_return=np.array(-5.0))
    assert model.warmup_steps == 10 and type(model.warmup_steps) is int
    model.learn(2)
    assert model.target_return == -5.0


def test_bad_input_errors(episodes):
    with pytest.raises(ValueError, match="Box action space"):
        DRDT3("MlpSeqPolicy", gym.make("CartPole-v1"), dataset=episodes)
    wrong = DRDT3("MlpSeqPolicy", gym.make("Pendulum-v1"), dataset=episodes, policy_kwargs=TINY)
    with pytest.raises(DatasetError):
        wrong.learn(1)
    no_data = DRDT3("MlpSeqPolicy", ToyTargetEnv(), policy_kwargs=TINY)
    with pytest.raises(DatasetError, match="dataset="):
        no_data.learn(1)
    with pytest.raises(ValueError, match="env"):
        DRDT3("MlpSeqPolicy", None, dataset=episodes)
    with pytest.raises(ValueError, match="dt3_loss"):
        DRDT3("MlpSeqPolicy", ToyTargetEnv(), dataset=episodes, dt3_loss="huber")


def test_env_none_recovers_the_env_from_a_minari_dataset(minari_tmp):
    from sb3_drdt3.data import collect_dataset

    collect_dataset("Pendulum-v1", None, "test/pendulum/random-v0", 400, seed=0)
    model = DRDT3("MlpSeqPolicy", None, dataset="test/pendulum/random-v0", batch_size=16, policy_kwargs=TINY)
    assert model.get_env() is not None and model.action_space.shape == (1,)
    model.learn(3)
    mean, _ = evaluate_policy(model, model.get_env(), n_eval_episodes=1)
    assert np.isfinite(mean)


def test_parameter_counts_at_hopper_dims(capsys):
    env = gym.make("Hopper-v5")
    episodes = [
        dict(observations=np.zeros((11, 11)), actions=np.zeros((10, 3)), rewards=np.ones(10)),
    ]
    counts = {}
    for name, cls in (("DT", DT), ("DT3", DT3), ("DRDT3", DRDT3)):
        model = cls("MlpSeqPolicy", env, dataset=episodes, policy_kwargs=dict(max_timestep=1000))
        counts[name] = sum(p.numel() for p in model.policy.parameters())
    with capsys.disabled():
        print(f"\nparameters at Hopper dims (paper: DT 226.8K, DT3 234.6K, DRDT3 235K): {counts}")
    assert 150_000 < counts["DRDT3"] < 400_000
    assert counts["DRDT3"] > counts["DT3"]


def test_lazily_loaded_dataset_sizes_the_timestep_embedding(episodes):
    model = make_model(episodes)
    assert model.policy.max_timestep == 1000  # the toy env has no time-limit spec
    model.learn(2, log_interval=None)
    assert model.policy.max_timestep == EP_LEN and model.policy.dt3.embed_timestep.num_embeddings == EP_LEN
    given = make_model(episodes, policy_kwargs=dict(max_timestep=50))
    given.learn(1)
    assert given.policy.max_timestep == 50


def test_evaluate_reports_raw_and_normalised_scores(episodes):
    from sb3_drdt3.evaluation import D4RL_REF_SCORES, evaluate

    model = make_model(episodes)
    model.learn(5)
    # No reference scores anywhere: raw only.
    result = evaluate(model, ToyTargetEnv(), n_episodes=2)
    assert result.normalized_mean is None and result.normalization == "no reference scores"
    # Dataset reference scores: 100 (R - min) / (max - min) of the very returns evaluate_policy gives.
    model.ref_min_score, model.ref_max_score = 0.0, 10.0
    venv = model.wrap_env(ToyTargetEnv())
    venv.seed(5)
    result = evaluate(model, venv, n_episodes=2)
    venv.seed(5)
    returns, _ = evaluate_policy(model, venv, n_eval_episodes=2, return_episode_rewards=True)
    assert result.normalized_mean == pytest.approx(np.mean(returns) * 10.0)
    assert result.normalization == "dataset reference scores"
    # Target sweep restores the model's own target.
    own = model.target_return
    results = evaluate(model, ToyTargetEnv(), n_episodes=1, target_returns=[2.0, 8.0])
    assert [r.target_return for r in results] == [2.0, 8.0] and model.target_return == own
    # ... and the paper's rule: a model built with target_return=None still re-derives it on new data.
    assert model._target_return_rule
    fewer = episodes[1::2]  # the random half: a lower best return
    model.setup_dataset(fewer)
    best = max(float(np.sum(ep["rewards"])) for ep in fewer)
    assert model.target_return == pytest.approx(best * model.rtg_scale_factor, rel=1e-6) and model.target_return < own
    set_by_hand = make_model(episodes, target_return=5.0)
    evaluate(set_by_hand, ToyTargetEnv(), n_episodes=1, target_returns=[2.0])
    set_by_hand.setup_dataset(fewer)
    assert set_by_hand.target_return == 5.0 and not set_by_hand._target_return_rule
    # A model with no target yet (no dataset) has none after a sweep either: evaluating it alone is an error.
    unset = DRDT3("MlpSeqPolicy", ToyTargetEnv(), policy_kwargs=TINY, context_len=4)
    evaluate(unset, ToyTargetEnv(), n_episodes=1, target_returns=[3.0])
    assert unset.target_return is None
    with pytest.raises(ValueError, match="no target return yet"):
        evaluate(unset, ToyTargetEnv(), n_episodes=1)
    # D4RL constants for the D4RL env families when the dataset had none.
    hopper = DRDT3("MlpSeqPolicy", gym.make("Hopper-v5"), policy_kwargs=TINY)
    from sb3_drdt3.evaluation import reference_scores

    assert reference_scores(hopper) == (*D4RL_REF_SCORES["hopper"], "D4RL constants for hopper")


def test_evaluate_reports_the_envs_own_returns_under_vec_normalize(episodes):
    """Without a Monitor in the chain, SB3's evaluate_policy sums the rewards step() returns, which a
    VecNormalize(norm_reward=True) has scaled. evaluate() reports the env's own returns: those SB3's Monitor
    records for the same episodes. reference_scores takes a plain gym env or an env id as evaluate() does."""
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import VecNormalize

    from sb3_drdt3.evaluation import D4RL_REF_SCORES, evaluate, reference_scores

    model = make_model(episodes)
    model.learn(5)

    from stable_baselines3.common.vec_env import VecMonitor

    def chain(layout: str):
        """Envs of 7 and 10 steps (ending at different times), rewards normalised, monitored in some layout."""
        makers = [lambda n=n: Monitor(ToyTargetEnv(n)) if layout == "monitor" else ToyTargetEnv(n) for n in (7, 10)]
        inner = DummyVecEnv(makers)
        inner = VecMonitor(inner) if layout == "vecmonitor inside" else inner
        venv = VecNormalize(inner, norm_obs=False, norm_reward=True, gamma=0.9)
        venv = VecMonitor(venv) if layout == "vecmonitor outside" else venv
        venv.seed(3)
        return venv

    own = evaluate(model, chain("monitor"), n_episodes=5)
    assert sorted(set(own.lengths)) == [7, 10]
    for layout in ("bare", "vecmonitor inside", "vecmonitor outside"):
        result = evaluate(model, chain(layout), n_episodes=5)
        np.testing.assert_allclose(result.returns, own.returns, rtol=1e-6, err_msg=layout)
        np.testing.assert_array_equal(result.lengths, own.lengths)
    for layout in ("bare", "vecmonitor outside"):  # (what SB3 alone reports there: the scaled rewards' sums)
        scaled, _ = evaluate_policy(model, model.wrap_env(chain(layout)), n_eval_episodes=5,
                                    return_episode_rewards=True, warn=False)
        assert np.abs(np.asarray(scaled) - own.returns).max() > 0.5, layout
    hopper = gym.make("Hopper-v5")
    for env in (hopper, "Hopper-v5"):
        assert reference_scores(make_model(episodes), env) == (*D4RL_REF_SCORES["hopper"], "D4RL constants for hopper")


def test_sb3_progress_bar_counts_gradient_steps_and_episode_callbacks_are_refused(episodes, monkeypatch, tmp_path):
    """SB3's ProgressBarCallback advances by n_envs per call; passed in callback= (alone or in a list) it
    advances once per gradient step, as progress_bar=True does. StopTrainingOnMaxEpisodes could never fire."""
    positions = []

    class Bar:  # stands in for tqdm: records the updates
        def __init__(self, total: int) -> None:
            self.n, self.total = 0, total

        def update(self, n: int) -> None:
            self.n += n

        def refresh(self) -> None: ...

        def close(self) -> None:
            positions.append((self.n, self.total))

    import stable_baselines3.common.callbacks as sb3_callbacks

    monkeypatch.setattr(sb3_callbacks, "tqdm", Bar)
    model = make_model(episodes, env=DummyVecEnv([ToyTargetEnv] * 3))
    model.learn(10, callback=ProgressBarCallback())
    model.learn(10, callback=[CheckpointCallback(1000, str(tmp_path)), ProgressBarCallback()])
    assert positions == [(10, 10), (10, 10)]
    with pytest.raises(ValueError, match="StopTrainingOnMaxEpisodes counts the episodes"):
        model.learn(10, callback=CallbackList([StopTrainingOnMaxEpisodes(max_episodes=2)]))
