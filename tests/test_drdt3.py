"""The DRDT3 algorithm against SB3's machinery and independent computations, on a toy task.

The toy task has a known best action a*(s) = 0.8 * s[0]: reward 1 - |a - a*(s)| per step, 10
steps an episode. Half the dataset's episodes act (nearly) optimally, half at random, so a
return-conditioned policy asked for the best return must recover a*.
"""

from __future__ import annotations

import os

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
    StopTrainingOnNoModelImprovement,
)
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_drdt3 import DRDT3, DT, DT3, VecRewardFeedback
from sb3_drdt3.data import DatasetError

EP_LEN = 10
TINY = dict(embed_dim=32, n_heads=2, dropout=0.0)
th.set_num_threads(1)  # tiny models: threads only add overhead


def best_action(obs: np.ndarray) -> np.ndarray:
    return np.array([0.8 * obs[0]], dtype=np.float32)


class ToyTargetEnv(gym.Env):
    """Observations uniform in [-1, 1]^2; reward 1 - |a - 0.8 s_0|; truncated after 10 steps."""

    observation_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self) -> None:
        self._obs = np.zeros(2, np.float32)
        self._t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._t = 0
        self._obs = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return self._obs.copy(), {}

    def step(self, action):
        reward = 1.0 - float(np.abs(np.asarray(action).reshape(-1)[0] - best_action(self._obs)[0]))
        self._t += 1
        self._obs = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return self._obs.copy(), reward, False, self._t >= EP_LEN, {}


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


def make_model(episodes, cls=DRDT3, n_envs: int = 1, **kwargs) -> DRDT3:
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


def flat_params(model) -> th.Tensor:
    return th.cat([p.detach().flatten() for p in model.policy.parameters()])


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


def test_evaluate_policy_with_four_envs(episodes):
    model = make_model(episodes, n_envs=4)
    model.learn(30)
    assert model.get_env().num_envs == 4
    returns, lengths = evaluate_policy(model, model.get_env(), n_eval_episodes=8, return_episode_rewards=True)
    assert len(returns) == 8 and all(length == EP_LEN for length in lengths)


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
    calls = []

    class Counter(BaseCallback):
        def _on_step(self) -> bool:
            calls.append(self.num_timesteps)
            return True

    model = make_model(episodes)
    stop = StopTrainingOnNoModelImprovement(max_no_improvement_evals=100, min_evals=1)
    eval_cb = EvalCallback(
        ToyTargetEnv(), eval_freq=20, n_eval_episodes=2, best_model_save_path=str(tmp_path / "best"),
        log_path=str(tmp_path / "eval"), callback_after_eval=stop, verbose=0,
    )
    ckpt = CheckpointCallback(save_freq=30, save_path=str(tmp_path / "ckpt"), name_prefix="drdt3")
    model.learn(60, callback=CallbackList([eval_cb, ckpt, Counter()]), progress_bar=True)
    assert calls == list(range(1, 61))
    assert os.path.exists(tmp_path / "best" / "best_model.zip")
    evaluations = np.load(tmp_path / "eval" / "evaluations.npz")
    assert list(evaluations["timesteps"]) == [20, 40, 60]
    assert sorted(os.listdir(tmp_path / "ckpt")) == ["drdt3_30_steps.zip", "drdt3_60_steps.zip"]
    best = DRDT3.load(tmp_path / "best" / "best_model.zip")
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
    import zipfile

    with zipfile.ZipFile(tmp_path / "m.zip") as archive:
        size = sum(info.file_size for info in archive.infolist())
        assert "policy.optimizer.pth" in archive.namelist()
    assert size < 2_000_000  # no dataset inside
    loaded = DRDT3.load(tmp_path / "m")  # no env, no dataset
    np.testing.assert_array_equal(rollout_actions(loaded), before)
    assert loaded.target_return == model.target_return
    th.testing.assert_close(loaded.policy.obs_mean, model.policy.obs_mean)


def test_resume_after_load_continues_exactly(episodes, tmp_path):
    """N steps + save/load + N steps == 2N steps straight, dropout and diffusion noise included."""
    straight = make_model(episodes, policy_kwargs=dict(dropout=0.1))
    straight.learn(40)
    resumed = make_model(episodes, policy_kwargs=dict(dropout=0.1))
    resumed.learn(20)
    resumed.save(tmp_path / "half")
    resumed = DRDT3.load(tmp_path / "half", env=ToyTargetEnv(), dataset=episodes)
    resumed.learn(20, reset_num_timesteps=False)
    assert resumed.num_timesteps == 40
    th.testing.assert_close(flat_params(resumed), flat_params(straight), rtol=0, atol=1e-6)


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


def test_context_isolation_between_envs(episodes):
    """Env 1 resets mid-episode; env 0's actions equal those of env 0 run alone."""
    model = make_model(episodes)
    model.learn(30)
    rng = np.random.default_rng(0)
    obs0 = rng.uniform(-1, 1, (12, 2)).astype(np.float32)
    obs1 = rng.uniform(-1, 1, (12, 2)).astype(np.float32)
    rew = rng.uniform(0, 1, (12, 2))
    starts = np.zeros((12, 2), bool)
    starts[0] = True
    starts[5, 1] = True  # env 1 starts a new episode at step 5
    alone, state = [], None
    for t in range(12):
        a, state = model.predict(obs0[t : t + 1], state, starts[t, :1], deterministic=True, rewards=rew[t, :1])
        alone.append(a[0])
    together, state = [], None
    for t in range(12):
        obs = np.stack([obs0[t], obs1[t]])
        a, state = model.predict(obs, state, starts[t], deterministic=True, rewards=rew[t])
        together.append(a[0])
    np.testing.assert_allclose(np.array(together), np.array(alone), atol=1e-6)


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


@pytest.mark.parametrize(
    "cls,kwargs",
    [
        (DT3, {}),
        (DT, {}),
        (DRDT3, dict(policy_kwargs=dict(sequence_model="gpt"))),
        (DRDT3, dict(policy_kwargs=dict(sequence_model="attention_mamba"))),
        (DRDT3, dict(policy_kwargs=dict(ttt_inner="wx"))),
        (DRDT3, dict(policy_kwargs=dict(refiner_kwargs=dict(mlp="plain")))),
        (DRDT3, dict(policy_kwargs=dict(refiner_kwargs=dict(conditioning="in_context")))),
        (DRDT3, dict(policy_kwargs=dict(refiner_kwargs=dict(mlp="plain", conditioning="in_context")))),
        (DRDT3, dict(dt3_loss=None)),
        (DRDT3, dict(dt3_loss="l2")),
        (DRDT3, dict(n_diffusion_steps=3)),
    ],
)
def test_presets_and_ablations_build_and_train(episodes, tmp_path, cls, kwargs):
    model = make_model(episodes, cls=cls, **kwargs)
    before = flat_params(model).clone()
    model.learn(5)
    assert not th.equal(before, flat_params(model))
    actions = rollout_actions(model, n_steps=3)
    assert actions.shape == (3, 1) and np.all(np.abs(actions) <= 1)
    model.save(tmp_path / "m")
    np.testing.assert_array_equal(rollout_actions(cls.load(tmp_path / "m"), n_steps=3), actions)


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
    # D4RL constants for the D4RL env families when the dataset had none.
    hopper = DRDT3("MlpSeqPolicy", gym.make("Hopper-v5"), policy_kwargs=TINY)
    from sb3_drdt3.evaluation import reference_scores

    assert reference_scores(hopper) == (*D4RL_REF_SCORES["hopper"], "D4RL constants for hopper")
