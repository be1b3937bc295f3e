"""The checks that several parts of sb3_drdt3 share, each rule written once.

- :func:`check_action_space`: DRDT3 acts in a continuous, bounded Box (the algorithm, the policy,
  every loader and dataset builder call it, as SB3's ``supported_action_spaces`` is checked once);
- :data:`ACTION_BOUND_TOLERANCE` and :func:`actions_outside`: how far outside its bounds a dataset
  action may lie (float noise) and still count as inside; :func:`check_actions_within` refuses data
  outside an env's bounds (the model and ``load_trajectories(source, env)``);
- :func:`same_structure`: whether two observation spaces have the same type, Dict keys and shapes;
- :func:`check_step_arrays` / :func:`n_rows`: per-step arrays of one length, not empty.

Every failed check raises :class:`~sb3_drdt3.data.DatasetError` (a ``ValueError``) naming the problem
and the fix.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_drdt3.data.errors import DatasetError

#: An action counts as inside ``[low, high]`` when it is within this fraction of the bounds' width
#: (at least this much in absolute terms) of them: ``tol = ACTION_BOUND_TOLERANCE * max(1, high - low)``.
ACTION_BOUND_TOLERANCE = 1e-5


def check_action_space(action_space: Any) -> spaces.Box:
    """``action_space`` when it is a Box of floats with finite bounds.

    :raises DatasetError: any other space (Discrete, MultiDiscrete, integer or unbounded Boxes...).
    """
    if not isinstance(action_space, spaces.Box):
        raise DatasetError(
            f"DRDT3 needs a continuous Box action space, got {action_space}. Discrete and other action spaces "
            "are not supported: use a dataset/environment with continuous actions."
        )
    if not np.issubdtype(action_space.dtype, np.floating):
        raise DatasetError(
            f"DRDT3 needs a continuous Box action space with a float dtype, got {action_space}. "
            "Use a dataset/environment with continuous actions."
        )
    if not (np.all(np.isfinite(action_space.low)) and np.all(np.isfinite(action_space.high))):
        raise DatasetError(
            f"The action space {action_space} has infinite bounds; DRDT3 needs bounded actions "
            "(the refiner clamps to them). Use an environment with finite action bounds."
        )
    return action_space


def actions_outside(actions: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Which entries of ``actions`` ``(..., act_dim)`` lie outside ``[low, high]`` ``(act_dim,)`` by more
    than the tolerance (see :data:`ACTION_BOUND_TOLERANCE`); a bool array of the shape of ``actions``."""
    low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    tol = ACTION_BOUND_TOLERANCE * np.maximum(1.0, np.abs(high - low))
    return (actions < low - tol) | (actions > high + tol)


def check_actions_within(actions: np.ndarray, action_space: spaces.Box) -> None:
    """Refuse dataset ``actions`` ``(N, act_dim)`` that lie outside an env's ``action_space`` bounds.

    :raises DatasetError: naming how far outside they lie and the fix
    """
    low = np.asarray(action_space.low, dtype=np.float64).reshape(-1)
    high = np.asarray(action_space.high, dtype=np.float64).reshape(-1)
    if actions_outside(actions, low, high).any():
        excess = max(float(np.max(actions - high)), float(np.max(low - actions)))
        raise DatasetError(
            f"Dataset actions lie up to {excess:.4g} outside the action space bounds "
            f"[{low}, {high}]: the dataset does not come from this env's action space. "
            "Rescale or clip the dataset's actions before loading it."
        )


def check_flags(name: str, flags: np.ndarray) -> np.ndarray:
    """``flags`` (termination or timeout flags) as booleans, refusing values other than booleans or 0/1.

    :raises DatasetError: naming the flags and values like the bad ones
    """
    if flags.dtype != np.bool_ and not np.isin(flags, (0, 1)).all():
        raise DatasetError(f"{name} must hold booleans (or 0/1), got values like {np.unique(flags)[:5]}.")
    return flags.astype(bool)


def same_structure(a: spaces.Space, b: spaces.Space) -> bool:
    """True when two observation spaces have the same type, Dict keys and leaf shapes (bounds aside)."""
    if isinstance(a, spaces.Dict) or isinstance(b, spaces.Dict):
        if not (isinstance(a, spaces.Dict) and isinstance(b, spaces.Dict)):
            return False
        if set(a.spaces) != set(b.spaces):
            return False
        return all(same_structure(a.spaces[k], b.spaces[k]) for k in a.spaces)
    if type(a) is not type(b):
        return False
    return tuple(a.shape) == tuple(b.shape)


def n_rows(array: Any) -> int:
    """Rows (steps) of an array, or of the first array of a dict of arrays (Dict observations)."""
    if isinstance(array, Mapping):
        if not array:
            raise DatasetError("A dict of observation arrays is empty: it needs one array per observation key.")
        return len(next(iter(array.values())))
    return len(array)


def check_step_arrays(arrays: Mapping[str, Any], source: str, empty_fix: str) -> int:
    """The common number of steps of per-step arrays (all given: leave optional ones out).

    :param source: what holds them, for the messages ("the replay buffer", "'data.npz'").
    :param empty_fix: what to do when they hold 0 steps.
    :raises DatasetError: when their lengths differ, or they are empty.
    """
    missing = [name for name, a in arrays.items() if a is None]
    if missing:
        raise DatasetError(f"{source[0].upper()}{source[1:]} has None for {missing}: each needs one row per step.")
    lengths = {name: n_rows(a) for name, a in arrays.items()}
    if len(set(lengths.values())) > 1:
        raise DatasetError(
            f"Length mismatch between the arrays of {source}: {lengths}. Every array needs one row per step."
        )
    n = next(iter(lengths.values()))
    if n == 0:
        raise DatasetError(f"{source[0].upper()}{source[1:]} is empty (0 steps): {empty_fix}")
    return n
