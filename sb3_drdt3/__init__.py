"""sb3_drdt3: DRDT3 offline RL (Diffusion-Refined Decision Test-Time Training) for Stable-Baselines3.

    from sb3_drdt3 import DRDT3, DT3, DT
    model = DRDT3("MlpSeqPolicy", env, dataset="mujoco/hopper/medium-v0")

The names below are imported on first use (PEP 562), so that ``sb3_drdt3.export.OnnxSeqPolicy``
(numpy + onnxruntime) can be imported on a machine without torch or Stable-Baselines3.
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from sb3_drdt3.drdt3 import DRDT3, DT, DT3
    from sb3_drdt3.policies import MlpSeqPolicy, MultiInputSeqPolicy, SeqPolicy
    from sb3_drdt3.wrappers import VecRewardFeedback

__version__ = "0.2.0"

_LAZY = {
    "DRDT3": "sb3_drdt3.drdt3",
    "DT3": "sb3_drdt3.drdt3",
    "DT": "sb3_drdt3.drdt3",
    "SeqPolicy": "sb3_drdt3.policies",
    "MlpSeqPolicy": "sb3_drdt3.policies",
    "MultiInputSeqPolicy": "sb3_drdt3.policies",
    "VecRewardFeedback": "sb3_drdt3.wrappers",
}

__all__ = ["DRDT3", "DT3", "DT", "SeqPolicy", "MlpSeqPolicy", "MultiInputSeqPolicy", "VecRewardFeedback"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    if importlib.util.find_spec(f"{__name__}.{name}") is not None:  # a submodule, e.g. sb3_drdt3.data
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})
