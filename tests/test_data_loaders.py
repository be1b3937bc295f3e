"""load_trajectories: the same data from every kind of source, and the errors for bad sources."""

from __future__ import annotations

import warnings

import gymnasium as gym
import h5py
import minari
import numpy as np
import pytest
from gymnasium import spaces
from minari.data_collector import EpisodeBuffer

from sb3_drdt3.data import DatasetError, TrajectoryBuffer, load_trajectories

OBS_SPACE = spaces.Box(-np.inf, np.inf, (4,), np.float32)
ACT_SPACE = spaces.Box(-1.0, 1.0, (2,), np.float32)


def write_minari_from_flat(dataset_id: str, data: dict) -> minari.MinariDataset:
    """Write flat D4RL arrays as a Minari dataset with Minari's own API (brute-force episode split)."""
    buffers, start = [], 0
    n = len(data["rewards"])
    for t in range(n):
        if data["terminals"][t] or data["timeouts"][t] or t == n - 1:
            length = t + 1 - start
            terminations = np.zeros(length, bool)
            truncations = np.zeros(length, bool)
            terminations[-1] = data["terminals"][t]
            truncations[-1] = not data["terminals"][t]
            buffers.append(
                EpisodeBuffer(
                    observations=np.concatenate(
                        [data["observations"][start : t + 1], data["next_observations"][t : t + 1]]
                    ),
                    actions=data["actions"][start : t + 1],
                    rewards=data["rewards"][start : t + 1],
                    terminations=terminations,
                    truncations=truncations,
                )
            )
            start = t + 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return minari.create_dataset_from_buffers(
            dataset_id, buffers, observation_space=OBS_SPACE, action_space=ACT_SPACE
        )


ARRAYS = (
    "observations",
    "actions",
    "rewards",
    "returns_to_go",
    "timesteps",
    "episode_starts",
    "episode_lengths",
    "episode_returns",
    "terminations",
    "obs_mean",
    "obs_std",
)


def assert_same_buffers(a: TrajectoryBuffer, b: TrajectoryBuffer) -> None:
    for name in ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        np.testing.assert_array_equal(x, y, err_msg=name)
    assert a.max_timestep == b.max_timestep
    for x, y in zip(
        a.sample(256, 6, rng=np.random.default_rng(0)), b.sample(256, 6, rng=np.random.default_rng(0))
    ):
        np.testing.assert_array_equal(x, y)


def test_same_data_from_every_source(minari_tmp, tmp_path, make_d4rl_arrays):
    data = make_d4rl_arrays(n_episodes=40, seed=2)
    from_dict = load_trajectories(data)

    np.savez(tmp_path / "data.npz", **data)
    with h5py.File(tmp_path / "data.hdf5", "w") as file:
        for key, value in data.items():
            file.create_dataset(key, data=value)
    write_minari_from_flat("test/flat-v0", data)

    sources = [
        tmp_path / "data.npz",
        str(tmp_path / "data.hdf5"),
        "test/flat-v0",
        minari.load_dataset("test/flat-v0"),
    ]
    for source in sources:
        assert_same_buffers(from_dict, load_trajectories(source))
    # The Minari dataset directory works too.
    assert_same_buffers(from_dict, load_trajectories(minari_tmp / "test" / "flat-v0"))
    minari_buffer = load_trajectories("test/flat-v0")
    assert minari_buffer.dataset_id == "test/flat-v0"
    assert minari_buffer.action_space == ACT_SPACE
    # Episode list (T + 1 observations, Minari flag names) gives the same buffer too.
    episodes = [
        {
            "observations": e.observations,
            "actions": e.actions,
            "rewards": e.rewards,
            "terminations": e.terminations,
            "truncations": e.truncations,
        }
        for e in minari.load_dataset("test/flat-v0").iterate_episodes()
    ]
    assert_same_buffers(from_dict, load_trajectories(episodes))


def test_direct_hdf5_read_matches_minari_iteration(minari_tmp, make_d4rl_arrays):
    data = make_d4rl_arrays(n_episodes=25, seed=3)
    dataset = write_minari_from_flat("test/iter-v0", data)
    episodes = [
        {
            "observations": e.observations,
            "actions": e.actions,
            "rewards": e.rewards,
            "terminations": e.terminations,
        }
        for e in dataset.iterate_episodes()
    ]
    reference = TrajectoryBuffer.from_episodes(episodes, dataset.observation_space, dataset.action_space)
    assert_same_buffers(reference, load_trajectories(dataset))


def test_trailing_unfinished_episode_is_truncated(make_d4rl_arrays):
    data = make_d4rl_arrays(n_episodes=5, seed=4, trailing=True)
    buffer = load_trajectories(data)
    assert buffer.n_episodes == 5 and not buffer.terminations[-1]
    data = make_d4rl_arrays(n_episodes=5, seed=4, trailing=False)
    assert load_trajectories(data).n_episodes == 5


def test_env_spaces_used_and_checked(make_d4rl_arrays):
    data = make_d4rl_arrays(n_episodes=5, obs_dim=3, act_dim=1, seed=5)
    env = gym.make("Pendulum-v1")
    buffer = load_trajectories(data, env=env)
    assert buffer.observation_space == env.observation_space
    assert buffer.action_space == env.action_space
    assert buffer.env_spec is not None and buffer.env_spec.id == "Pendulum-v1"
    assert buffer.make_env().spec.id == "Pendulum-v1"
    with pytest.raises(
        DatasetError,
        match=r"observations with 3 features but the environment's observation space Box.*\(11,\)",
    ):
        load_trajectories(
            make_d4rl_arrays(n_episodes=5, obs_dim=3, act_dim=1, seed=5), env=gym.make("Hopper-v5")
        )


def test_minari_dataset_checked_against_env(minari_tmp, make_d4rl_arrays):
    write_minari_from_flat("test/check-v0", make_d4rl_arrays(n_episodes=5, seed=6))
    with pytest.raises(
        DatasetError, match=r"'test/check-v0' has observation space .*\(4,\).* environment has .*\(3,\)"
    ):
        load_trajectories("test/check-v0", env=gym.make("Pendulum-v1"))


def test_discrete_minari_dataset(minari_tmp):
    buffers = [
        EpisodeBuffer(
            observations=np.zeros((4, 4), np.float32),
            actions=np.array([0, 1, 0]),
            rewards=np.ones(3),
            terminations=np.array([False, False, True]),
            truncations=np.zeros(3, bool),
        )
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers(
            "test/discrete-v0", buffers, observation_space=OBS_SPACE, action_space=spaces.Discrete(2)
        )
    with pytest.raises(DatasetError, match="DRDT3 needs a continuous Box action space"):
        load_trajectories("test/discrete-v0")


def test_id_not_in_local_store(minari_tmp):
    with pytest.raises(DatasetError) as info:
        load_trajectories("mujoco/hopper/medium-v0")
    message = str(info.value)
    assert "not in the local Minari store" in message
    assert str(minari_tmp) in message
    assert "minari download mujoco/hopper/medium-v0" in message and "download=True" in message
    assert "network" in message and "collect_dataset" in message


@pytest.mark.parametrize("name", ["missing.hdf5", "missing.npz", "missing.h5"])
def test_missing_file(tmp_path, name):
    path = tmp_path / name
    with pytest.raises(DatasetError, match=f"{name}.*does not exist"):
        load_trajectories(path)


def test_missing_directory_is_a_path_error_not_a_store_lookup(tmp_path, minari_tmp):
    for source in (tmp_path / "my_datasets" / "pendulum", "./my_datasets/pendulum", str(tmp_path / "absent")):
        with pytest.raises(DatasetError, match=r"does not exist\. Check the path") as info:
            load_trajectories(source)
        assert "local Minari store" not in str(info.value)


def test_file_without_required_keys(tmp_path, make_d4rl_arrays):
    data = make_d4rl_arrays(n_episodes=3)
    partial = {k: data[k] for k in ("observations", "actions", "terminals")}
    np.savez(tmp_path / "partial.npz", **partial)
    with h5py.File(tmp_path / "partial.hdf5", "w") as file:
        for key, value in partial.items():
            file.create_dataset(key, data=value)
    for path in (tmp_path / "partial.npz", tmp_path / "partial.hdf5"):
        with pytest.raises(DatasetError) as info:
            load_trajectories(path)
        message = str(info.value)
        assert "['rewards', 'timeouts']" in message
        assert "present keys: ['actions', 'observations', 'terminals']" in message
        assert str(path) in message
    with pytest.raises(DatasetError, match=r"lacks the required key\(s\) \['rewards', 'timeouts'\]"):
        load_trajectories(partial)


def test_unknown_source_type():
    with pytest.raises(DatasetError, match="Cannot load trajectories from a int"):
        load_trajectories(3)


def test_directory_that_is_not_a_dataset(tmp_path):
    with pytest.raises(DatasetError, match="not a Minari dataset"):
        load_trajectories(tmp_path)


def test_vec_env_accepted(make_d4rl_arrays):
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv([lambda: gym.make("Pendulum-v1")])
    buffer = load_trajectories(make_d4rl_arrays(n_episodes=4, obs_dim=3, act_dim=1), env=venv)
    assert buffer.env_spec.id == "Pendulum-v1"
    with pytest.raises(DatasetError, match="observations with 4 features"):
        load_trajectories(make_d4rl_arrays(n_episodes=4, obs_dim=4, act_dim=1), env=venv)
