"""Load offline datasets (Minari, D4RL-style arrays or files, lists of episodes) into a TrajectoryBuffer.

Spaces of sources that carry none (D4RL dicts/files, episode lists): when ``env`` is given its
observation and action spaces are used (flat observations must then follow the
:mod:`sb3_drdt3.data.spaces` order); otherwise the observation space is inferred as
``Box(-inf, inf, (obs_dim,))`` and the action space as the Box spanned by the data's per-dimension
min/max (see :meth:`TrajectoryBuffer.check_env` for how such an inferred space is checked).
"""

from __future__ import annotations

import os
import pathlib
import zipfile
import zlib
from collections.abc import Mapping, Sequence
from typing import Any, Union

import gymnasium as gym
import h5py
import minari
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec

from sb3_drdt3.data._minari import (
    check_ref_scores,
    damaged_dataset_error,
    env_specs,
    load_minari,
    open_minari,
    split_flat_episodes,
)
from sb3_drdt3.data.buffer import TrajectoryBuffer, check_float32_range
from sb3_drdt3.data.checks import check_action_space, check_actions_within, check_flags, check_step_arrays
from sb3_drdt3.data.d4rl import D4RL_REQUIRED_KEYS
from sb3_drdt3.data.errors import DatasetError
from sb3_drdt3.data.spaces import flat_dim, flatten_observation, flatten_space, observation_leaves

#: File suffixes read as D4RL-style files.
FILE_SUFFIXES: tuple[str, ...] = (".hdf5", ".h5", ".npz")

Source = Union[str, os.PathLike, minari.MinariDataset, Mapping, Sequence]


def _env_spaces(env: Any) -> tuple[spaces.Space, spaces.Space, EnvSpec | None]:
    if not (hasattr(env, "observation_space") and hasattr(env, "action_space")):
        raise DatasetError(
            f"env must be a gymnasium Env or an SB3 VecEnv (with observation_space and action_space), got "
            f"{type(env).__name__}. Create it with gym.make(env_id)."
        )
    spec = None
    if isinstance(env, gym.Env):
        spec = env.spec
    elif hasattr(env, "get_attr"):
        try:
            spec = env.get_attr("spec", indices=[0])[0]
        except Exception:  # a VecEnv whose sub-envs do not expose a spec
            spec = None
    return env.observation_space, env.action_space, spec


def load_trajectories(
    source: Source,
    env: gym.Env | Any | None = None,
    *,
    seed: int | None = 0,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
) -> TrajectoryBuffer:
    """Load an offline dataset into a :class:`TrajectoryBuffer`.

    :param source: one of

        - a Minari dataset id (``"mujoco/hopper/medium-v0"``) in the local store, a
          :class:`minari.MinariDataset`, or the directory of a Minari dataset;
        - a D4RL-style dict of flat ``(N, ...)`` arrays ``observations, actions, rewards, terminals,
          timeouts`` (optional ``next_observations``), or the path of a ``.hdf5``/``.h5``/``.npz`` file
          holding them. An episode ends where ``terminals`` or ``timeouts`` is True; trailing steps form a
          final truncated episode;
        - a list of episode dicts (see :meth:`TrajectoryBuffer.from_episodes`).
    :param env: gymnasium Env or SB3 VecEnv; when given the dataset is checked against its spaces
        (:meth:`TrajectoryBuffer.check_env`; every action must lie within the env's bounds, as
        training requires), and sources without spaces take the env's spaces
    :param seed: seed of the buffer's sampling generator
    :param ref_min_score: override/provide the reference score of the random policy
    :param ref_max_score: override/provide the reference score of the expert policy
    :return: the buffer
    :raises DatasetError: for every kind of bad input (message names the fix)
    """
    env_obs_space = env_act_space = env_spec = None
    if env is not None:
        env_obs_space, env_act_space, env_spec = _env_spaces(env)
        check_action_space(env_act_space)
        flatten_space(env_obs_space)
    kwargs: dict[str, Any] = {"seed": seed}

    if isinstance(source, minari.MinariDataset):
        buffer = _from_minari(source, seed=seed)
    elif isinstance(source, (str, os.PathLike)):
        path = pathlib.Path(source).expanduser()
        if path.is_dir():
            data_path = path / "data" if (path / "data" / "metadata.json").exists() else path
            if not (data_path / "metadata.json").exists():
                raise DatasetError(
                    f"{str(path)!r} is a directory but not a Minari dataset (no metadata.json in it or in "
                    "its data/ folder). Pass a Minari dataset id, a Minari dataset directory, or a "
                    ".hdf5/.h5/.npz file."
                )
            buffer = _from_minari(open_minari(data_path), seed=seed)
        elif path.suffix.lower() in FILE_SUFFIXES or path.is_file():
            arrays = _read_file(path)
            buffer = _from_flat_arrays(arrays, env_obs_space, env_act_space, env_spec, str(path), kwargs)
        elif isinstance(source, os.PathLike) or str(source).startswith(("/", ".", "~")):
            # (a path, not a Minari id: ids look like "namespace/name-v0" and name the local store's folders)
            raise DatasetError(
                f"{str(source)!r} does not exist. Check the path (a Minari dataset directory or a .hdf5/.h5/.npz "
                "file), or pass a Minari dataset id such as 'mujoco/hopper/medium-v0'."
            )
        else:
            buffer = _from_minari(load_minari(str(source)), seed=seed)
    elif isinstance(source, Mapping):
        buffer = _from_flat_arrays(source, env_obs_space, env_act_space, env_spec, None, kwargs)
    elif isinstance(source, Sequence):
        buffer = TrajectoryBuffer.from_episodes(
            source, observation_space=env_obs_space, action_space=env_act_space, env_spec=env_spec, **kwargs
        )
    else:
        raise DatasetError(
            f"Cannot load trajectories from a {type(source).__name__}. Pass a Minari dataset id or "
            "MinariDataset, a D4RL-style dict of arrays or .hdf5/.h5/.npz path, or a list of episode dicts."
        )

    if ref_min_score is not None:
        buffer.ref_min_score = float(ref_min_score)
    if ref_max_score is not None:
        buffer.ref_max_score = float(ref_max_score)
    if ref_min_score is not None or ref_max_score is not None:
        check_ref_scores(buffer.ref_min_score, buffer.ref_max_score)  # (what the overrides leave: both, usable)
    if env is not None:
        buffer.check_env(env_obs_space, env_act_space)
        check_actions_within(buffer.actions, env_act_space)  # as the model refuses them
    return buffer


# ---------------------------------------------------------------------------- Minari
def _from_minari(dataset: minari.MinariDataset, *, seed: int | None) -> TrajectoryBuffer:
    observation_space = dataset.observation_space
    action_space = check_action_space(dataset.action_space)
    flatten_space(observation_space)  # unsupported observation spaces fail before reading anything
    metadata = dataset.storage.metadata
    env_spec, eval_env_spec = env_specs(dataset)
    kwargs = dict(
        observation_space=observation_space,
        action_space=action_space,
        ref_min_score=metadata.get("ref_min_score"),
        ref_max_score=metadata.get("ref_max_score"),
        env_spec=env_spec,
        eval_env_spec=eval_env_spec,
        dataset_id=dataset.id,
        seed=seed,
    )
    if dataset.total_episodes == 0:
        raise DatasetError(
            f"The Minari dataset {dataset.id!r} has no episodes: there is nothing to learn from. "
            "Collect data first, e.g. with sb3_drdt3.data.collect_dataset."
        )
    if getattr(dataset.storage, "FORMAT", None) == "hdf5":
        arrays = _read_minari_hdf5(dataset, observation_space, action_space)
        return TrajectoryBuffer(*arrays, **kwargs)
    try:
        episodes = [
            {
                "observations": episode.observations,
                "actions": episode.actions,
                "rewards": episode.rewards,
                "terminations": _last_only(episode.terminations),
            }
            for episode in dataset.iterate_episodes()
        ]
    except (OSError, KeyError, ValueError, IndexError) as error:  # pyarrow's errors subclass these
        raise damaged_dataset_error(dataset, str(dataset.storage.data_path), error) from error
    return TrajectoryBuffer.from_episodes(episodes, **kwargs)


def _last_only(flags: np.ndarray) -> np.ndarray:
    """Minari episodes are trusted to end where their last step says; earlier flags are ignored."""
    out = np.zeros(len(flags), dtype=bool)
    if len(flags):
        out[-1] = bool(flags[-1])
    return out


def _read_minari_hdf5(
    dataset: minari.MinariDataset, observation_space: spaces.Space, action_space: spaces.Box
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Read a Minari HDF5 storage straight into preallocated flat arrays.

    Skips ``infos`` and avoids per-episode Python objects, so 1M steps load in seconds and only the
    final arrays (plus one episode at a time) are held in memory.
    """
    file_path = pathlib.Path(dataset.storage.data_path) / "main_data.hdf5"
    try:
        return _read_minari_hdf5_file(dataset, file_path, observation_space, action_space)
    except DatasetError:
        raise
    except KeyError as error:  # a missing episode group or dataset: h5py says "object 'x' doesn't exist"
        raise damaged_dataset_error(dataset, str(file_path), error) from error
    except (OSError, ValueError, TypeError) as error:  # not HDF5, truncated, unreadable
        raise damaged_dataset_error(dataset, str(file_path), error) from error


def _read_minari_hdf5_file(
    dataset: minari.MinariDataset, file_path: pathlib.Path, observation_space: spaces.Space, action_space: spaces.Box
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    leaves = observation_leaves(observation_space)
    widths = [int(np.prod(box.shape)) for _, box in leaves]
    offsets = np.concatenate([[0], np.cumsum(widths)])
    obs_dim = flat_dim(observation_space)
    act_dim = int(np.prod(action_space.shape))
    with h5py.File(file_path, "r") as file:
        groups = [file[f"episode_{int(i)}"] for i in dataset.episode_indices]
        lengths = np.array([group["rewards"].shape[0] for group in groups], dtype=np.int64)
        n_steps = int(lengths.sum())
        observations = np.empty((n_steps, obs_dim), dtype=np.float32)
        actions = np.empty((n_steps, act_dim), dtype=np.float32)
        rewards = np.empty(n_steps, dtype=np.float32)
        terminations = np.zeros(len(groups), dtype=bool)
        start = 0
        for e, (group, length) in enumerate(zip(groups, lengths)):
            stop = start + int(length)
            for (path, _), lo, hi in zip(leaves, offsets[:-1], offsets[1:]):
                node = group["observations"]
                for key in path:
                    node = node[key]
                if node.shape[0] != length + 1:
                    raise DatasetError(
                        f"Minari dataset {dataset.id!r}, episode {int(dataset.episode_indices[e])}: observations"
                        f"{''.join(f'[{k!r}]' for k in path)} have {node.shape[0]} rows, expected "
                        f"{length + 1} (steps + 1). The dataset is corrupt: rebuild it."
                    )
                observations[start:stop, lo:hi] = node[:length].reshape(length, -1)
            action_node = group["actions"]
            if action_node.shape[0] != length:
                raise DatasetError(
                    f"Minari dataset {dataset.id!r}, episode {int(dataset.episode_indices[e])}: {action_node.shape[0]} "
                    f"actions for {length} rewards. The dataset is corrupt: rebuild it."
                )
            actions[start:stop] = action_node[()].reshape(length, -1)
            if group["rewards"].shape != (length,):
                raise DatasetError(
                    f"Minari dataset {dataset.id!r}, episode {int(dataset.episode_indices[e])}: rewards have shape "
                    f"{group['rewards'].shape}, expected ({length},) (one number per step): it was built from "
                    f"rewards of shape {group['rewards'].shape[1:]} per step. Build it again from 1-D rewards "
                    "(rewards.reshape(-1) where each step has one)."
                )
            rewards[start:stop] = group["rewards"][()]
            terminations[e] = bool(group["terminations"][length - 1]) if length else False
            start = stop
    return observations, actions, rewards, lengths, terminations


# ---------------------------------------------------------------------------- D4RL-style arrays
def _read_file(path: pathlib.Path) -> dict[str, Any]:
    if not path.exists():
        raise DatasetError(
            f"Dataset file {str(path)!r} does not exist (resolved to {str(path.resolve())!r}). Check the path."
        )
    suffix = path.suffix.lower()
    wanted = (*D4RL_REQUIRED_KEYS, "next_observations")
    if suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as data:
                present = list(data.files)
                _check_required(present, str(path))
                return {key: data[key] for key in present if key in wanted}
        except DatasetError:
            raise
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as error:
            raise _corrupt_file(path, error, "np.savez(path, observations=..., actions=..., rewards=..., "
                                "terminals=..., timeouts=...)") from error
    if suffix in (".hdf5", ".h5"):
        try:
            with h5py.File(path, "r") as file:
                present = list(file.keys())
                _check_required(present, str(path))
                return {key: _read_h5_node(file[key]) for key in present if key in wanted}
        except DatasetError:
            raise
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise _corrupt_file(path, error, "h5py (one dataset per key: observations, actions, rewards, "
                                "terminals, timeouts)") from error
    raise DatasetError(f"Unsupported dataset file type {suffix!r} for {str(path)!r}: use .hdf5, .h5 or .npz.")


def _corrupt_file(path: pathlib.Path, error: BaseException, writer: str) -> DatasetError:
    return DatasetError(
        f"Dataset file {str(path)!r} cannot be read ({type(error).__name__}: {error}): it is truncated, corrupt "
        f"or not a {path.suffix} file (a copy or download that stopped early, or an interrupted write). Get "
        f"an intact copy, or write it again with {writer}."
    )


def _read_h5_node(node: Any) -> Any:
    if isinstance(node, h5py.Group):
        return {key: _read_h5_node(node[key]) for key in node.keys()}
    return node[()]


def _check_required(present: Sequence[str], where: str | None) -> None:
    missing = [key for key in D4RL_REQUIRED_KEYS if key not in present]
    if missing:
        hint = ""
        if any(str(key).startswith("episode_") for key in present):
            hint = " It looks like a Minari main_data.hdf5: pass the Minari dataset id or directory instead."
        raise DatasetError(
            f"{'The dataset dict' if where is None else repr(where)} lacks the required key(s) {missing}; "
            f"present keys: {sorted(map(str, present))}. A D4RL-style dataset needs {list(D4RL_REQUIRED_KEYS)} "
            f"(use timeouts=np.zeros_like(terminals) if no episode was truncated).{hint}"
        )


def _from_flat_arrays(
    data: Mapping[str, Any],
    observation_space: spaces.Space | None,
    action_space: spaces.Space | None,
    env_spec: EnvSpec | None,
    where: str | None,
    kwargs: dict[str, Any],
) -> TrajectoryBuffer:
    _check_required(list(data.keys()), where)
    raw_obs = data["observations"]
    if isinstance(raw_obs, Mapping):
        if observation_space is None:
            observation_space = spaces.Dict(
                {
                    k: spaces.Box(-np.inf, np.inf, np.asarray(v).shape[1:], np.float32)
                    for k, v in raw_obs.items()
                }
            )
        check_float32_range("observations", raw_obs)
        observations = flatten_observation({k: np.asarray(v) for k, v in raw_obs.items()}, observation_space)
    else:
        observations = np.asarray(raw_obs)
    actions = np.asarray(data["actions"])
    rewards = np.asarray(data["rewards"])
    terminals = np.asarray(data["terminals"])
    timeouts = np.asarray(data["timeouts"])
    source = "the dataset dict" if where is None else repr(where)
    arrays = {"observations": observations, "actions": actions, "rewards": rewards, "terminals": terminals,
              "timeouts": timeouts}
    if data.get("next_observations") is not None:
        arrays["next_observations"] = data["next_observations"]
    n = check_step_arrays(
        arrays, source, "there is nothing to learn from. Collect data first, e.g. with sb3_drdt3.data.collect_dataset."
    )
    for name, flags in (("terminals", terminals), ("timeouts", timeouts)):
        if flags.ndim != 1:
            raise DatasetError(f"{name} must be a 1-D (N,) array, got shape {flags.shape}.")
    terminals = check_flags("terminals", terminals)
    timeouts = check_flags("timeouts", timeouts)
    if action_space is not None and actions.ndim >= 2:
        actions = actions.reshape(n, -1)
    if observation_space is not None and not isinstance(raw_obs, Mapping) and observations.ndim > 2:
        observations = observations.reshape(n, -1)
    _check_env_dims(observations, actions, observation_space, action_space, where)
    _, episode_lengths, terminated, _ = split_flat_episodes(terminals, timeouts)
    return TrajectoryBuffer(
        observations,
        actions,
        rewards,
        episode_lengths,
        terminated,
        observation_space=observation_space,
        action_space=action_space,
        env_spec=env_spec,
        dataset_id=where,
        **kwargs,
    )


def _check_env_dims(
    observations: np.ndarray,
    actions: np.ndarray,
    observation_space: spaces.Space | None,
    action_space: spaces.Space | None,
    where: str | None,
) -> None:
    """Name the environment when flat data does not fit the env's spaces taken as the dataset's."""
    what = "The dataset dict" if where is None else repr(where)
    fix = "Pass the environment the data was recorded with (or no env to infer the spaces from the data)."
    if observation_space is not None and observations.ndim == 2:
        dim = flat_dim(observation_space)
        if observations.shape[1] != dim:
            raise DatasetError(
                f"{what} has observations with {observations.shape[1]} features but the environment's "
                f"observation space {observation_space} flattens to {dim}. {fix}"
            )
    if action_space is not None and actions.ndim == 2:
        dim = int(np.prod(action_space.shape))
        if actions.shape[1] != dim:
            raise DatasetError(
                f"{what} has actions with {actions.shape[1]} dimensions but the environment's action space "
                f"{action_space} has {dim}. {fix}"
            )
