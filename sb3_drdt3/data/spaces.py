"""Flattening of observation spaces into the flat float32 vectors DRDT3 consumes.

Only continuous :class:`gymnasium.spaces.Box` leaves are supported (float dtype, not images).
A :class:`gymnasium.spaces.Dict` space (possibly nested) is flattened by concatenating its
leaves, each flattened in C order, in a fixed key order:

``DICT_KEY_ORDER``
    ``"observation"`` first, then ``"desired_goal"``, then every other key sorted
    alphabetically. The same rule applies inside nested Dict spaces.

For AntMaze (``observation`` (27,), ``desired_goal`` (2,), ``achieved_goal`` (2,)) the flat vector is
``[observation(27), desired_goal(2), achieved_goal(2)]``, 31 values.

This order is NOT the one of ``gymnasium.wrappers.FlattenObservation`` (which follows the Dict's own,
usually alphabetical, order): use :func:`flatten_observation` on both the dataset and the environment.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_drdt3.data.errors import DatasetError

#: Keys that come first, in this order, when flattening a Dict space; all other keys follow sorted.
DICT_KEY_ORDER: tuple[str, ...] = ("observation", "desired_goal")


def dict_key_order(keys: Any) -> list[str]:
    """Return ``keys`` in the documented flattening order (see ``DICT_KEY_ORDER``).

    :param keys: iterable of dict keys (strings)
    :return: the keys, ``"observation"`` then ``"desired_goal"`` (where present), then the rest sorted
    """
    keys = list(keys)
    first = [k for k in DICT_KEY_ORDER if k in keys]
    rest = sorted(k for k in keys if k not in DICT_KEY_ORDER)
    return first + rest


def _check_leaf(space: spaces.Space, name: str) -> spaces.Box:
    if not isinstance(space, spaces.Box):
        raise DatasetError(
            f"Observation space {name} is {space}: only continuous Box spaces (possibly inside a Dict) are "
            "supported by DRDT3. Wrap the environment so that it returns float Box observations "
            "(e.g. one-hot encode a Discrete observation yourself)."
        )
    if not np.issubdtype(space.dtype, np.floating):
        kind = "an image" if len(space.shape) in (2, 3) and space.dtype == np.uint8 else "an integer Box"
        raise DatasetError(
            f"Observation space {name} is {space} ({kind}, dtype {space.dtype}): only continuous (float) Box "
            "spaces are supported by DRDT3. Use state (vector) observations, or wrap the environment to "
            "produce float features."
        )
    return space


def observation_leaves(space: spaces.Space, prefix: str = "") -> list[tuple[tuple[str, ...], spaces.Box]]:
    """The ``(key_path, box)`` leaves of ``space`` in flattening order (``((), space)`` for a Box).

    :raises DatasetError: for a leaf that is not a float Box, or an empty Dict.
    """
    if isinstance(space, spaces.Dict):
        out: list[tuple[tuple[str, ...], spaces.Box]] = []
        for key in dict_key_order(space.spaces.keys()):
            for path, box in observation_leaves(space.spaces[key], f"{prefix}[{key!r}]"):
                out.append(((key, *path), box))
        if not out:
            raise DatasetError(f"Observation space{prefix} is an empty Dict: there is nothing to learn from.")
        return out
    return [((), _check_leaf(space, prefix or "(top level)"))]


def flat_dim(space: spaces.Space) -> int:
    """Size of the flat vector :func:`flatten_observation` produces for ``space``."""
    return int(sum(int(np.prod(box.shape)) for _, box in observation_leaves(space)))


def flatten_space(space: spaces.Space) -> spaces.Box:
    """Flat float32 Box equivalent of ``space``.

    :param space: a float Box, or a (nested) Dict of float Boxes
    :return: ``Box(low, high, (obs_dim,), float32)``; bounds concatenated in ``DICT_KEY_ORDER``
    :raises DatasetError: for any non-Box leaf (Discrete, MultiDiscrete, Tuple, images, integer Boxes...)
    """
    leaves = observation_leaves(space)
    low = np.concatenate([np.asarray(box.low, dtype=np.float64).reshape(-1) for _, box in leaves])
    high = np.concatenate([np.asarray(box.high, dtype=np.float64).reshape(-1) for _, box in leaves])
    return spaces.Box(low=low.astype(np.float32), high=high.astype(np.float32), dtype=np.float32)


def _flatten_leaf(value: Any, box: spaces.Box, name: str) -> tuple[np.ndarray, bool]:
    arr = np.asarray(value)
    shape = tuple(box.shape)
    if arr.shape == shape:
        return arr.reshape(1, -1), False
    if arr.ndim == len(shape) + 1 and arr.shape[1:] == shape:
        return arr.reshape(arr.shape[0], -1), True
    raise DatasetError(
        f"Observation{name} has shape {arr.shape} but the space {box} expects {shape} (single observation) "
        f"or (n, *{shape}) (batch). Pass observations that match the observation space."
    )


def flatten_observation(obs: Any, space: spaces.Space) -> np.ndarray:
    """Flatten one observation or a batch of observations into float32 vectors.

    :param obs: for a Box space an array of shape ``space.shape`` or ``(n, *space.shape)``;
        for a Dict space a dict of such arrays (all single, or all batched with the same ``n``,
        as an SB3 VecEnv returns them)
    :param space: the observation space ``obs`` belongs to
    :return: float32 array of shape ``(obs_dim,)`` for a single observation, ``(n, obs_dim)`` for a batch
    :raises DatasetError: unsupported space, missing/extra keys or shapes that do not match the space
    """
    leaves = observation_leaves(space)
    parts: list[np.ndarray] = []
    batched_flags: list[bool] = []
    for path, box in leaves:
        value = obs
        name = ""
        for key in path:
            if not isinstance(value, dict):
                raise DatasetError(
                    f"Observation{name} is a {type(value).__name__}, but the space is a Dict with key {key!r}. "
                    "Pass a dict of arrays for Dict observation spaces."
                )
            if key not in value:
                raise DatasetError(
                    f"Observation{name} has keys {sorted(value.keys())} but the space needs key {key!r}. "
                    "Pass observations that match the observation space."
                )
            value = value[key]
            name += f"[{key!r}]"
        part, batched = _flatten_leaf(value, box, name)
        parts.append(part)
        batched_flags.append(batched)
    if isinstance(space, spaces.Dict):
        _check_no_extra_keys(obs, space, "")
    if len(set(batched_flags)) > 1 or len({p.shape[0] for p in parts}) > 1:
        raise DatasetError(
            "Observation mixes single and batched entries (or batches of different sizes): "
            f"leading sizes {[p.shape[0] for p in parts]}. Give every key the same batch dimension."
        )
    flat = np.concatenate(parts, axis=1).astype(np.float32, copy=False)
    return flat if batched_flags[0] else flat[0]


def _check_no_extra_keys(obs: Any, space: spaces.Dict, name: str) -> None:
    extra = sorted(set(obs.keys()) - set(space.spaces.keys()))
    if extra:
        raise DatasetError(
            f"Observation{name} has keys {extra} that the observation space {space} does not have. "
            "Pass observations that match the observation space."
        )
    for key, sub in space.spaces.items():
        if isinstance(sub, spaces.Dict):
            _check_no_extra_keys(obs[key], sub, f"{name}[{key!r}]")
