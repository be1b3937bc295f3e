"""Build local Minari datasets: roll out a policy, convert a replay buffer, concatenate datasets.

Everything is written with ``minari.create_dataset_from_buffers`` from whole-array
``minari.data_collector.EpisodeBuffer`` objects, which does not need jax (``minari.DataCollector`` and
``EpisodeBuffer.add_step_data`` do).

Every build is all or nothing: the dataset is written into a hidden staging folder of the local
store and moved into place once complete (:func:`sb3_drdt3.data._minari.build_staged`), so an
interrupted build leaves nothing that Minari lists, and ``overwrite=True`` replaces an existing
dataset only when the new one is complete.

Reference scores: pass both ``ref_min_score`` and ``ref_max_score`` or neither. They are written to
the dataset metadata as given; Minari is never asked to estimate them (it would otherwise silently run
100 random-policy episodes for a missing ``ref_min_score``, or drop a lone ``ref_min_score``).
"""

from __future__ import annotations

import inspect
import os
import pathlib
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Union

import gymnasium as gym
import minari
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec
from minari.data_collector import EpisodeBuffer
from minari.dataset.minari_dataset import parse_dataset_id
from minari.namespace import create_namespace, list_local_namespaces

from sb3_drdt3.data._minari import (
    build_staged,
    check_new_dataset_id,
    check_ref_scores,
    env_specs,
    load_minari,
    split_flat_episodes,
    write_dataset,
)
from sb3_drdt3.data.buffer import check_float32_range
from sb3_drdt3.data.checks import (
    actions_outside,
    check_action_space,
    check_flags,
    check_step_arrays,
    same_structure,
)
from sb3_drdt3.data.d4rl import D4RL_REQUIRED_KEYS
from sb3_drdt3.data.errors import DatasetError
from sb3_drdt3.data.spaces import flatten_space

EnvLike = Union[str, gym.Env, EnvSpec]


def _make_env(env: EnvLike) -> gym.Env:
    if isinstance(env, (str, EnvSpec)):
        return gym.make(env)
    if isinstance(env, gym.Env):
        return env
    raise DatasetError(
        f"env must be a gymnasium Env, an env id or an EnvSpec, got {type(env).__name__}. A VecEnv is not "
        "supported here: pass a single environment (e.g. gym.make(env_id))."
    )


def _spec_problem(spec: EnvSpec) -> str | None:
    """Why Minari cannot store ``spec`` (its JSON form) or gym.make cannot rebuild it, or None when both can."""
    unrecreatable = [wrapper.name for wrapper in spec.additional_wrappers if wrapper.kwargs is None]
    if unrecreatable:
        return (
            f"the wrapper(s) {unrecreatable} do not inherit gymnasium.utils.RecordConstructorArgs, so gym.make "
            "cannot recreate them"
        )
    try:
        spec.to_json()
    except (ValueError, TypeError) as error:  # a wrapper without RecordConstructorArgs, a class entry point
        return str(error)
    return None


def _specs_to_store(gym_env: gym.Env, eval_env: EnvLike | None) -> tuple[EnvSpec | None, EnvSpec | None]:
    """The env specs a new dataset stores, checked before anything is collected or written.

    The collection env's spec is stored when Minari can store it; else the dataset stores none (it cannot
    recover its env) and a warning says why and how to fix it. ``eval_env`` is stored only as asked: an
    eval env whose spec is missing or cannot be stored raises (None: Minari uses the collection env's).

    :raises DatasetError: for an ``eval_env`` whose spec cannot be stored
    """
    spec, problem = gym_env.spec, None
    if spec is None:
        problem = "it was not built with gym.make"
    elif (reason := _spec_problem(spec)) is not None:
        spec, problem = None, f"its spec cannot be stored: {reason}"
    if problem is not None:
        warnings.warn(
            f"The environment has no storable spec ({problem}): the dataset cannot recover it. Build the env with "
            "gym.make(env_id) from an id registered with a string entry point, wrapped only in gymnasium "
            "wrappers (or ones inheriting gymnasium.utils.RecordConstructorArgs), to store its spec.",
            UserWarning,
            stacklevel=3,
        )
    if eval_env is None:
        return spec, None
    what = f"eval_env={eval_env!r}"
    if isinstance(eval_env, str):
        try:
            eval_spec = gym.spec(eval_env)
        except gym.error.Error as error:
            raise DatasetError(f"{what}: {error}. Pass a registered env id, an EnvSpec or a gym.make'd env.") from None
    elif isinstance(eval_env, EnvSpec):
        eval_spec = eval_env
    elif isinstance(eval_env, gym.Env):
        eval_spec = eval_env.spec
        if eval_spec is None:
            raise DatasetError(
                f"{what} has no spec (it was not built with gym.make), so it cannot be stored as the dataset's "
                "evaluation env. Pass gym.make(env_id, ...), its EnvSpec or its id."
            )
    else:
        raise DatasetError(f"eval_env must be an env id, an EnvSpec or a gymnasium Env, got {type(eval_env).__name__}.")
    if (reason := _spec_problem(eval_spec)) is not None:
        raise DatasetError(
            f"{what}: its spec cannot be stored as the dataset's evaluation env ({reason}). Register the env with "
            "a string entry point and wrap it only in gymnasium wrappers (or ones inheriting "
            "gymnasium.utils.RecordConstructorArgs)."
        )
    return spec, eval_spec


def _copy_obs(obs: Any) -> Any:
    """A copy of one observation (array or dict of arrays): an env may reuse and update its arrays in place."""
    if isinstance(obs, Mapping):
        return {key: _copy_obs(value) for key, value in obs.items()}
    return np.array(obs, copy=True)


def _stack_obs(observations: list[Any]) -> Any:
    """Stack a list of observations (arrays or dicts of arrays) into ``(T + 1, ...)`` arrays."""
    first = observations[0]
    if isinstance(first, Mapping):
        return {key: _stack_obs([obs[key] for obs in observations]) for key in first}
    return np.stack([np.asarray(obs) for obs in observations])


class _ModelActor:
    """Acts with ``model.predict`` through whole episodes, as SB3's ``evaluate_policy`` does.

    The state ``predict`` returns is passed back with ``episode_start`` (a recurrent policy such as
    sb3-contrib's RecurrentPPO, or a DRDT3/DT3/DT model, acts on its episode so far), and models whose
    ``predict`` takes ``rewards`` (this package's) get the previous step's reward.
    """

    def __init__(self, model: Any, deterministic: bool) -> None:
        self.model, self.deterministic = model, deterministic
        try:
            params = inspect.signature(model.predict).parameters
        except (TypeError, ValueError):  # (a predict without a signature: SB3's call)
            params = {"state": None, "episode_start": None}
        # (SB3 models take state and episode_start, and so does a wrapper's predict(*args, **kwargs); a duck-typed
        # predict(obs, deterministic) is called as it is)
        forwards = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
        self.takes_state = forwards or ("state" in params and "episode_start" in params)
        self.takes_rewards = "rewards" in params
        self.new_episode()

    def new_episode(self) -> None:
        self.state: Any = None
        self.episode_start = np.ones(1, dtype=bool)
        self.reward = 0.0

    def observe(self, reward: float) -> None:
        self.reward = float(reward)

    def __call__(self, obs: Any) -> Any:
        kwargs: dict[str, Any] = {"rewards": np.array([self.reward])} if self.takes_rewards else {}
        if self.takes_state:
            kwargs.update(state=self.state, episode_start=self.episode_start)
        action, state = self.model.predict(obs, deterministic=self.deterministic, **kwargs)
        if self.takes_state:
            self.state = state
        self.episode_start = np.zeros(1, dtype=bool)
        return action


def _make_actor(
    policy: Any, action_space: spaces.Box, deterministic: bool, seed: int
) -> Callable[[Any], Any]:
    if policy is None:
        action_space.seed(seed)
        return lambda _obs: action_space.sample()
    if hasattr(policy, "predict"):
        return _ModelActor(policy, deterministic)
    if callable(policy):
        return policy
    raise DatasetError(
        f"policy must have .predict(obs, deterministic=...) (an SB3 model), be a callable obs -> action, or be "
        f"None (uniform random actions), got {type(policy).__name__}."
    )


def _check_collected_action(action: np.ndarray, action_space: spaces.Box, bounds: tuple[np.ndarray, np.ndarray],
                            step: int) -> None:
    """Refuse a policy's action that the dataset could not be trained on: non-finite, or outside the action
    space's bounds (the env would clip it, but the dataset would keep what the policy returned).

    :param bounds: the action space's ``(low, high)`` as float64 arrays of its shape (computed once)
    """
    if not np.isfinite(action).all():
        raise DatasetError(
            f"The policy returned a non-finite action {action} at step {step}: the dataset would be unusable. "
            "Fix the policy (or its inputs) so that it returns finite actions."
        )
    if actions_outside(action, *bounds).any():
        raise DatasetError(
            f"The policy returned the action {action} at step {step}, outside the action space bounds "
            f"[{action_space.low}, {action_space.high}]: the env would clip it, but the dataset would store it "
            "as returned. Clip the policy's actions to the bounds (np.clip(action, low, high)), or rescale them."
        )


def collect_dataset(
    env: EnvLike,
    policy: Any,
    dataset_id: str,
    n_steps: int,
    *,
    seed: int = 0,
    deterministic: bool = False,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    description: str | None = None,
    eval_env: EnvLike | None = None,
    overwrite: bool = False,
    algorithm_name: str | None = None,
    verbose: int = 0,
    **minari_kwargs: Any,
) -> minari.MinariDataset:
    """Roll out ``policy`` for exactly ``n_steps`` environment steps and save a local Minari dataset.

    Episode ``i`` is reset with ``seed + i``. An episode ends on ``terminated`` or ``truncated``
    (a TimeLimit cut is a truncation); a trailing unfinished episode is kept and marked truncated.
    The env spec is stored, so ``minari.load_dataset(dataset_id).recover_environment()`` works.

    :param env: gymnasium Env, env id or EnvSpec (Box or Dict observations, Box actions)
    :param policy: SB3 model (``.predict(obs, state, episode_start, deterministic)``: its state is carried
        through each episode, so recurrent policies and DRDT3/DT3/DT models act as in ``evaluate_policy``),
        callable ``obs -> action``, or None for uniform random actions (``env.action_space.sample()``, seeded
        with ``seed``)
    :param dataset_id: new Minari id, e.g. ``"d4rl-local/hopper/medium-v0"``
    :param n_steps: number of environment steps to record
    :param seed: seed of the first episode reset (and of the random policy). It does not seed an SB3
        model's own sampling (``deterministic=False``): call
        ``stable_baselines3.common.utils.set_random_seed(seed)`` first for a reproducible stochastic policy.
    :param deterministic: passed to ``policy.predict``
    :param ref_min_score: reference random-policy return (both or neither, see module docstring)
    :param ref_max_score: reference expert return
    :param description: dataset description
    :param eval_env: environment to store as the evaluation env (None: the collection env)
    :param overwrite: replace an existing dataset with this id (once the new one is complete)
    :param algorithm_name: name of the behaviour policy's algorithm, stored in the metadata
    :param verbose: 1 prints progress (steps, episodes, mean return) every 10% of ``n_steps``
    :param minari_kwargs: other ``minari.create_dataset_from_buffers`` metadata (``author``, ``code_permalink``...)
    :return: the written dataset
    """
    if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
        raise DatasetError(f"n_steps must be a positive int, got {n_steps!r}.")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise DatasetError(f"seed must be an int (episode i is reset with seed + i), got {seed!r}.")
    check_ref_scores(ref_min_score, ref_max_score)
    check_new_dataset_id(dataset_id, overwrite)
    gym_env = _make_env(env)
    action_space = check_action_space(gym_env.action_space)
    flatten_space(gym_env.observation_space)
    env_spec, eval_spec = _specs_to_store(gym_env, eval_env)  # before collecting: a bad spec fails in seconds
    actor = _make_actor(policy, action_space, deterministic, seed)

    episodes: list[EpisodeBuffer] = []
    episode_seed = seed
    obs, _ = gym_env.reset(seed=episode_seed)
    ep_obs, ep_act, ep_rew, ep_term, ep_trunc = [_copy_obs(obs)], [], [], [], []

    def close_episode() -> None:
        episodes.append(
            EpisodeBuffer(
                id=len(episodes),
                seed=episode_seed,
                observations=_stack_obs(ep_obs),
                actions=np.asarray(ep_act, dtype=action_space.dtype),
                rewards=np.asarray(ep_rew, dtype=np.float64),
                terminations=np.asarray(ep_term, dtype=bool),
                truncations=np.asarray(ep_trunc, dtype=bool),
            )
        )

    report_every = max(int(n_steps) // 10, 1)
    start_time = time.perf_counter()
    bounds = (np.asarray(action_space.low, np.float64), np.asarray(action_space.high, np.float64))
    for step in range(int(n_steps)):
        if verbose and step and step % report_every == 0:
            returns = [float(np.sum(e.rewards)) for e in episodes]
            mean = f"{np.mean(returns):.1f}" if returns else "n/a"
            print(
                f"[collect_dataset {dataset_id}] {step}/{n_steps} steps, {len(episodes)} episodes, "
                f"mean return {mean}, {time.perf_counter() - start_time:.0f} s",
                flush=True,
            )
        action = np.asarray(actor(obs))
        if action.shape != action_space.shape:
            raise DatasetError(
                f"The policy returned an action of shape {action.shape}, but the action space {action_space} "
                f"needs {action_space.shape}. Return one action for one observation."
            )
        action = action.astype(action_space.dtype)
        _check_collected_action(action, action_space, bounds, step)
        obs, reward, terminated, truncated, _ = gym_env.step(action)
        if isinstance(actor, _ModelActor):
            actor.observe(reward)
        ep_obs.append(_copy_obs(obs))
        ep_act.append(action)
        ep_rew.append(float(reward))
        ep_term.append(bool(terminated))
        ep_trunc.append(bool(truncated))
        if terminated or truncated:
            close_episode()
            if step + 1 < n_steps:
                episode_seed += 1
                obs, _ = gym_env.reset(seed=episode_seed)
                if isinstance(actor, _ModelActor):
                    actor.new_episode()
                ep_obs, ep_act, ep_rew, ep_term, ep_trunc = [_copy_obs(obs)], [], [], [], []
            else:
                ep_act = []
    if ep_act:  # trailing unfinished episode: keep it, truncated
        ep_trunc[-1] = True
        close_episode()

    return write_dataset(
        dataset_id,
        episodes,
        env=env_spec,
        observation_space=gym_env.observation_space,
        action_space=action_space,
        eval_env=eval_spec,
        ref_min_score=ref_min_score,
        ref_max_score=ref_max_score,
        description=description,
        algorithm_name=algorithm_name,
        overwrite=overwrite,
        **minari_kwargs,
    )


# ---------------------------------------------------------------------------- replay buffers
def _load_replay_source(replay_buffer: Any) -> dict[str, Any]:
    """Flat, insertion-ordered arrays from an SB3 replay buffer (object/pickle) or D4RL-style npz/dict.

    The result's ``"sb3"`` says whether the source was an SB3 buffer (whose actions SB3's off-policy
    algorithms store scaled to [-1, 1]).
    """
    if isinstance(replay_buffer, (str, os.PathLike)):
        path = pathlib.Path(replay_buffer)
        if path.suffix.lower() == ".npz":
            if not path.exists():
                raise DatasetError(f"Replay buffer file {str(path)!r} does not exist. Check the path.")
            with np.load(path, allow_pickle=False) as data:
                return {**_from_d4rl_dict({k: data[k] for k in data.files}, str(path)), "sb3": False}
        if not path.exists() and not pathlib.Path(f"{path}.pkl").exists():
            raise DatasetError(
                f"Replay buffer file {str(path)!r} (nor {str(path)}.pkl) does not exist. Check the path "
                "(model.save_replay_buffer(path) writes path.pkl)."
            )
        from stable_baselines3.common.save_util import load_from_pkl

        replay_buffer = load_from_pkl(path)
    if isinstance(replay_buffer, Mapping):
        return {**_from_d4rl_dict(replay_buffer, None), "sb3": False}
    from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer

    if isinstance(replay_buffer, (ReplayBuffer, DictReplayBuffer)):
        return {**_from_sb3_buffer(replay_buffer), "sb3": True}
    raise DatasetError(
        f"replay_buffer must be an SB3 ReplayBuffer/DictReplayBuffer, the path of one saved with "
        f"model.save_replay_buffer, a D4RL-style .npz path or a dict of arrays; got {type(replay_buffer).__name__}."
    )


def _from_d4rl_dict(data: Mapping[str, Any], where: str | None) -> dict[str, Any]:
    missing = [k for k in D4RL_REQUIRED_KEYS if k not in data]
    if missing:
        raise DatasetError(
            f"{'The replay data' if where is None else repr(where)} lacks the required key(s) {missing}; present "
            f"keys: {sorted(data.keys())}. It needs {list(D4RL_REQUIRED_KEYS)} and preferably next_observations."
        )
    return {
        "observations": data["observations"],
        "next_observations": data.get("next_observations"),
        "actions": np.asarray(data["actions"]),
        "rewards": np.asarray(data["rewards"]),
        "terminals": np.asarray(data["terminals"]),  # (checked as flags by replay_buffer_to_minari)
        "timeouts": np.asarray(data["timeouts"]),
    }


def _from_sb3_buffer(buffer: Any) -> dict[str, Any]:
    if buffer.n_envs != 1:
        raise DatasetError(
            f"The replay buffer holds {buffer.n_envs} interleaved environments; only n_envs=1 buffers can be "
            "split into episodes in insertion order. Train with a single environment to record the buffer."
        )
    size = buffer.buffer_size if buffer.full else buffer.pos
    order = (np.arange(size) + buffer.pos) % buffer.buffer_size if buffer.full else np.arange(size)
    optimize = bool(getattr(buffer, "optimize_memory_usage", False))
    if optimize and buffer.full:
        # The oldest slot's observation was overwritten by the newest next_observation.
        warnings.warn(
            "optimize_memory_usage=True and the buffer is full: its oldest transition is dropped (its observation "
            "was overwritten).",
            UserWarning,
            stacklevel=3,
        )
        order = order[1:]

    def pick(array: Any) -> Any:
        if isinstance(array, Mapping):
            return {k: v[order, 0] for k, v in array.items()}
        return array[order, 0]

    observations = pick(buffer.observations)
    next_observations = None
    if not optimize:
        next_observations = pick(buffer.next_observations)
    dones = buffer.dones[order, 0].astype(bool)
    if getattr(buffer, "handle_timeout_termination", False):
        timeouts = buffer.timeouts[order, 0].astype(bool)
    else:
        warnings.warn(
            "The replay buffer has handle_timeout_termination=False, so truncations cannot be told from "
            "terminations: every episode end is recorded as a termination.",
            UserWarning,
            stacklevel=3,
        )
        timeouts = np.zeros_like(dones)
    return {
        "action_space": buffer.action_space,
        "observations": observations,
        "next_observations": next_observations,
        "actions": pick(buffer.actions).reshape(len(order), *buffer.action_space.shape),
        "rewards": buffer.rewards[order, 0],
        "terminals": dones & ~timeouts,
        "timeouts": timeouts,
    }


def _unscale_actions(actions: np.ndarray, action_space: spaces.Box, source: str) -> np.ndarray:
    """Map actions stored scaled to [-1, 1] back to the env's bounds, as SB3's ``policy.unscale_action``.

    SB3's off-policy algorithms (SAC, TD3, DDPG, TQC) store ``scale_action(action)`` in their replay buffer
    and step the env with ``low + 0.5 (a + 1) (high - low)``; this is that formula, clipped to the bounds
    (float32 rounding can put ``a = 1`` one ulp above ``high``, outside the Box). Bounds of exactly [-1, 1]
    keep the stored values bit for bit: there the map is the identity up to SB3's own float32 rounding.
    """
    low, high = action_space.low, action_space.high
    actions = np.asarray(actions)
    outside = actions_outside(actions, -np.ones_like(low), np.ones_like(high))
    if outside.any():
        step = int(np.argwhere(outside.reshape(len(actions), -1).any(axis=1))[0, 0])
        raise DatasetError(
            f"{source} has actions outside [-1, 1] (first at step {step}: {actions[step]}), so they are not SB3's "
            "scaled buffer actions (SAC/TD3/DDPG/TQC store scale_action(a) in [-1, 1]). If the buffer holds the env's "
            "own actions (filled by hand), pass actions_scaled=False."
        )
    if np.all(low == -1) and np.all(high == 1):
        return actions
    return np.clip(low + 0.5 * (actions + 1.0) * (high - low), low, high).astype(action_space.dtype)


def _slice(obs: Any, start: int, stop: int) -> Any:
    if isinstance(obs, Mapping):
        return {k: np.asarray(v[start:stop]) for k, v in obs.items()}
    return np.asarray(obs[start:stop])


def _concat(a: Any, b: Any) -> Any:
    if isinstance(a, Mapping):
        return {k: np.concatenate([a[k], b[k]]) for k in a}
    return np.concatenate([a, b])


def replay_buffer_to_minari(
    replay_buffer: Any,
    dataset_id: str,
    env: EnvLike,
    *,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    description: str | None = None,
    eval_env: EnvLike | None = None,
    overwrite: bool = False,
    algorithm_name: str | None = None,
    actions_scaled: bool | None = None,
    **minari_kwargs: Any,
) -> minari.MinariDataset:
    """Split a replay buffer into whole episodes in insertion order and save them as a Minari dataset.

    Episodes end where ``terminals | timeouts`` (SB3: ``dones``, with ``timeouts`` telling truncations);
    a trailing partial episode is kept, truncated. For a full (wrapped) SB3 buffer the oldest stored steps
    are kept as the first episode even though its beginning was overwritten. Without next observations
    (``optimize_memory_usage=True`` buffers, npz without ``next_observations``) an episode's final
    observation is unknown and its last observation is repeated (a warning says so).

    :param replay_buffer: SB3 ``ReplayBuffer``/``DictReplayBuffer`` (n_envs=1), the path of one saved with
        ``model.save_replay_buffer``, a D4RL-style ``.npz`` path or dict (``observations, actions, rewards,
        next_observations, terminals, timeouts``)
    :param dataset_id: new Minari id
    :param env: the environment the buffer was recorded on (id, Env or EnvSpec): its spec and spaces are stored
    :param ref_min_score: reference random-policy return (both or neither)
    :param ref_max_score: reference expert return
    :param description: dataset description
    :param eval_env: evaluation environment to store
    :param overwrite: replace an existing dataset with this id (once the new one is complete)
    :param algorithm_name: algorithm that filled the buffer
    :param actions_scaled: whether the stored actions are scaled to [-1, 1], as SB3's off-policy algorithms
        (SAC, TD3, DDPG, TQC) store them; they are then mapped back to the env's action bounds with SB3's
        ``unscale_action`` (the actions the env was stepped with, clipped to the bounds). None (default): True
        for an SB3 replay buffer (object or pickle), False for an npz/dict. Pass False for an SB3 buffer filled
        by hand with the env's own actions (actions outside [-1, 1] are an error under True, but ones inside it
        cannot be told apart).
    :param minari_kwargs: other ``minari.create_dataset_from_buffers`` metadata
    :return: the written dataset
    """
    check_ref_scores(ref_min_score, ref_max_score)
    check_new_dataset_id(dataset_id, overwrite)
    if actions_scaled is not None and not isinstance(actions_scaled, (bool, np.bool_)):
        raise DatasetError(f"actions_scaled must be True, False or None, got {actions_scaled!r}.")
    gym_env = _make_env(env)
    action_space = check_action_space(gym_env.action_space)
    observation_space = gym_env.observation_space
    flatten_space(observation_space)
    env_spec, eval_spec = _specs_to_store(gym_env, eval_env)
    data = _load_replay_source(replay_buffer)

    obs, next_obs = data["observations"], data["next_observations"]
    actions, rewards = data["actions"], data["rewards"]
    terminals, timeouts = data["terminals"], data["timeouts"]
    arrays = {"observations": obs, "actions": actions, "rewards": rewards, "terminals": terminals, "timeouts": timeouts}
    if next_obs is not None:
        arrays["next_observations"] = next_obs
    check_step_arrays(arrays, "the replay buffer", "fill it before converting it.")
    _check_obs_shape(obs, observation_space)
    if next_obs is not None:
        _check_obs_shape(next_obs, observation_space)
    terminals, timeouts, rewards = _checked_replay_steps(arrays)
    if actions.shape[1:] != action_space.shape:
        raise DatasetError(
            f"Replay actions have shape {actions.shape[1:]} per step but the env's action space {action_space} "
            f"has {action_space.shape}. Pass the environment the buffer was recorded on."
        )
    if data["sb3"] if actions_scaled is None else actions_scaled:
        recorded = data.get("action_space")
        if isinstance(recorded, spaces.Box) and not (
            np.array_equal(recorded.low, action_space.low) and np.array_equal(recorded.high, action_space.high)
        ):
            raise DatasetError(
                f"The replay buffer was recorded with action bounds [{recorded.low}, {recorded.high}] but the env has "
                f"[{action_space.low}, {action_space.high}]: its scaled actions would be mapped to the wrong bounds. "
                "Pass the environment the buffer was recorded on."
            )
        actions = _unscale_actions(actions, action_space, "The replay buffer")
    outside = actions_outside(np.asarray(actions, dtype=np.float64).reshape(len(actions), -1),
                              action_space.low.reshape(-1), action_space.high.reshape(-1))
    if outside.any():
        first = int(np.flatnonzero(outside.any(axis=1))[0])
        raise DatasetError(
            f"The replay data's action at step {first}, {np.asarray(actions[first]).tolist()}, lies outside the env's "
            f"action bounds [{action_space.low}, {action_space.high}] ({int(outside.any(axis=1).sum())} steps do): "
            "the dataset would store it as given. "
            + ("If they are SB3's scaled [-1, 1] actions, pass actions_scaled=True; else pass the environment the "
               "buffer was recorded on." if np.all(np.abs(np.asarray(actions, dtype=np.float64)) <= 1.0)
               else "Pass the environment the buffer was recorded on, or clip or rescale the actions first.")
        )
    if next_obs is None:
        warnings.warn(
            "The replay data has no next observations: each episode's final observation is unknown and is "
            "stored as a copy of its last observation.",
            UserWarning,
            stacklevel=2,
        )

    starts, ep_lengths, terminated, timed_out = split_flat_episodes(terminals, timeouts)
    episodes: list[EpisodeBuffer] = []
    for i, (start, length) in enumerate(zip(starts, ep_lengths)):
        stop = int(start + length)
        last = _slice(next_obs, stop - 1, stop) if next_obs is not None else _slice(obs, stop - 1, stop)
        term = np.zeros(int(length), dtype=bool)
        trunc = np.zeros(int(length), dtype=bool)
        term[-1] = terminated[i]
        trunc[-1] = timed_out[i] or not terminated[i]
        episodes.append(
            EpisodeBuffer(
                id=i,
                observations=_concat(_slice(obs, int(start), stop), last),
                actions=np.asarray(actions[start:stop], dtype=action_space.dtype),
                rewards=np.asarray(rewards[start:stop], dtype=np.float64),
                terminations=term,
                truncations=trunc,
            )
        )
    return write_dataset(
        dataset_id,
        episodes,
        env=env_spec,
        observation_space=observation_space,
        action_space=action_space,
        eval_env=eval_spec,
        ref_min_score=ref_min_score,
        ref_max_score=ref_max_score,
        description=description,
        algorithm_name=algorithm_name,
        overwrite=overwrite,
        **minari_kwargs,
    )


def _checked_replay_steps(arrays: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The replay data's termination and timeout flags as booleans and its rewards, after the loaders' own
    checks of every per-step array (flags of booleans or 0/1, 1-D rewards and flags, finite numbers within
    float32), so that no dataset is written that ``load_trajectories`` would refuse."""
    flags = []
    for name in ("terminals", "timeouts"):
        values = np.asarray(arrays[name])
        if values.ndim != 1:
            raise DatasetError(f"The replay data's {name} have shape {values.shape}: they must be 1-D (n_steps,); "
                               f"pass {name}.reshape(-1).")
        flags.append(check_flags(f"The replay data's {name}", values))
    rewards = np.asarray(arrays["rewards"])
    if rewards.ndim != 1:
        raise DatasetError(f"The replay data's rewards have shape {rewards.shape}: they must be 1-D (n_steps,); pass "
                           "rewards.reshape(-1).")
    for name, values in arrays.items():
        if name in ("terminals", "timeouts"):
            continue
        for key, part in (values.items() if isinstance(values, Mapping) else [(None, values)]):
            label = name if key is None else f"{name}[{key!r}]"
            part = np.asarray(part)
            if not (np.issubdtype(part.dtype, np.floating) or np.issubdtype(part.dtype, np.integer)):
                raise DatasetError(f"The replay data's {label} must be numeric, got dtype {part.dtype}.")
            bad = ~np.isfinite(part.reshape(len(part), -1)).all(axis=1)
            if bad.any():
                raise DatasetError(
                    f"The replay data's {label} hold NaN/inf in {int(bad.sum())} step(s), the first at step "
                    f"{int(np.flatnonzero(bad)[0])}: clean the buffer (drop or repair those steps) before converting it."
                )
            check_float32_range(f"The replay data's {label}", part)
    return flags[0], flags[1], rewards


def _check_obs_shape(obs: Any, space: spaces.Space) -> None:
    if isinstance(space, spaces.Dict):
        if not isinstance(obs, Mapping) or set(obs) != set(space.spaces):
            raise DatasetError(
                f"Replay observations have keys {sorted(obs) if isinstance(obs, Mapping) else 'none (an array)'} "
                f"but the env's observation space is {space}. Pass the environment the buffer was recorded on."
            )
        for key, sub in space.spaces.items():
            _check_obs_shape(obs[key], sub)
        return
    shape = np.asarray(obs).shape[1:] if not isinstance(obs, Mapping) else None
    if shape != tuple(space.shape):
        raise DatasetError(
            f"Replay observations have shape {shape} per step but the env's observation space {space} has "
            f"{space.shape}. Pass the environment the buffer was recorded on."
        )


# ---------------------------------------------------------------------------- concatenation
def concatenate_datasets(
    datasets: Sequence[str | minari.MinariDataset],
    new_dataset_id: str,
    *,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    description: str | None = None,
    overwrite: bool = False,
) -> minari.MinariDataset:
    """Concatenate whole Minari datasets into a new local one (D4RL "medium-expert" style).

    Uses ``minari.combine_datasets`` (which works without jax). The new dataset keeps the reference scores
    and evaluation env spec of the first dataset unless ``ref_min_score``/``ref_max_score`` are given.

    :param datasets: ids (in the local store) or :class:`minari.MinariDataset` objects, in order
    :param new_dataset_id: id of the new dataset
    :param ref_min_score: override the first dataset's reference random-policy return (both or neither)
    :param ref_max_score: override the first dataset's reference expert return
    :param description: description of the new dataset
    :param overwrite: replace an existing dataset with this id (once the new one is complete)
    :return: the new dataset, with metadata ``combined_datasets`` listing the sources
    """
    check_ref_scores(ref_min_score, ref_max_score)
    if isinstance(datasets, (str, minari.MinariDataset)) or len(datasets) == 0:
        raise DatasetError(
            "datasets must be a non-empty list of Minari dataset ids or MinariDataset objects."
        )
    loaded = [load_minari(d) if isinstance(d, str) else d for d in datasets]
    for d in loaded:
        if not isinstance(d, minari.MinariDataset):
            raise DatasetError(
                f"Cannot concatenate a {type(d).__name__}: pass Minari dataset ids or MinariDataset."
            )
        if d.total_episodes != d.storage.total_episodes:
            raise DatasetError(
                f"Dataset {d.id!r} is a filtered view ({d.total_episodes} of {d.storage.total_episodes} episodes); "
                "concatenate_datasets copies whole datasets. Write the selected episodes to a dataset first."
            )
    first = loaded[0]
    for d in loaded[1:]:
        if not (
            same_structure(first.observation_space, d.observation_space)
            and first.action_space == d.action_space
        ):
            raise DatasetError(
                f"Datasets {first.id!r} and {d.id!r} have different spaces ({first.observation_space}, "
                f"{first.action_space}) vs ({d.observation_space}, {d.action_space}); only datasets of the same "
                "environment can be concatenated."
            )
    if ref_min_score is None:
        metadata = first.storage.metadata
        ref_min_score, ref_max_score = metadata.get("ref_min_score"), metadata.get("ref_max_score")
    check_new_dataset_id(new_dataset_id, overwrite)
    update: dict[str, Any] = {}
    if ref_min_score is not None and ref_max_score is not None:
        update["ref_min_score"] = float(ref_min_score)
        update["ref_max_score"] = float(ref_max_score)
    eval_spec = env_specs(first)[1]
    if eval_spec is not None:
        update["eval_env_spec"] = eval_spec.to_json()
    if description is not None:
        update["description"] = description

    def build() -> None:  # runs in a staging store (build_staged): all or nothing
        namespace = parse_dataset_id(new_dataset_id)[0]
        if namespace is not None and namespace not in list_local_namespaces():
            create_namespace(namespace)
        try:
            combined = minari.combine_datasets(loaded, new_dataset_id)
        except ValueError as error:
            raise DatasetError(
                f"Minari refused to combine {[d.id for d in loaded]}: {error}. Only datasets of the same "
                "environment (same env spec up to max_episode_steps) can be concatenated."
            ) from error
        if update:
            combined.storage.update_metadata(update)

    return build_staged(new_dataset_id, build, overwrite=overwrite)
