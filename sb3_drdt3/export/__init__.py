"""Deploy a trained policy without torch: ONNX export of one acting step, and an onnxruntime policy.

    from sb3_drdt3.export import export_onnx, OnnxSeqPolicy
    export_onnx(model, "hopper.onnx")           # needs torch, onnx, onnxscript
    policy = OnnxSeqPolicy("hopper.onnx")       # needs numpy and onnxruntime only
    action, state = policy.predict(obs, state, episode_start, deterministic=True, rewards=rewards)

:class:`OnnxSeqPolicy` (and this package) imports neither torch nor Stable-Baselines3; ``export_onnx``
imports them when it is first used. Install the extras with ``pip install sb3_drdt3[export]``.
Graph inputs, outputs and metadata: :mod:`sb3_drdt3.export._runtime`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from sb3_drdt3.export._runtime import (
    FORMAT_VERSION,
    INPUT_NAMES,
    METADATA_KEY,
    NOISE_INPUT,
    OUTPUT_NAMES,
    OnnxContext,
    OnnxSeqPolicy,
    read_metadata,
)

if TYPE_CHECKING:
    from sb3_drdt3.export._export import ActingStep, export_onnx

__all__ = [
    "FORMAT_VERSION",
    "INPUT_NAMES",
    "METADATA_KEY",
    "NOISE_INPUT",
    "OUTPUT_NAMES",
    "ActingStep",
    "OnnxContext",
    "OnnxSeqPolicy",
    "export_onnx",
    "read_metadata",
]


def __getattr__(name: str) -> Any:
    # The exporter imports torch: only when it is asked for.
    if name in ("export_onnx", "ActingStep"):
        from sb3_drdt3.export import _export

        return getattr(_export, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
