"""The single exception type raised by :mod:`sb3_drdt3.data` for bad input, and shared checks."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


class DatasetError(ValueError):
    """Raised when a dataset, a data source or an environment cannot be used as given.

    Every message names what is wrong and how to fix it. It subclasses :class:`ValueError`
    so that code catching ``ValueError`` keeps working.
    """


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
