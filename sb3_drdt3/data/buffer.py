"""In-memory offline trajectory storage and vectorised sampling of K-step windows."""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec

from sb3_drdt3.data.checks import actions_outside, check_action_space, check_flags, same_structure
from sb3_drdt3.data.d4rl import d4rl_normalized_score
from sb3_drdt3.data.errors import DatasetError
from sb3_drdt3.data.spaces import flat_dim, flatten_observation, flatten_space

#: Floor added to the observation standard deviation (as in Decision Transformer).
OBS_STD_EPS = 1e-6


class TrajectoryBatch(NamedTuple):
    """A batch of ``B`` windows of ``K`` consecutive steps, left-padded (raw, unnormalised values).

    The real steps of a window occupy its LAST positions; padding (zeros, ``mask`` False) comes first,
    so the newest step of every window is at position ``K - 1``.

    :param states: ``(B, K, obs_dim)`` float32 flat observations
    :param actions: ``(B, K, act_dim)`` float32 actions
    :param returns_to_go: ``(B, K)`` float32 undiscounted return-to-go of each step
    :param timesteps: ``(B, K)`` int64 0-based index of each step within its episode
    :param mask: ``(B, K)`` bool, True on real steps, False on padding
    """

    states: np.ndarray
    actions: np.ndarray
    returns_to_go: np.ndarray
    timesteps: np.ndarray
    mask: np.ndarray


def _spec_id(spec: EnvSpec | None) -> str | None:
    return None if spec is None else spec.id


def _chunked_mean_std(x: np.ndarray, chunk: int = 1 << 16) -> tuple[np.ndarray, np.ndarray]:
    """Per-column float64 mean and (population) std of ``x (N, d)``, two passes over row chunks.

    Avoids materialising a float64 copy of the whole array.
    """
    n = len(x)
    total = np.zeros(x.shape[1], dtype=np.float64)
    for i in range(0, n, chunk):
        total += x[i : i + chunk].sum(axis=0, dtype=np.float64)
    mean = total / n
    squares = np.zeros(x.shape[1], dtype=np.float64)
    for i in range(0, n, chunk):
        centred = x[i : i + chunk].astype(np.float64) - mean
        squares += np.einsum("ij,ij->j", centred, centred)
    return mean, np.sqrt(squares / n)


_FLOAT32_MAX = float(np.finfo(np.float32).max)


def check_float32_range(name: str, values: Any, where: str = "") -> None:
    """Raise a DatasetError where finite values (arrays, or dicts of them) lie beyond float32's range.

    The buffer keeps float32 copies, in which such values would become inf. ``where``: e.g. " of episode 3".
    """
    if isinstance(values, Mapping):
        for key, value in values.items():
            check_float32_range(f"{name}[{key!r}]", value, where)
        return
    array = np.asarray(values)
    if array.dtype.kind != "f" or array.dtype.itemsize <= 4:
        return
    beyond = np.isfinite(array) & (np.abs(array) > _FLOAT32_MAX)
    if beyond.any():
        rows = beyond.reshape(len(array), -1).any(axis=1) if array.ndim else beyond.reshape(1)
        first = int(np.flatnonzero(rows)[0])
        raise DatasetError(
            f"{name}{where} have {int(beyond.sum())} value(s) beyond float32's range (|x| > 3.4e38), which the "
            f"buffer would store as inf; the first at step {first}: {array[first] if array.ndim else array}. "
            "Rescale or clean the data before loading it."
        )


def _check_finite(name: str, array: np.ndarray, episode_starts: np.ndarray) -> None:
    finite = np.isfinite(array)
    if finite.all():
        return
    bad_rows = ~finite.reshape(len(array), -1).all(axis=1)
    first = int(np.flatnonzero(bad_rows)[0])
    episode = int(np.searchsorted(episode_starts, first, side="right") - 1)
    n_bad = int((~finite).sum())
    raise DatasetError(
        f"{name} contain {n_bad} NaN/inf value(s) in {int(bad_rows.sum())} step(s); the first at step {first} "
        f"(episode {episode}, timestep {first - int(episode_starts[episode])}). Clean the data (drop or repair "
        "those steps/episodes) before loading it."
    )


class TrajectoryBuffer:
    """Offline dataset of whole episodes, stored as contiguous arrays of all steps concatenated.

    Build it with :func:`sb3_drdt3.data.load_trajectories` or :meth:`from_episodes`.

    Arrays (``N`` steps, ``E`` episodes):

    - ``observations`` ``(N, obs_dim)`` float32, flattened (see :mod:`sb3_drdt3.data.spaces`)
    - ``actions`` ``(N, act_dim)`` float32
    - ``rewards`` ``(N,)`` float32
    - ``returns_to_go`` ``(N,)`` float32, undiscounted: ``g_t = sum_{t' >= t} r_t'`` within the episode
    - ``timesteps`` ``(N,)`` int64, 0-based index of each step in its episode
    - ``episode_starts``, ``episode_lengths`` ``(E,)`` int64
    - ``episode_returns`` ``(E,)`` float64
    - ``terminations`` ``(E,)`` bool, True when the episode ended by termination (not truncation)

    :param observations: ``(N, obs_dim)`` flat observations (already flattened)
    :param actions: ``(N, act_dim)`` actions
    :param rewards: ``(N,)`` rewards
    :param episode_lengths: ``(E,)`` number of steps of each episode, in storage order
    :param terminations: ``(E,)`` whether each episode ended by termination
    :param observation_space: the ORIGINAL observation space (Box or Dict). None: inferred as
        ``Box(-inf, inf, (obs_dim,), float32)``
    :param action_space: continuous Box action space. None: inferred as the Box spanned by the data's
        per-dimension min/max (``check_env`` then only requires the data to lie within the env's bounds)
    :param ref_min_score: return of the reference random policy (for :meth:`normalized_score`)
    :param ref_max_score: return of the reference expert policy
    :param env_spec: spec of the environment the data was collected with
    :param eval_env_spec: spec of the environment to evaluate on (None: use ``env_spec``)
    :param dataset_id: name of the dataset
    :param seed: seed of the internal generator used by :meth:`sample` when no ``rng`` is passed
    """

    def __init__(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        episode_lengths: np.ndarray,
        terminations: np.ndarray,
        observation_space: spaces.Space | None = None,
        action_space: spaces.Space | None = None,
        *,
        ref_min_score: float | None = None,
        ref_max_score: float | None = None,
        env_spec: EnvSpec | None = None,
        eval_env_spec: EnvSpec | None = None,
        dataset_id: str | None = None,
        seed: int | None = 0,
    ) -> None:
        observations = np.asarray(observations)
        actions = np.asarray(actions)
        rewards = np.asarray(rewards)
        episode_lengths = np.asarray(episode_lengths)
        terminations = np.asarray(terminations)

        if episode_lengths.ndim != 1 or terminations.ndim != 1:
            raise DatasetError(
                f"episode_lengths and terminations must be 1-D (one entry per episode), got shapes "
                f"{episode_lengths.shape} and {terminations.shape}."
            )
        if len(episode_lengths) == 0 or observations.shape[0] == 0:
            raise DatasetError(
                f"The dataset{'' if dataset_id is None else ' ' + repr(dataset_id)} is empty "
                f"({observations.shape[0]} steps, {len(episode_lengths)} episodes): there is nothing to learn "
                "from. Collect data first, e.g. with sb3_drdt3.data.collect_dataset."
            )
        if observations.ndim != 2 or observations.shape[1] == 0:
            fix = ("For a one-number observation pass observations.reshape(-1, 1)." if observations.ndim == 1 else
                   "Flatten structured or image observations with sb3_drdt3.data.flatten_observation first.")
            raise DatasetError(
                f"observations must be a 2-D (n_steps, obs_dim) array of flattened observations with obs_dim >= 1, "
                f"got shape {observations.shape}. {fix}"
            )
        if actions.ndim != 2 or actions.shape[1] == 0:
            raise DatasetError(
                f"actions must be a 2-D (n_steps, act_dim) array with act_dim >= 1, got shape {actions.shape}. For a "
                "one-number action pass actions.reshape(-1, 1)."
            )
        if rewards.ndim != 1:
            raise DatasetError(f"rewards must be a 1-D (n_steps,) array, got shape {rewards.shape}. Pass one reward "
                               "per step: rewards.reshape(-1) for a (n_steps, 1) array.")
        n_steps = observations.shape[0]
        if actions.shape[0] != n_steps or rewards.shape[0] != n_steps:
            raise DatasetError(
                f"Length mismatch: observations has {n_steps} steps, actions {actions.shape[0]}, rewards "
                f"{rewards.shape[0]}. All per-step arrays must have the same length."
            )
        if len(terminations) != len(episode_lengths):
            raise DatasetError(
                f"Length mismatch: {len(episode_lengths)} episode lengths but {len(terminations)} "
                "termination flags. Give one of each per episode."
            )
        if not np.issubdtype(episode_lengths.dtype, np.integer):
            raise DatasetError(
                f"episode_lengths must be an integer array, got dtype {episode_lengths.dtype}. Pass "
                "episode_lengths.astype(np.int64) if they are whole numbers."
            )
        if np.any(episode_lengths <= 0):
            raise DatasetError(
                f"episode_lengths must be positive, got {episode_lengths[:10]}... Drop empty episodes."
            )
        if int(episode_lengths.sum()) != n_steps:
            raise DatasetError(
                f"Length mismatch: episode lengths sum to {int(episode_lengths.sum())} but there are {n_steps} "
                "steps. Give the lengths of all stored episodes, in order."
            )
        if terminations.dtype != np.bool_:
            raise DatasetError(f"terminations must be a bool array, got dtype {terminations.dtype}.")

        self.episode_lengths = episode_lengths.astype(np.int64)
        self.episode_starts = np.concatenate([[0], np.cumsum(self.episode_lengths)[:-1]]).astype(np.int64)
        for name, array in (("observations", observations), ("actions", actions), ("rewards", rewards)):
            if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
                raise DatasetError(f"{name} must be numeric, got dtype {array.dtype}.")
            check_float32_range(name, array)  # (finite values that would be inf in the float32 copies below)
            _check_finite(name, array, self.episode_starts)

        # Spaces
        self._observation_space_inferred = observation_space is None
        if observation_space is None:
            observation_space = spaces.Box(-np.inf, np.inf, (observations.shape[1],), np.float32)
        dim = flat_dim(observation_space)  # raises DatasetError for unsupported spaces
        if dim != observations.shape[1]:
            raise DatasetError(
                f"observations have {observations.shape[1]} features but the observation space "
                f"{observation_space} flattens to {dim}. Pass the observation space the data was recorded with."
            )
        self._action_space_inferred = action_space is None
        if action_space is None:
            if np.issubdtype(actions.dtype, np.integer):
                raise DatasetError(
                    f"actions are integers ({actions.dtype}), which look like discrete action ids: DRDT3 needs a "
                    "continuous (Box) action space. If they are continuous values, pass actions.astype(np.float32), "
                    "or load them with the env (load_trajectories(data, env)) so its Box action space applies."
                )
            action_space = spaces.Box(
                actions.min(axis=0).astype(np.float32),
                actions.max(axis=0).astype(np.float32),
                dtype=np.float32,
            )
        action_space = check_action_space(action_space)
        if int(np.prod(action_space.shape)) != actions.shape[1]:
            raise DatasetError(
                f"actions have {actions.shape[1]} dimensions but the action space {action_space} has "
                f"{int(np.prod(action_space.shape))}. Pass the action space the data was recorded with."
            )

        self.observation_space = observation_space
        self.action_space = action_space
        self.flat_observation_space = flatten_space(observation_space)

        self.observations = np.ascontiguousarray(observations, dtype=np.float32)
        self.actions = np.ascontiguousarray(actions, dtype=np.float32)
        self.rewards = np.ascontiguousarray(rewards, dtype=np.float32)
        self.terminations = terminations.astype(bool)

        self.action_low = np.asarray(action_space.low, dtype=np.float32).reshape(-1)
        self.action_high = np.asarray(action_space.high, dtype=np.float32).reshape(-1)
        if not self._action_space_inferred:
            outside = actions_outside(self.actions, self.action_low, self.action_high)
            if outside.any():
                warnings.warn(
                    f"{int(outside.any(axis=1).sum())} step(s) have actions outside the action space bounds "
                    f"[{self.action_low}, {self.action_high}] (first at step {int(np.flatnonzero(outside.any(axis=1))[0])}). "
                    "They are kept as they are.",
                    UserWarning,
                    stacklevel=2,
                )

        # Per-step derived quantities (vectorised over episodes).
        episode_ends = self.episode_starts + self.episode_lengths
        rewards64 = self.rewards.astype(np.float64)
        self._step_episode_end = np.repeat(episode_ends, self.episode_lengths)  # (N,) exclusive end
        # A reversed cumulative sum within each episode (differences of one cumulative sum over the whole dataset
        # would lose an episode's small rewards after an earlier episode's large ones); one 2-D sum per distinct
        # episode length, so a million short episodes cost no Python loop over episodes
        rtg64 = np.empty(n_steps, dtype=np.float64)
        with np.errstate(over="ignore", invalid="ignore"):
            for length in np.unique(self.episode_lengths).tolist():
                index = self.episode_starts[self.episode_lengths == length, None] + np.arange(length)  # (E_L, L)
                rtg64[index] = np.cumsum(rewards64[index][:, ::-1], axis=1)[:, ::-1]
            self.returns_to_go = rtg64.astype(np.float32)
        if not np.isfinite(self.returns_to_go).all():
            first = int(np.flatnonzero(~np.isfinite(self.returns_to_go))[0])
            raise DatasetError(
                f"The returns-to-go overflow float32: the rewards from step {first} to its episode's end sum beyond "
                "3.4e38. Rescale the rewards before loading the data."
            )
        self.timesteps = np.arange(n_steps, dtype=np.int64) - np.repeat(
            self.episode_starts, self.episode_lengths
        )
        self.episode_returns = np.add.reduceat(rewards64, self.episode_starts)

        mean, std = _chunked_mean_std(self.observations)
        self.obs_mean = mean.astype(np.float32)
        self.obs_std = (std + OBS_STD_EPS).astype(np.float32)

        self.ref_min_score = None if ref_min_score is None else float(ref_min_score)
        self.ref_max_score = None if ref_max_score is None else float(ref_max_score)
        self.env_spec = env_spec
        self.eval_env_spec = eval_env_spec
        self.dataset_id = dataset_id
        self.seed(seed)

    # ------------------------------------------------------------------ properties
    @property
    def n_episodes(self) -> int:
        """Number of episodes ``E``."""
        return len(self.episode_lengths)

    @property
    def n_steps(self) -> int:
        """Number of steps ``N``."""
        return self.observations.shape[0]

    @property
    def obs_dim(self) -> int:
        """Size of a flat observation."""
        return self.observations.shape[1]

    @property
    def act_dim(self) -> int:
        """Size of an action."""
        return self.actions.shape[1]

    @property
    def max_timestep(self) -> int:
        """Largest timestep in the data plus one (the length of the longest episode)."""
        return int(self.episode_lengths.max())

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_episodes(
        cls,
        episodes: Sequence[Mapping[str, Any]],
        observation_space: spaces.Space | None = None,
        action_space: spaces.Space | None = None,
        **kwargs: Any,
    ) -> TrajectoryBuffer:
        """Build a buffer from a list of episode dicts.

        Each episode dict holds:

        - ``observations``: ``(T, ...)`` or ``(T + 1, ...)`` rows (the extra final observation is dropped),
          an array, or a dict of arrays for Dict observation spaces
        - ``actions`` ``(T, ...)``, ``rewards`` ``(T,)``
        - optionally ``terminations``/``truncations`` (Minari names) or ``terminals``/``timeouts`` (D4RL names),
          ``(T,)`` bool: the episode counts as terminated when the flag of its last step is True; without any
          flag it counts as truncated. A termination flag before the last step is an error.

        :param episodes: the episodes, in order
        :param observation_space: original observation space; None: a Box (or Dict of Boxes, matching the
            data) with infinite bounds
        :param action_space: continuous Box; None: inferred from the data min/max (see class docstring)
        :param kwargs: forwarded to the constructor (``ref_min_score``, ``env_spec``, ``seed``...)
        """
        if isinstance(episodes, Mapping) or not isinstance(episodes, Sequence):
            raise DatasetError(
                f"episodes must be a list of episode dicts, got {type(episodes).__name__}. For flat D4RL-style "
                "arrays use sb3_drdt3.data.load_trajectories."
            )
        if len(episodes) == 0:
            raise DatasetError(
                "The list of episodes is empty: there is nothing to learn from. Collect data first, e.g. with "
                "sb3_drdt3.data.collect_dataset."
            )
        inferred = observation_space is None  # (then from episode 0, once it is checked to be an episode)
        obs_parts, act_parts, rew_parts, lengths, terms = [], [], [], [], []
        act_shape = None if action_space is None else tuple(action_space.shape)
        for i, episode in enumerate(episodes):
            if not isinstance(episode, Mapping):
                raise DatasetError(f"Episode {i} is a {type(episode).__name__}, expected a dict of arrays.")
            missing = [k for k in ("observations", "actions", "rewards") if k not in episode]
            if missing:
                raise DatasetError(
                    f"Episode {i} lacks the key(s) {missing} (it has {sorted(episode.keys())}). Each episode needs "
                    "'observations', 'actions' and 'rewards'."
                )
            if observation_space is None:
                observation_space = _infer_observation_space(episode["observations"])
            rewards = np.asarray(episode["rewards"])
            if rewards.ndim != 1:
                raise DatasetError(f"Episode {i}: rewards must be 1-D (T,), got shape {rewards.shape}.")
            length = len(rewards)
            if length == 0:
                raise DatasetError(f"Episode {i} has 0 steps. Drop empty episodes before loading.")
            actions = np.asarray(episode["actions"])
            if act_shape is None:
                act_shape = tuple(actions.shape[1:])
            if actions.ndim == 0 or actions.shape[0] != length:
                raise DatasetError(
                    f"Length mismatch in episode {i}: rewards has {length} steps, so actions must have {length} "
                    f"rows, got shape {actions.shape}."
                )
            if actions.shape[1:] != act_shape:
                hint = " (for 1-D actions pass actions.reshape(-1, 1))" if actions.ndim == 1 and act_shape == (1,) else ""
                raise DatasetError(
                    f"Episode {i}'s actions have shape {actions.shape}: each step's action must have shape "
                    f"{act_shape}{' (the action space)' if action_space is not None else ' (as in episode 0)'}{hint}."
                )
            check_float32_range("observations", episode["observations"], f" of episode {i}")
            obs = flatten_observation(episode["observations"], observation_space)
            if obs.ndim != 2 or obs.shape[0] not in (length, length + 1):
                raise DatasetError(
                    f"Length mismatch in episode {i}: {length} rewards/actions, so observations must have "
                    f"{length} or {length + 1} rows, got {obs.shape[0] if obs.ndim == 2 else 1}."
                )
            term_key = (
                "terminations"
                if "terminations" in episode
                else "terminals"
                if "terminals" in episode
                else None
            )
            terminated = False
            if term_key is not None:
                flags = np.asarray(episode[term_key])
                if flags.shape != (length,):
                    raise DatasetError(
                        f"Length mismatch in episode {i}: {term_key} has shape {flags.shape}, expected ({length},)."
                    )
                flags = check_flags(f"Episode {i}'s {term_key}", flags)
                if flags[:-1].any():
                    raise DatasetError(
                        f"Episode {i} has {term_key}=True at step {int(np.flatnonzero(flags[:-1])[0])}, before its "
                        f"last step ({length - 1}). Split it into separate episodes at every termination."
                    )
                terminated = bool(flags[-1])
            for trunc_key in ("truncations", "timeouts"):
                if trunc_key not in episode:
                    continue
                flags = np.asarray(episode[trunc_key])
                if flags.shape != (length,):
                    raise DatasetError(
                        f"Length mismatch in episode {i}: {trunc_key} has shape {flags.shape}, expected ({length},)."
                    )
                if flags[:-1].astype(bool).any():
                    # (else two episodes would be merged: returns-to-go and timesteps would run across the cut)
                    raise DatasetError(
                        f"Episode {i} has {trunc_key}=True at step {int(np.flatnonzero(flags[:-1])[0])}, before its "
                        f"last step ({length - 1}). Split it into separate episodes at every truncation."
                    )
            obs_parts.append(obs[:length])
            act_parts.append(actions.reshape(length, -1))
            rew_parts.append(rewards)
            lengths.append(length)
            terms.append(terminated)
        buffer = cls(
            np.concatenate(obs_parts),
            np.concatenate(act_parts),
            np.concatenate(rew_parts),
            np.asarray(lengths, dtype=np.int64),
            np.asarray(terms, dtype=bool),
            observation_space=observation_space,
            action_space=action_space,
            **kwargs,
        )
        # (a space inferred from the arrays, as for flat arrays: it fits an env of as many flat features)
        buffer._observation_space_inferred = inferred
        return buffer

    # ------------------------------------------------------------------ sampling
    def seed(self, seed: int | None = None) -> None:
        """Reset the internal random generator used by :meth:`sample` when no ``rng`` is given."""
        self._rng = np.random.default_rng(seed)

    def sample(
        self, batch_size: int, context_len: int, rng: np.random.Generator | None = None, align: str = "start"
    ) -> TrajectoryBatch:
        """Sample ``batch_size`` windows of ``context_len`` (``K``) consecutive steps of one episode.

        ``align="start"`` (Decision Transformer's sampling): the window start is uniform over all ``N``
        step indices; a window starting at step ``t`` of an episode of length ``L`` covers steps
        ``[t, min(t + K, L))``. Every step is equally often a window's first step, so a loss over all
        real positions weighs the steps alike, but the newest step (what DRDT3's diffusion loss trains
        on, as the paper's refiner sees only the last coarse action) is never one of an episode's first
        ``K - 1`` steps and is its last step ``K`` times as often as any other (in an episode of
        ``L >= K`` steps; in a shorter one every window ends at its last step, the only newest step).

        ``align="end"``: the newest step is uniform over all ``N`` step indices; a window ending at step
        ``t`` covers steps ``[max(t - K + 1, 0), t]`` of its episode, so short windows lie at episode
        starts, as an episode's first ``K - 1`` steps look when acting.

        Short windows are left-padded with zeros (``mask`` False), so the newest step sits at position
        ``K - 1``.

        :param batch_size: ``B``
        :param context_len: ``K``
        :param rng: generator to draw from; None uses the buffer's own (see :meth:`seed`)
        :param align: ``"start"`` or ``"end"``: which end of the window is drawn uniformly
        :return: a :class:`TrajectoryBatch` of raw (unnormalised) values
        """
        if align not in ("start", "end"):
            raise DatasetError(f"align must be 'start' or 'end', got {align!r}.")
        for name, value in (("batch_size", batch_size), ("context_len", context_len)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise DatasetError(f"{name} must be a positive int, got {value!r}.")
        if rng is not None and not callable(getattr(rng, "integers", None)):  # (a Generator, or one like it)
            raise DatasetError(f"rng must be a np.random.Generator (np.random.default_rng(seed)) or None, got "
                               f"{type(rng).__name__}.")
        rng = self._rng if rng is None else rng
        k = int(context_len)
        drawn = rng.integers(0, self.n_steps, size=int(batch_size))  # (B,) the window's first or newest step
        if align == "start":
            lengths = np.minimum(self._step_episode_end[drawn] - drawn, k)  # (B,)
            first = drawn
        else:
            lengths = np.minimum(self.timesteps[drawn] + 1, k)  # (B,)
            first = drawn - lengths + 1
        pad = k - lengths  # (B,)
        positions = np.arange(k)  # (K,)
        mask = positions[None, :] >= pad[:, None]  # (B, K)
        index = first[:, None] + positions[None, :] - pad[:, None]  # (B, K), < 0 only on padding
        index = np.where(mask, index, first[:, None])
        pad_mask = ~mask

        states = self.observations[index]  # (B, K, obs_dim)
        actions = self.actions[index]  # (B, K, act_dim)
        returns_to_go = self.returns_to_go[index]  # (B, K)
        timesteps = self.timesteps[index]  # (B, K)
        states[pad_mask] = 0.0
        actions[pad_mask] = 0.0
        returns_to_go[pad_mask] = 0.0
        timesteps[pad_mask] = 0
        return TrajectoryBatch(states, actions, returns_to_go, timesteps, mask)

    # ------------------------------------------------------------------ environment
    def _describe(self) -> str:
        return "The dataset" if self.dataset_id is None else f"The dataset {self.dataset_id!r}"

    def check_env(self, observation_space: spaces.Space, action_space: spaces.Space) -> None:
        """Check that an environment's spaces match the dataset's.

        Observation spaces must have the same type, the same Dict keys (recursively) and the same leaf
        shapes (bounds are not compared). The action space must be a continuous Box with the same shape
        and, when the dataset stores an action space, the same bounds; when the dataset's action space was
        inferred from the data, the data only has to lie within the env's bounds.

        :param observation_space: the env's observation space (``env.observation_space``)
        :param action_space: the env's action space
        :raises DatasetError: naming both spaces and how to fix the mismatch
        """
        fix = (
            "Evaluate/train on the environment the dataset was collected with (buffer.make_env() recovers it "
            "when the dataset stores its spec), or load a dataset collected on this environment."
        )
        if not isinstance(action_space, spaces.Box):
            raise DatasetError(
                f"DRDT3 needs a continuous Box action space, but the environment has {action_space} "
                f"(the dataset has {self.action_space}). {fix}"
            )
        check_action_space(action_space)
        flatten_space(observation_space)  # raises DatasetError for unsupported observation spaces
        # Data without spaces (flat arrays, episode dicts of arrays) has inferred flat Boxes: it fits an env whose
        # spaces flatten to as many numbers (flat observations of a Dict env, as load_trajectories(data, env) reads them)
        if self._observation_space_inferred and not isinstance(self.observation_space, spaces.Dict):
            fits = flat_dim(self.observation_space) == flat_dim(observation_space)
        else:
            fits = same_structure(self.observation_space, observation_space)
        if not fits:
            raise DatasetError(
                f"{self._describe()} has observation space {self.observation_space} but the environment has "
                f"{observation_space} (shapes or Dict keys differ). {fix}"
            )
        if self._action_space_inferred:
            fits = int(np.prod(self.action_space.shape)) == int(np.prod(action_space.shape))
        else:
            fits = tuple(action_space.shape) == tuple(self.action_space.shape)
        if not fits:
            raise DatasetError(
                f"{self._describe()} has action space {self.action_space} but the environment has "
                f"{action_space} (shapes differ). {fix}"
            )
        env_low = np.asarray(action_space.low, dtype=np.float32).reshape(-1)
        env_high = np.asarray(action_space.high, dtype=np.float32).reshape(-1)
        if self._action_space_inferred:
            if actions_outside(np.stack([self.action_low, self.action_high]), env_low, env_high).any():
                raise DatasetError(
                    f"{self._describe()} has actions in [{self.action_low}, {self.action_high}] (inferred from the "
                    f"data), outside the environment's action space {action_space}. {fix}"
                )
        elif not (np.allclose(env_low, self.action_low) and np.allclose(env_high, self.action_high)):
            raise DatasetError(
                f"{self._describe()} has action space {self.action_space} but the environment has "
                f"{action_space} (bounds differ). {fix}"
            )

    def make_env(self, eval_env: bool = True, **kwargs: Any) -> gym.Env:
        """Recreate the environment from the stored spec with ``gym.make``.

        :param eval_env: prefer the evaluation env spec (falls back to the collection spec)
        :param kwargs: forwarded to ``gym.make``
        :raises DatasetError: when the dataset stores no env spec
        """
        spec = self.eval_env_spec if eval_env and self.eval_env_spec is not None else self.env_spec
        if spec is None:
            raise DatasetError(
                f"{self._describe()} stores no environment spec, so the environment cannot be recovered: "
                "pass env= explicitly (a gym.Env, VecEnv or env id)."
            )
        return gym.make(spec, **kwargs)

    def normalized_score(self, returns: Any) -> np.ndarray:
        """D4RL normalised score ``100 * (R - ref_min_score) / (ref_max_score - ref_min_score)``.

        :param returns: scalar or array of undiscounted episode returns
        :return: float64 array of the same shape
        :raises DatasetError: when the dataset has no reference scores
        """
        if self.ref_min_score is None or self.ref_max_score is None:
            raise DatasetError(
                f"{self._describe()} has no reference scores (ref_min_score={self.ref_min_score}, "
                f"ref_max_score={self.ref_max_score}), so returns cannot be normalised. Build the dataset with "
                "ref_min_score= and ref_max_score= (collect_dataset/replay_buffer_to_minari) or pass them to "
                "load_trajectories."
            )
        low, high = float(self.ref_min_score), float(self.ref_max_score)
        if not (np.isfinite(low) and np.isfinite(high)) or low == high:
            raise DatasetError(
                f"{self._describe()} has reference scores ref_min_score={low}, ref_max_score={high} that cannot "
                "normalise a return: they must be finite and differ. Pass the returns of a random and an expert "
                "policy to load_trajectories(..., ref_min_score=..., ref_max_score=...)."
            )
        return d4rl_normalized_score(returns, low, high)

    def __repr__(self) -> str:
        returns = self.episode_returns
        return (
            f"TrajectoryBuffer(dataset_id={self.dataset_id!r}, n_episodes={self.n_episodes}, "
            f"n_steps={self.n_steps}, obs_dim={self.obs_dim}, act_dim={self.act_dim}, "
            f"max_timestep={self.max_timestep}, terminated={int(self.terminations.sum())}, "
            f"return mean/min/max={returns.mean():.2f}/{returns.min():.2f}/{returns.max():.2f}, "
            f"env={_spec_id(self.env_spec)!r}, eval_env={_spec_id(self.eval_env_spec)!r}, "
            f"ref_scores=({self.ref_min_score}, {self.ref_max_score}))"
        )

    def __len__(self) -> int:
        return self.n_steps


def _infer_observation_space(obs: Any) -> spaces.Space:
    """Box (or Dict of Boxes) with infinite bounds matching one episode's observations ``(T, ...)``."""
    if isinstance(obs, Mapping):
        return spaces.Dict({key: _infer_observation_space(value) for key, value in obs.items()})
    arr = np.asarray(obs)
    if arr.ndim < 2:
        raise DatasetError(
            f"Episode observations must have shape (T, obs_dim...), got {arr.shape}. For 1-D observations "
            "pass obs.reshape(-1, 1)."
        )
    return spaces.Box(-np.inf, np.inf, arr.shape[1:], np.float32)
