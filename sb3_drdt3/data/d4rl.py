"""D4RL's conventions, each written once: the flat dataset layout's keys, the normalised score and
its reference constants (d4rl/infos.py)."""

from __future__ import annotations

from typing import Any

import numpy as np

#: The per-step arrays of a D4RL-style flat dataset (``next_observations`` is optional).
D4RL_REQUIRED_KEYS: tuple[str, ...] = ("observations", "actions", "rewards", "terminals", "timeouts")

#: D4RL's normalisation constants (d4rl/infos.py): (random score, expert score) per env family.
D4RL_REF_SCORES: dict[str, tuple[float, float]] = {
    "hopper": (-20.272305, 3234.3),
    "halfcheetah": (-280.178953, 12135.0),
    "walker2d": (1.629008, 4592.3),
    "ant": (-325.6, 3879.7),
}


def d4rl_normalized_score(returns: Any, ref_min_score: float, ref_max_score: float) -> np.ndarray:
    """D4RL's normalised score ``100 * (R - ref_min_score) / (ref_max_score - ref_min_score)``.

    :param returns: scalar or array of undiscounted episode returns
    :return: float64 array of the same shape (0: the random policy, 100: the expert)
    """
    returns = np.asarray(returns, dtype=np.float64)
    return 100.0 * (returns - ref_min_score) / (ref_max_score - ref_min_score)
