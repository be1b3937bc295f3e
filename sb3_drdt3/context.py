"""The rolling K-step context of the sequence policies: numpy only (no torch, no SB3, no gymnasium).

One home for the context rule that :class:`sb3_drdt3.policies.SeqPolicy` (torch) and
:class:`sb3_drdt3.export.OnnxSeqPolicy` (onnxruntime) both follow, so that either accepts the
other's context. Windows are left-padded like the training windows: the real steps of row ``b``
occupy the last ``lengths[b]`` of its K slots, the newest step is at position K-1.

Each step (:func:`advance_context`) shifts every window left by one slot and writes the new step
into the last one. A row that starts an episode (``episode_start``, or a row that has seen no step
yet) forgets everything before the new step and starts at the target return and timestep 0; a
continuing row's return-to-go drops by the previous step's reward and its timestep grows by one.

Like ``sb3_drdt3/export/_runtime.py``, this file imports nothing from the rest of the package, so
the two can be copied together onto a machine without torch (see the runtime's docstring).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import numpy as np

#: The largest float32: a return-to-go beyond it cannot be stored in the context.
FLOAT32_MAX = float(np.finfo(np.float32).max)

#: ``check_rewards(rewards, fresh, last_rtg) -> next_rtg``: checks the previous rewards ``(n_envs,)``
#: (never ``None``; ignored in ``fresh`` rows) and returns ``last_rtg - rewards`` as float64, or raises.
RewardCheck = Callable[[Any, np.ndarray, np.ndarray], np.ndarray]

#: The error of :func:`advance_context` when a continuing row gets no reward (the ONNX runtime's wording).
MISSING_REWARDS = (
    "The policy needs the previous step's reward to update the return-to-go, but none was "
    "given: pass `rewards=` (the rewards returned with this observation) to predict, or "
    "wrap a VecEnv with sb3_drdt3.wrappers.VecRewardFeedback."
)


class SeqContext(NamedTuple):
    """The rolling K-step context of ``n_envs`` episodes, left-padded like the training windows.

    Real steps occupy the last ``lengths[b]`` of the K slots of row ``b``; the newest step is at
    position K-1. All arrays are numpy, so SB3's evaluation loops can pass them back verbatim.
    """

    states: np.ndarray  # (n_envs, K, obs_dim) float32 raw (flattened) observations
    actions: np.ndarray  # (n_envs, K, act_dim) float32 actions taken, scaled to [-1, 1]
    returns_to_go: np.ndarray  # (n_envs, K) float32 raw (unscaled) returns-to-go
    timesteps: np.ndarray  # (n_envs, K) int64 step index within the episode
    lengths: np.ndarray  # (n_envs,) int64 number of real steps in the window (0 = no step yet)


def initial_context(n_envs: int, context_len: int, obs_dim: int, act_dim: int) -> SeqContext:
    """An empty context for ``n_envs`` episodes (no step seen yet) of K = ``context_len`` slots."""
    k = context_len
    return SeqContext(
        states=np.zeros((n_envs, k, obs_dim), dtype=np.float32),
        actions=np.zeros((n_envs, k, act_dim), dtype=np.float32),
        returns_to_go=np.zeros((n_envs, k), dtype=np.float32),
        timesteps=np.zeros((n_envs, k), dtype=np.int64),
        lengths=np.zeros(n_envs, dtype=np.int64),
    )


def window_mask(lengths: np.ndarray, context_len: int) -> np.ndarray:
    """``(n, K)`` bool, True on the real steps of left-padded windows holding ``lengths`` ``(n,)`` steps."""
    k = context_len
    return np.arange(k)[None, :] >= (k - np.asarray(lengths))[:, None]


def real_array(value: Any, what: str) -> np.ndarray:
    """``value`` as a numpy array of real numbers (bool, int or float).

    :raises TypeError: ``None``, strings, objects, complex numbers...
    :raises ValueError: a ragged nested list.
    """
    if value is None or isinstance(value, (str, bytes, Mapping)):
        raise TypeError(f"{what} must be a numeric array, got {type(value).__name__}.")
    try:
        array = np.asarray(value)
    except (ValueError, TypeError, RuntimeError) as error:
        raise ValueError(f"{what} cannot be read as a numeric array ({error}). Pass a numpy array.") from None
    if array.dtype.kind not in "biuf":
        raise TypeError(f"{what} has dtype {array.dtype}: pass real numbers (a float array).")
    return array


def episode_start_flags(episode_start: Any, n_envs: int) -> np.ndarray:
    """``episode_start`` as ``(n_envs,)`` bool (``None``: all False).

    :raises ValueError: a length other than ``n_envs`` or values other than booleans / 0 / 1.
    """
    if episode_start is None:
        return np.zeros(n_envs, dtype=bool)
    array = real_array(episode_start, "episode_start")
    flags = array.reshape(-1)
    if flags.size != n_envs:
        raise ValueError(
            f"episode_start has {flags.size} value(s) (shape {array.shape}) for {n_envs} env(s): pass one "
            f"flag per env, shape ({n_envs},), True where an episode starts. A single flag is never "
            "broadcast to several envs."
        )
    if flags.dtype != np.bool_ and not np.isin(flags, (0, 1)).all():
        raise ValueError(f"episode_start must hold booleans (or 0/1), got {flags[:8]}.")
    return flags.astype(bool)


def checked_rewards(rewards: Any, fresh: np.ndarray, last_rtg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Check the previous rewards ``(n_envs,)`` and compute the continuing rows' return-to-go.

    :param fresh: ``(n_envs,)`` rows that start an episode (their reward is ignored).
    :param last_rtg: ``(n_envs,)`` float64 newest return-to-go of every row.
    :return: the rewards as float64 (0 in fresh rows) and ``last_rtg - rewards`` ``(n_envs,)``.
    :raises ValueError: a wrong length, or for a continuing row a non-finite reward or a return-to-go
        beyond float32's range.
    """
    n_envs = len(fresh)
    array = real_array(rewards, "rewards")
    values = array.reshape(-1).astype(np.float64)
    if values.size != n_envs:
        raise ValueError(
            f"rewards has {values.size} value(s) (shape {array.shape}) for {n_envs} env(s): pass the "
            f"previous step's reward of every env, shape ({n_envs},). A single reward is never broadcast "
            "to several envs (each env's return-to-go needs its own)."
        )
    values = np.where(fresh, 0.0, values)
    bad = np.flatnonzero(~np.isfinite(values))
    if bad.size:
        listing = ", ".join(f"env {int(i)}: {values[i]}" for i in bad[:8])
        raise ValueError(
            f"Non-finite reward ({listing}). It would make the return-to-go of the rest of the episode "
            "non-finite, so it was not used. Fix the environment's rewards (or pass finite rewards=)."
        )
    next_rtg = last_rtg - values
    bad = np.flatnonzero(np.abs(next_rtg) > FLOAT32_MAX)
    if bad.size:
        listing = ", ".join(f"env {int(i)}: reward {values[i]:.3g}" for i in bad[:8])
        raise ValueError(
            f"The return-to-go leaves float32's range ({listing}): such rewards cannot be conditioned on. "
            "Scale the rewards down (and the target return with them)."
        )
    return values, next_rtg


def next_returns_to_go(rewards: Any, fresh: np.ndarray, last_rtg: np.ndarray) -> np.ndarray:
    """The default :data:`RewardCheck`: :func:`checked_rewards`' return-to-go.

    :raises ValueError: a wrong number of rewards, or for a continuing row a non-finite reward or a
        return-to-go beyond float32's range.
    """
    return checked_rewards(rewards, fresh, last_rtg)[1]


def checked_context(state: Any, n_envs: int, k: int, obs_dim: int, act_dim: int) -> SeqContext:
    """``state`` as a :class:`SeqContext` of ``n_envs`` rows for a model with these sizes.

    :raises TypeError: not the 5-array context this policy's ``predict`` returns.
    :raises ValueError: a context of another model (K, observation or action size), of another
        number of envs, or with impossible values.
    """
    fix = "pass the state returned by this model's predict, or state=None to start new episodes"
    if not isinstance(state, (tuple, list)) or len(state) != len(SeqContext._fields):
        size = f" of {len(state)}" if isinstance(state, (tuple, list)) else ""
        raise TypeError(
            f"state is a {type(state).__name__}{size}, not a DRDT3 context (a SeqContext of 5 arrays "
            f"{list(SeqContext._fields)}; an RNN state of another algorithm does not fit): {fix}."
        )
    arrays = [real_array(value, f"state.{name}") for name, value in zip(SeqContext._fields, state)]
    lengths = arrays[4]
    if lengths.ndim != 1:
        raise ValueError(f"state.lengths has shape {lengths.shape}, expected (n_envs,): {fix}.")
    if lengths.shape[0] != n_envs:
        raise ValueError(
            f"The context holds {lengths.shape[0]} envs but the observation has {n_envs}: "
            "pass state=None when the number of envs changes."
        )
    expected = {
        "states": (n_envs, k, obs_dim),
        "actions": (n_envs, k, act_dim),
        "returns_to_go": (n_envs, k),
        "timesteps": (n_envs, k),
    }
    for name, array in zip(SeqContext._fields, arrays):
        if name in expected and array.shape != expected[name]:
            raise ValueError(
                f"state.{name} has shape {array.shape} but this model keeps {expected[name]} (n_envs, "
                f"K={k}, obs_dim={obs_dim}, act_dim={act_dim}): the state comes from another model. {fix[0].upper()}{fix[1:]}."
            )
    states, actions, rtg = (a.astype(np.float32, copy=False) for a in arrays[:3])
    if arrays[3].dtype.kind not in "iu" or lengths.dtype.kind not in "iu":
        raise ValueError(f"state.timesteps and state.lengths must be integer arrays: {fix}.")
    timesteps, lengths = arrays[3].astype(np.int64, copy=False), lengths.astype(np.int64, copy=False)
    if not (np.isfinite(states).all() and np.isfinite(actions).all() and np.isfinite(rtg).all()):
        raise ValueError(f"state holds non-finite values (it was modified outside predict): {fix}.")
    if (lengths < 0).any() or (lengths > k).any() or (timesteps < 0).any():
        raise ValueError(f"state.lengths must lie in [0, {k}] and state.timesteps be >= 0: {fix}.")
    return SeqContext(states, actions, rtg, timesteps, lengths)


def advance_context(
    context: SeqContext,
    observations: np.ndarray,
    episode_start: np.ndarray,
    rewards: Any,
    target_return: float,
    *,
    check_rewards: RewardCheck = next_returns_to_go,
    missing_rewards: str = MISSING_REWARDS,
) -> SeqContext:
    """Append the new step to every row, resetting rows where ``episode_start`` is True.

    :param context: the context of ``n_envs`` rows (K is its window length); it is not modified.
    :param observations: ``(n_envs, obs_dim)`` flattened raw observations.
    :param episode_start: ``(n_envs,)`` bool (or 0/1; anything else raises, see :func:`episode_start_flags`).
    :param rewards: ``(n_envs,)`` rewards of the previous step (needed for continuing rows; the
        rewards of rows that start an episode are ignored), or ``None`` when every row starts one.
    :param target_return: the return-to-go a fresh row starts from.
    :param check_rewards: checks ``rewards`` and computes the continuing rows' return-to-go
        (:func:`next_returns_to_go` by default, which the torch policy and the ONNX runtime both use).
    :param missing_rewards: the ``RuntimeError``'s message when ``rewards`` is ``None`` but a row continues.
    :return: the new context; the newest action slot holds a zero placeholder.
    """
    fresh = episode_start_flags(episode_start, len(context.lengths)) | (context.lengths == 0)
    if rewards is None:
        if not np.all(fresh):
            raise RuntimeError(missing_rewards)
        rewards = np.zeros(len(fresh))
    last_rtg = context.returns_to_go[:, -1].astype(np.float64)
    next_rtg = check_rewards(rewards, fresh, last_rtg)
    # Shift every window left by one and write the new step into the last slot (all four are set below).
    states, actions, rtg, timesteps = (_shifted_left(x) for x in context[:4])
    lengths = np.minimum(context.lengths + 1, context.states.shape[1])

    rtg[:, -1] = np.where(fresh, target_return, next_rtg)
    timesteps[:, -1] = np.where(fresh, 0, context.timesteps[:, -1] + 1)
    states[:, -1] = observations
    actions[:, -1] = 0.0
    if np.any(fresh):
        # A fresh row forgets everything before the new step.
        old = ~fresh
        states[fresh, :-1] = 0.0
        actions[fresh, :-1] = 0.0
        rtg[fresh, :-1] = 0.0
        timesteps[fresh, :-1] = 0
        lengths = np.where(old, lengths, 1)
    return SeqContext(states, actions, rtg, timesteps, lengths)


def _shifted_left(window: np.ndarray) -> np.ndarray:
    """A new array with ``window``'s steps ``(n_envs, K, ...)`` moved one slot left; the last slot is
    left unset (``np.roll`` without its copies)."""
    out = np.empty_like(window)
    out[:, :-1] = window[:, 1:]
    return out
