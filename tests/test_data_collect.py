"""Building local Minari datasets: collect_dataset, replay_buffer_to_minari, concatenate_datasets."""

from __future__ import annotations

import gymnasium as gym
import minari
import numpy as np
import pytest
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.save_util import save_to_pkl

from sb3_drdt3.data import (
    DatasetError,
    collect_dataset,
    concatenate_datasets,
    load_trajectories,
    replay_buffer_to_minari,
)


class LoggingPolicy:
    """Callable policy drawing its own random actions and logging what it saw and returned."""

    def __init__(self, action_space: gym.spaces.Box, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.space = action_space
        self.observations: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        action = self.rng.uniform(self.space.low, self.space.high).astype(np.float32)
        self.observations.append(np.array(obs))
        self.actions.append(action)
        return action


def rollout(env_id: str, actions: list[np.ndarray], seed: int) -> list[dict]:
    """Replay ``actions`` in a fresh env, resetting episode ``i`` with ``seed + i`` (independent reference)."""
    env = gym.make(env_id)
    episodes, i, step = [], 0, 0
    while step < len(actions):
        obs, _ = env.reset(seed=seed + i)
        episode = {"observations": [obs], "rewards": [], "terminated": False, "truncated": False}
        while step < len(actions):
            obs, reward, terminated, truncated, _ = env.step(actions[step])
            step += 1
            episode["observations"].append(obs)
            episode["rewards"].append(reward)
            if terminated or truncated:
                episode["terminated"], episode["truncated"] = bool(terminated), bool(truncated)
                break
        episodes.append(episode)
        i += 1
    return episodes


@pytest.mark.parametrize("env_id, n_steps", [("Pendulum-v1", 450), ("Hopper-v5", 300)])
def test_collect_round_trip(minari_tmp, env_id, n_steps):
    env = gym.make(env_id)
    policy = LoggingPolicy(env.action_space, seed=1)
    dataset = collect_dataset(
        env, policy, "test/round-trip-v0", n_steps, seed=5, ref_min_score=-1.0, ref_max_score=1.0
    )
    assert dataset.total_steps == n_steps
    reference = rollout(env_id, policy.actions, seed=5)

    loaded = minari.load_dataset("test/round-trip-v0")
    assert loaded.recover_environment().spec.id == env_id
    assert (
        loaded.storage.metadata["ref_min_score"] == -1.0 and loaded.storage.metadata["ref_max_score"] == 1.0
    )
    minari_episodes = list(loaded.iterate_episodes())
    assert len(minari_episodes) == len(reference)
    for ours, ref in zip(minari_episodes, reference):
        np.testing.assert_allclose(ours.observations, np.array(ref["observations"]), rtol=0, atol=1e-12)
        np.testing.assert_allclose(ours.rewards, ref["rewards"], rtol=0, atol=1e-12)
        assert bool(ours.terminations[-1]) == ref["terminated"]
        assert not ours.terminations[:-1].any() and not ours.truncations[:-1].any()
    # The trailing episode is kept, marked truncated, when the step budget ends inside it.
    last = minari_episodes[-1]
    assert last.truncations[-1] or last.terminations[-1]

    buffer = load_trajectories("test/round-trip-v0", env=gym.make(env_id))
    np.testing.assert_array_equal(buffer.observations, np.array(policy.observations, dtype=np.float32))
    np.testing.assert_array_equal(buffer.actions, np.array(policy.actions))
    np.testing.assert_allclose(
        buffer.rewards, np.concatenate([e["rewards"] for e in reference]).astype(np.float32), rtol=1e-6
    )
    np.testing.assert_array_equal(buffer.episode_lengths, [len(e["rewards"]) for e in reference])
    np.testing.assert_array_equal(buffer.terminations, [e["terminated"] for e in reference])
    assert buffer.make_env().spec.id == env_id
    np.testing.assert_allclose(buffer.normalized_score(0.0), 50.0)
    if env_id == "Pendulum-v1":
        np.testing.assert_array_equal(buffer.episode_lengths, [200, 200, 50])
    else:
        assert buffer.terminations.any()  # random Hopper falls over


def test_random_and_predict_policies(minari_tmp):
    env_id = "Pendulum-v1"
    collect_dataset(env_id, None, "test/random-v0", 120, seed=3)
    space = gym.make(env_id).action_space
    space.seed(3)
    expected = [space.sample() for _ in range(120)]
    reference = rollout(env_id, expected, seed=3)
    buffer = load_trajectories("test/random-v0")
    np.testing.assert_array_equal(buffer.actions, np.array(expected))
    np.testing.assert_allclose(buffer.rewards, np.concatenate([e["rewards"] for e in reference]), rtol=1e-6)

    class Model:
        calls: list[bool] = []

        def predict(self, obs, deterministic=False):
            self.calls.append(deterministic)
            return np.full((1,), 0.5, np.float32), None

    model = Model()
    collect_dataset(env_id, model, "test/predict-v0", 10, deterministic=True)
    assert model.calls == [True] * 10
    np.testing.assert_array_equal(load_trajectories("test/predict-v0").actions, np.full((10, 1), 0.5))


def test_collect_dict_observations_antmaze(minari_tmp):
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    dataset = collect_dataset("AntMaze_UMaze-v4", None, "test/antmaze-v0", 200, seed=0)
    buffer = load_trajectories("test/antmaze-v0", env=gym.make("AntMaze_UMaze-v4"))
    assert buffer.obs_dim == 31 and buffer.act_dim == 8
    assert isinstance(buffer.observation_space, gym.spaces.Dict)
    manual = np.concatenate(
        [
            np.concatenate(
                [
                    e.observations["observation"][:-1],
                    e.observations["desired_goal"][:-1],
                    e.observations["achieved_goal"][:-1],
                ],
                axis=1,
            )
            for e in dataset.iterate_episodes()
        ]
    ).astype(np.float32)
    np.testing.assert_array_equal(buffer.observations, manual)
    batch = buffer.sample(64, 6, rng=np.random.default_rng(0))
    rows = {row.tobytes(): i for i, row in enumerate(manual)}
    for states, mask, timesteps in zip(batch.states, batch.mask, batch.timesteps):
        index = [rows[s.tobytes()] for s in states[mask]]
        assert np.all(np.diff(index) == 1)  # consecutive steps of the data
        np.testing.assert_array_equal(timesteps[mask], buffer.timesteps[index])
        assert not states[~mask].any()


def test_collect_errors(minari_tmp):
    collect_dataset("Pendulum-v1", None, "test/exists-v0", 5)
    with pytest.raises(
        DatasetError, match=r"already exists.*minari.delete_dataset\('test/exists-v0'\).*overwrite=True"
    ):
        collect_dataset("Pendulum-v1", None, "test/exists-v0", 5)
    collect_dataset("Pendulum-v1", None, "test/exists-v0", 7, overwrite=True)
    assert minari.load_dataset("test/exists-v0").total_steps == 7
    with pytest.raises(DatasetError, match="pass both or neither"):
        collect_dataset("Pendulum-v1", None, "test/one-ref-v0", 5, ref_max_score=10.0)
    with pytest.raises(DatasetError, match="DRDT3 needs a continuous Box action space"):
        collect_dataset("CartPole-v1", None, "test/cartpole-v0", 5)
    with pytest.raises(DatasetError, match="Malformed Minari dataset id"):
        collect_dataset("Pendulum-v1", None, "no-version", 5)
    with pytest.raises(DatasetError, match=r"action of shape \(2,\)"):
        collect_dataset("Pendulum-v1", lambda obs: np.zeros(2), "test/shape-v0", 5)
    with pytest.raises(DatasetError, match="n_steps must be a positive int"):
        collect_dataset("Pendulum-v1", None, "test/zero-v0", 0)


# ---------------------------------------------------------------------------- replay buffers
def fill_replay_buffer(buffer_size: int, n_add: int, seed: int = 0, scaled: bool = True):
    """Fill an SB3 ReplayBuffer by hand; return it with the transitions in insertion order.

    ``scaled``: store actions as SB3's off-policy algorithms do, scaled to [-1, 1] (the log holds the env's
    actions, 2x the stored ones on Pendulum's [-2, 2]); else store the env's actions themselves.
    """
    env = gym.make("Pendulum-v1")
    rb = ReplayBuffer(buffer_size, env.observation_space, env.action_space, device="cpu", n_envs=1)
    gen = np.random.default_rng(seed)
    log = {k: [] for k in ("obs", "next_obs", "action", "reward", "terminal", "timeout")}
    for _ in range(n_add):
        obs, next_obs = gen.normal(size=(1, 3)).astype(np.float32), gen.normal(size=(1, 3)).astype(np.float32)
        action = gen.uniform(-2, 2, size=(1, 1)).astype(np.float32)
        reward = gen.normal(size=1).astype(np.float32)
        end = gen.random() < 0.15
        timeout = end and gen.random() < 0.5
        stored = action / np.float32(2.0) if scaled else action
        rb.add(obs, next_obs, stored, reward, np.array([end]), [{"TimeLimit.truncated": timeout}])
        for key, value in zip(log, (obs[0], next_obs[0], action[0], reward[0], end and not timeout, timeout)):
            log[key].append(value)
    return rb, {k: np.array(v) for k, v in log.items()}


def expected_episodes(log: dict) -> list[dict]:
    episodes, start = [], 0
    n = len(log["reward"])
    for t in range(n):
        if log["terminal"][t] or log["timeout"][t] or t == n - 1:
            episodes.append(
                {
                    "observations": np.concatenate([log["obs"][start : t + 1], log["next_obs"][t : t + 1]]),
                    "actions": log["action"][start : t + 1],
                    "rewards": log["reward"][start : t + 1],
                    "terminated": bool(log["terminal"][t]),
                }
            )
            start = t + 1
    return episodes


def assert_dataset_has(dataset: minari.MinariDataset, episodes: list[dict], scaled: bool = False) -> None:
    """``scaled``: the source stored scaled actions; unscaling them rounds (float32), so compare to 1e-6."""
    ours = list(dataset.iterate_episodes())
    assert len(ours) == len(episodes)
    for a, b in zip(ours, episodes):
        np.testing.assert_array_equal(a.observations, b["observations"])
        np.testing.assert_allclose(a.actions, b["actions"], rtol=0, atol=1e-6 if scaled else 0)
        np.testing.assert_allclose(a.rewards, b["rewards"])
        assert bool(a.terminations[-1]) == b["terminated"]
        assert bool(a.truncations[-1]) == (not b["terminated"])


def test_replay_buffer_to_minari_sb3(minari_tmp, tmp_path):
    rb, log = fill_replay_buffer(buffer_size=200, n_add=150)
    dataset = replay_buffer_to_minari(
        rb, "test/replay-v0", "Pendulum-v1", ref_min_score=0.0, ref_max_score=1.0
    )
    assert_dataset_has(dataset, expected_episodes(log), scaled=True)
    assert dataset.storage.metadata["ref_max_score"] == 1.0
    assert load_trajectories("test/replay-v0").n_steps == 150

    # A wrapped (full) buffer keeps the newest buffer_size steps, oldest first.
    rb, log = fill_replay_buffer(buffer_size=64, n_add=150, seed=1)
    kept = {k: v[-64:] for k, v in log.items()}
    save_to_pkl(tmp_path / "rb.pkl", rb)
    dataset = replay_buffer_to_minari(tmp_path / "rb.pkl", "test/replay-full-v0", gym.make("Pendulum-v1"))
    assert_dataset_has(dataset, expected_episodes(kept), scaled=True)


class ActionLog(gym.Wrapper):
    """Records the actions the env is stepped with (what a dataset must store)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.actions: list[np.ndarray] = []

    def step(self, action):
        self.actions.append(np.array(action, dtype=np.float32))
        return self.env.step(action)


def test_replay_buffer_of_an_sb3_run_stores_the_env_actions(minari_tmp):
    """SAC stores scale_action(a) in [-1, 1]; the dataset must hold the actions the env received (Pendulum: [-2, 2])."""
    from stable_baselines3 import SAC

    env = ActionLog(gym.make("Pendulum-v1"))
    model = SAC("MlpPolicy", env, learning_starts=10_000, buffer_size=1000, seed=0)  # warm-up: random actions only
    model.learn(300)
    dataset = replay_buffer_to_minari(model.replay_buffer, "test/sac-replay-v0", "Pendulum-v1")
    stored = np.concatenate([ep.actions for ep in dataset.iterate_episodes()])
    executed = np.stack(env.actions)
    assert stored.shape == executed.shape == (300, 1)
    np.testing.assert_allclose(stored, executed, rtol=0, atol=1e-6)
    assert np.abs(executed).max() > 1.5  # (the check has teeth: the stored buffer actions are half of these)

    # A hand-filled buffer of the env's own actions: an error names the fix, and actions_scaled=False keeps them.
    rb, log = fill_replay_buffer(buffer_size=200, n_add=150, seed=2, scaled=False)
    with pytest.raises(DatasetError, match=r"outside \[-1, 1\].*actions_scaled=False"):
        replay_buffer_to_minari(rb, "test/raw-v0", "Pendulum-v1")
    dataset = replay_buffer_to_minari(rb, "test/raw-v0", "Pendulum-v1", actions_scaled=False)
    assert_dataset_has(dataset, expected_episodes(log))
    # The buffer's own bounds (what SB3 scaled with) must be the env's.
    narrow = gym.wrappers.RescaleAction(gym.make("Pendulum-v1"), -1.5, 1.5)
    with pytest.raises(DatasetError, match="recorded with action bounds.*Pass the environment the buffer was recorded on"):
        replay_buffer_to_minari(model.replay_buffer, "test/narrow-v0", narrow)


def test_unscaled_actions_stay_inside_asymmetric_bounds(minari_tmp):
    """a = 1 maps to low + (high - low), which float32 can round one ulp above high: clipped into the Box."""
    env = gym.wrappers.RescaleAction(gym.make("Pendulum-v1"), np.float32(-0.4), np.float32(0.3))
    space = env.action_space
    rb = ReplayBuffer(50, env.observation_space, space, device="cpu", n_envs=1)
    stored = np.array([-1.0, 1.0, 0.0, 1.0, -1.0, 0.5], np.float32)
    for t, a in enumerate(stored):
        obs = np.zeros((1, 3), np.float32)
        rb.add(obs, obs, np.array([[a]]), np.zeros(1, np.float32), np.array([t == 5]), [{"TimeLimit.truncated": False}])
    actions = next(replay_buffer_to_minari(rb, "test/asym-v0", env).iterate_episodes()).actions[:, 0]
    assert all(space.contains(np.array([a], np.float32)) for a in actions)
    np.testing.assert_allclose(actions, -0.4 + 0.5 * (stored.astype(np.float64) + 1) * 0.7, rtol=0, atol=1e-7)


def test_replay_buffer_in_unit_bounds_is_kept_bit_for_bit(minari_tmp):
    """Where the env's bounds are [-1, 1] the unscaling is the identity: the stored values pass unchanged."""
    env = gym.make("MountainCarContinuous-v0")
    rb = ReplayBuffer(100, env.observation_space, env.action_space, device="cpu", n_envs=1)
    gen = np.random.default_rng(3)
    actions = gen.uniform(-1, 1, size=(60, 1, 1)).astype(np.float32)
    actions[:5] = np.float32(1e-9)  # (-1 + (a + 1) would round these to 0)
    for t, action in enumerate(actions):
        obs = gen.normal(size=(1, 2)).astype(np.float32)
        rb.add(obs, obs, action, np.zeros(1, np.float32), np.array([t == 59]), [{"TimeLimit.truncated": False}])
    dataset = replay_buffer_to_minari(rb, "test/unit-v0", "MountainCarContinuous-v0")
    np.testing.assert_array_equal(next(dataset.iterate_episodes()).actions, actions[:, 0])


def test_replay_npz_and_errors(minari_tmp, tmp_path, make_d4rl_arrays):
    data = make_d4rl_arrays(n_episodes=20, obs_dim=3, act_dim=1, seed=8)
    data["actions"] *= 2.0  # Pendulum bounds are [-2, 2]
    np.savez(tmp_path / "replay.npz", **data)
    dataset = replay_buffer_to_minari(tmp_path / "replay.npz", "test/replay-npz-v0", "Pendulum-v1")
    log = {
        "obs": data["observations"],
        "next_obs": data["next_observations"],
        "action": data["actions"],
        "reward": data["rewards"],
        "terminal": data["terminals"],
        "timeout": data["timeouts"],
    }
    assert_dataset_has(dataset, expected_episodes(log))
    from_npz = load_trajectories("test/replay-npz-v0")
    from_dict = load_trajectories(data, env=gym.make("Pendulum-v1"))
    for name in ("observations", "actions", "rewards", "returns_to_go", "episode_lengths", "terminations"):
        np.testing.assert_array_equal(getattr(from_npz, name), getattr(from_dict, name))

    with pytest.raises(DatasetError, match="does not exist"):
        replay_buffer_to_minari(tmp_path / "nope.npz", "test/nope-v0", "Pendulum-v1")
    with pytest.raises(DatasetError, match="does not exist"):
        replay_buffer_to_minari(tmp_path / "nope", "test/nope-v0", "Pendulum-v1")
    with pytest.raises(DatasetError, match=r"lacks the required key\(s\) \['timeouts'\]"):
        replay_buffer_to_minari(
            {k: v for k, v in data.items() if k != "timeouts"}, "test/nope-v0", "Pendulum-v1"
        )
    with pytest.raises(DatasetError, match="observations have shape"):
        replay_buffer_to_minari(data, "test/nope-v0", "Hopper-v5")
    with pytest.raises(DatasetError, match=r"Length mismatch between the arrays of the replay buffer: .*'rewards': 9"):
        replay_buffer_to_minari({**data, "rewards": data["rewards"][:9]}, "test/nope-v0", "Pendulum-v1")
    with pytest.raises(DatasetError, match=r"The replay buffer is empty \(0 steps\)"):
        replay_buffer_to_minari({k: v[:0] for k, v in data.items()}, "test/nope-v0", "Pendulum-v1")


def test_replay_data_the_loaders_would_refuse_is_refused_before_anything_is_written(minari_tmp, make_d4rl_arrays):
    """replay_buffer_to_minari applies the loaders' checks (flags of booleans or 0/1, 1-D rewards, finite numbers,
    the next observations' shape) and collect_dataset's action bounds, so it never writes a dataset that
    load_trajectories refuses or reads differently (a 0.5 terminal used to split an episode there)."""
    data = make_d4rl_arrays(n_episodes=6, obs_dim=3, act_dim=1, seed=3)
    data["actions"] = np.clip(data["actions"], -1.0, 1.0)

    def with_value(name, step, value):
        array = data[name].astype(np.float64 if name != "terminals" else np.float32).copy()
        array[step] = value
        return {**data, name: array}

    cases = [  # (data, message, whether load_trajectories(data) refuses it too)
        (with_value("terminals", 5, 0.5), r"terminals must hold booleans \(or 0/1\)", True),
        (with_value("rewards", 4, np.nan), r"rewards hold NaN/inf in 1 step\(s\), the first at step 4", True),
        (with_value("observations", 2, np.inf), r"observations hold NaN/inf .* at step 2", True),
        (with_value("observations", 2, 1e39), "beyond float32's range", True),
        (with_value("actions", 7, 7.0), r"action at step 7, \[7.0\], lies outside the env's action bounds.*clip or rescale",
         False),
        ({**data, "rewards": data["rewards"].reshape(-1, 1)}, r"rewards have shape \(\d+, 1\).*reshape\(-1\)", True),
        ({**data, "next_observations": data["next_observations"][:, :2]}, r"observations have shape \(2,\) per step",
         False),
    ]
    for bad, match, loader_refuses in cases:
        with pytest.raises(DatasetError, match=match):
            replay_buffer_to_minari(bad, "test/refused-v0", "Pendulum-v1")
        assert "test/refused-v0" not in minari.list_local_datasets()
        if loader_refuses:
            with pytest.raises(DatasetError):
                load_trajectories(bad)
    replay_buffer_to_minari(data, "test/accepted-v0", "Pendulum-v1")  # (the same data without the defect)


def test_a_minari_dataset_with_column_rewards_names_its_shape(minari_tmp):
    """(L, 1) rewards per episode (minari.create_dataset_from_buffers takes them) are refused with their shape and
    the fix, not called a damaged file that a rebuild would repair."""
    from minari.data_collector import EpisodeBuffer

    from sb3_drdt3.data._minari import write_dataset

    env = gym.make("Pendulum-v1")
    rng = np.random.default_rng(0)
    episodes = [EpisodeBuffer(id=i, observations=rng.normal(size=(6, 3)).astype(np.float32),
                              actions=rng.uniform(-2, 2, size=(5, 1)).astype(np.float32),
                              rewards=rng.normal(size=(5, 1)), terminations=np.zeros(5, bool),
                              truncations=np.eye(5, dtype=bool)[-1]) for i in range(2)]
    write_dataset("test/column-rewards-v0", episodes, env=env.spec, observation_space=env.observation_space,
                  action_space=env.action_space)
    with pytest.raises(DatasetError, match=r"rewards have shape \(5, 1\), expected \(5,\).*reshape\(-1\)"):
        load_trajectories("test/column-rewards-v0")


# ---------------------------------------------------------------------------- concatenation
def test_concatenate_datasets(minari_tmp):
    collect_dataset(
        "Pendulum-v1", None, "test/pend/a-v0", 250, seed=0, ref_min_score=-1500.0, ref_max_score=-150.0
    )
    collect_dataset("Pendulum-v1", None, "test/pend/b-v0", 130, seed=10)
    combined = concatenate_datasets(
        ["test/pend/a-v0", minari.load_dataset("test/pend/b-v0")], "test/pend/ab-v0"
    )
    assert combined.total_steps == 380
    assert combined.storage.metadata["combined_datasets"] == ["test/pend/a-v0", "test/pend/b-v0"]
    ab = load_trajectories("test/pend/ab-v0")
    a, b = load_trajectories("test/pend/a-v0"), load_trajectories("test/pend/b-v0")
    for name in ("observations", "actions", "rewards", "returns_to_go", "episode_lengths", "terminations"):
        np.testing.assert_array_equal(getattr(ab, name), np.concatenate([getattr(a, name), getattr(b, name)]))
    assert (ab.ref_min_score, ab.ref_max_score) == (-1500.0, -150.0)
    assert ab.make_env().spec.id == "Pendulum-v1"

    with pytest.raises(DatasetError, match="already exists"):
        concatenate_datasets(["test/pend/a-v0", "test/pend/b-v0"], "test/pend/ab-v0")
    collect_dataset("Hopper-v5", None, "test/hopper-v0", 20)
    with pytest.raises(DatasetError, match="different spaces"):
        concatenate_datasets(["test/pend/a-v0", "test/hopper-v0"], "test/mixed-v0")
    with pytest.raises(DatasetError, match="not in the local Minari store"):
        concatenate_datasets(["test/pend/a-v0", "test/absent-v0"], "test/mixed-v0")


def test_eval_env_spec_stored(minari_tmp):
    collect_dataset(
        "Pendulum-v1", None, "test/eval-v0", 30, eval_env=gym.make("Pendulum-v1", max_episode_steps=50)
    )
    buffer = load_trajectories("test/eval-v0")
    assert buffer.env_spec.max_episode_steps == 200
    assert buffer.eval_env_spec.max_episode_steps == 50
    assert buffer.make_env().spec.max_episode_steps == 50
    assert buffer.make_env(eval_env=False).spec.max_episode_steps == 200


def test_collect_with_a_sequence_model_carries_its_context(minari_tmp):
    """A stateful policy (here DT, which acts on its episode so far) records what it does in an SB3 rollout loop.

    Reference: the recurrent-policy loop of SB3's evaluate_policy on the model's wrapped VecEnv (state and
    episode_start passed back, rewards fed back by the wrapper), with the same reset seed.
    """
    from sb3_drdt3 import DT

    collect_dataset("Pendulum-v1", None, "test/pend/random-v0", 150, seed=0)
    model = DT("MlpSeqPolicy", gym.make("Pendulum-v1"), dataset="test/pend/random-v0", batch_size=16, context_len=4,
               seed=0, policy_kwargs=dict(embed_dim=16, n_heads=1, dropout=0.0))
    model.learn(3)
    short = gym.make("Pendulum-v1", max_episode_steps=15)  # 40 steps: episodes of 15, 15 and 10 steps
    dataset = collect_dataset(short, model, "test/pend/dt-v0", 40, seed=7, deterministic=True)
    recorded = [ep.actions for ep in dataset.iterate_episodes()]
    assert [len(a) for a in recorded] == [15, 15, 10]

    for i, actions in enumerate(recorded):  # episode i is reset with seed 7 + i
        venv = model.wrap_env(gym.make("Pendulum-v1", max_episode_steps=15))
        venv.seed(7 + i)
        obs, state, episode_start, expected = venv.reset(), None, np.ones(1, bool), []
        for _ in range(len(actions)):
            action, state = model.predict(obs, state=state, episode_start=episode_start, deterministic=True)
            obs, _, episode_start, _ = venv.step(action)
            expected.append(action[0])
        np.testing.assert_allclose(actions, np.array(expected), rtol=0, atol=1e-5)
    # (the check has teeth: acting as if every step began an episode gives other actions)
    first = next(dataset.iterate_episodes())
    first_step_only = [model.predict(o[None], deterministic=True)[0][0] for o in first.observations[:15]]
    assert np.abs(np.array(first_step_only) - first.actions).max() > 1e-3

    # A thin wrapper whose predict forwards **kwargs is called the SB3 way too (state and episode_start passed on;
    # rewards only to a predict that names them).
    class Wrapper:
        def predict(self, obs, rewards=None, **kwargs):
            return model.predict(obs, rewards=rewards, **kwargs)

    wrapped = collect_dataset(short, Wrapper(), "test/pend/wrapped-v0", 40, seed=7, deterministic=True)
    for ours, theirs in zip(wrapped.iterate_episodes(), recorded):
        np.testing.assert_array_equal(ours.actions, theirs)


class _PlainWrapper(gym.Wrapper):
    """A hand-written wrapper (no RecordConstructorArgs): gymnasium cannot recreate it, Minari cannot store it."""


class _InPlaceEnv(gym.Env):
    """Returns the same observation array every step, updated in place: ``[t, last action]``."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self) -> None:
        self._obs = np.zeros(2, np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._obs[:] = 0.0
        return self._obs, {}

    def step(self, action):
        self._obs[0] += 1.0
        self._obs[1] = float(action[0])
        return self._obs, 1.0, False, self._obs[0] >= 5, {}


def test_specs_are_checked_before_anything_is_collected(minari_tmp):
    """A spec Minari cannot store: the collection env's is dropped with a warning (as for an env without
    one); an eval env's raises, before the policy is called once."""
    calls = []

    def policy(obs):
        calls.append(1)
        return np.zeros(1, np.float32)

    with pytest.raises(DatasetError, match="has no spec"):
        collect_dataset("Pendulum-v1", policy, "test/evalnospec-v0", 50, eval_env=_InPlaceEnv())
    with pytest.raises(DatasetError, match="spec cannot be stored"):
        collect_dataset("Pendulum-v1", policy, "test/evalwrap-v0", 50, eval_env=_PlainWrapper(gym.make("Pendulum-v1")))
    with pytest.raises(DatasetError, match="eval_env='NoSuchEnv-v9'"):
        collect_dataset("Pendulum-v1", policy, "test/evalid-v0", 50, eval_env="NoSuchEnv-v9")
    assert calls == [] and minari.list_local_datasets() == {}

    with pytest.warns(UserWarning, match="no storable spec.*RecordConstructorArgs"):
        collect_dataset(_PlainWrapper(gym.make("Pendulum-v1")), policy, "test/wrapped-v0", 30)
    buffer = load_trajectories("test/wrapped-v0")
    assert buffer.n_steps == 30 and buffer.env_spec is None
    gym.register("Test/ClassEntryPoint-v0", entry_point=_InPlaceEnv, max_episode_steps=100)
    try:
        with pytest.warns(UserWarning, match="no storable spec"):
            collect_dataset("Test/ClassEntryPoint-v0", policy, "test/classentry-v0", 12)
    finally:
        gym.registry.pop("Test/ClassEntryPoint-v0")
    assert load_trajectories("test/classentry-v0").n_steps == 12


def test_observations_are_copied_from_an_env_that_reuses_its_array(minari_tmp):
    actions = [np.array([0.1 * (i + 1)], np.float32) for i in range(8)]
    it = iter(actions)
    collect_dataset(_InPlaceEnv(), lambda obs: next(it), "test/inplace-v0", 8, seed=0)
    first, second = minari.load_dataset("test/inplace-v0").iterate_episodes()
    expected = np.array([[t, 0.0 if t == 0 else 0.1 * t] for t in range(6)], np.float32)  # [t, last action]
    np.testing.assert_allclose(first.observations, expected, rtol=0, atol=1e-6)
    np.testing.assert_allclose(second.observations, [[0, 0], [1, 0.6], [2, 0.7], [3, 0.8]], rtol=0, atol=1e-6)


def test_collect_refuses_a_bad_seed_and_degenerate_reference_scores(minari_tmp):
    with pytest.raises(DatasetError, match="seed must be an int"):
        collect_dataset("Pendulum-v1", None, "test/seed-v0", 5, seed=None)
    for low, high in [(10.0, 10.0), (float("nan"), 1.0), (0.0, float("inf"))]:
        with pytest.raises(DatasetError, match="must be finite and differ"):
            collect_dataset("Pendulum-v1", None, "test/ref-v0", 5, ref_min_score=low, ref_max_score=high)


@pytest.mark.parametrize("value, match", [(5.0, "outside the action space bounds"), (float("nan"), "non-finite")])
def test_collect_refuses_actions_the_dataset_could_not_train_on(minari_tmp, value, match):
    """Pendulum's bounds are [-2, 2]: the env clips 5.0, but the dataset would store 5.0 (and NaN makes it
    unusable), so collection stops at the first such step, naming it, and writes nothing."""
    with pytest.raises(DatasetError, match=f"{match}.*"):
        collect_dataset("Pendulum-v1", lambda obs: np.array([value], np.float32), "test/bad-actions-v0", 5, seed=0)
    assert "test/bad-actions-v0" not in minari.list_local_datasets()
    collect_dataset("Pendulum-v1", lambda obs: np.array([2.0], np.float32), "test/edge-actions-v0", 5, seed=0)


class _MatrixActionEnv(gym.Env):
    """A Box action space of shape (2, 2): its bounds are checked per entry, as the actions are."""

    observation_space = gym.spaces.Box(-1, 1, (3,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (2, 2), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(3, np.float32), {}

    def step(self, action):
        self.t += 1
        return np.zeros(3, np.float32), -float(np.abs(action).sum()), False, self.t >= 5, {}


def test_collect_with_a_matrix_action_space(minari_tmp):
    collect_dataset(_MatrixActionEnv(), None, "test/matrix-v0", 10, seed=0)  # (random actions, inside the bounds)
    assert load_trajectories("test/matrix-v0").actions.shape == (10, 4)
    with pytest.raises(DatasetError, match="outside the action space bounds"):
        collect_dataset(_MatrixActionEnv(), lambda obs: np.array([[0.0, 0.0], [0.0, 1.5]], np.float32),
                        "test/matrix-outside-v0", 10, seed=0)
