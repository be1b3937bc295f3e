"""ONNX export of one acting step of a DRDT3 / DT3 / DT policy (needs torch, onnx and onnxscript).

The graph is traced through a small wrapper module whose ``forward`` calls the policy's own
:meth:`~sb3_drdt3.policies.SeqPolicy.act` (preprocessing, DT3, and the refiner's reverse chain, which
the trace unrolls) and :meth:`~sb3_drdt3.policies.SeqPolicy.unscale_actions`, so the graph follows
the code rather than a re-implementation. The policy is exported in float32, in eval mode (no
dropout), from a CPU copy: the model itself is left untouched. See :mod:`sb3_drdt3.export._runtime`
for the graph's inputs, outputs and metadata.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import json
import logging
import os
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_drdt3.context import window_mask
from sb3_drdt3.data.spaces import dict_key_order, flatten_space
from sb3_drdt3.export._runtime import (
    _EXPORT_HINT,
    FORMAT_VERSION,
    INPUT_NAMES,
    METADATA_KEY,
    NOISE_INPUT,
    OUTPUT_NAMES,
    encode_floats,
)
from sb3_drdt3.nn import DiffusionRefiner
from sb3_drdt3.policies import SeqPolicy

# The batch size the graph is traced with (any size >= 2 keeps the batch axis symbolic).
_TRACE_BATCH = 3


@contextlib.contextmanager
def _sampler_noise(refiner: DiffusionRefiner, noise: th.Tensor) -> Iterator[None]:
    """Make ``refiner.sample`` use ``noise`` (N, B, A) instead of drawing it, whoever calls it.

    The policy's ``act`` calls the sampler with whatever conditioning it needs; patching the bound
    method (rather than calling the sampler here) keeps the exported graph on ``act``'s own path.
    """
    refiner.sample = functools.partial(type(refiner).sample, refiner, noise=noise)  # type: ignore[method-assign]
    try:
        yield
    finally:
        del refiner.sample


class ActingStep(th.nn.Module):
    """One acting step of ``policy`` as a pure function of the raw context windows.

    ``forward(states (B,K,obs_dim), actions (B,K,act_dim) in [-1,1], returns_to_go (B,K),
    timesteps (B,K) int64, mask (B,K) bool[, noise (N,B,act_dim)])`` ->
    ``(action (B,act_dim) in the env's bounds, scaled_action (B,act_dim) in [-1,1])``.
    Without ``noise`` the refiner runs its deterministic mean path; with it, the stochastic chain
    with these draws (zeros give the mean path again).
    """

    def __init__(self, policy: SeqPolicy) -> None:
        super().__init__()
        self.policy = policy

    def forward(
        self,
        states: th.Tensor,
        actions: th.Tensor,
        returns_to_go: th.Tensor,
        timesteps: th.Tensor,
        mask: th.Tensor,
        noise: th.Tensor | None = None,
    ) -> tuple[th.Tensor, th.Tensor]:
        policy = self.policy
        if noise is None or policy.refiner is None:
            scaled = policy.act(states, actions, returns_to_go, timesteps, mask, deterministic=True)
        else:
            with _sampler_noise(policy.refiner, noise):
                scaled = policy.act(states, actions, returns_to_go, timesteps, mask, deterministic=False)
        action = policy.unscale_actions(scaled)
        action = th.minimum(th.maximum(action, policy.action_low), policy.action_high)  # predict clips too
        return action, scaled


def _space_json(space: spaces.Space) -> dict[str, Any]:
    if isinstance(space, spaces.Dict):
        return {
            "type": "Dict",
            "spaces": {key: _space_json(space.spaces[key]) for key in dict_key_order(space.spaces.keys())},
        }
    if not isinstance(space, spaces.Box):
        raise TypeError(f"Only Box and Dict-of-Box spaces can be exported, got {space}.")
    return {
        "type": "Box",
        "shape": list(space.shape),
        "dtype": np.dtype(space.dtype).name,
        "low": encode_floats(space.low),
        "high": encode_floats(space.high),
    }


def _leaves(space: spaces.Space, prefix: tuple[str, ...] = ()) -> list[dict[str, Any]]:
    """The Box leaves in :func:`sb3_drdt3.data.flatten_observation`'s order: key path and shape."""
    if isinstance(space, spaces.Dict):
        return [leaf for key in dict_key_order(space.spaces.keys()) for leaf in _leaves(space.spaces[key], (*prefix, key))]
    return [{"key": list(prefix), "shape": list(space.shape)}]


def _metadata(model: Any, policy: SeqPolicy, stochastic: bool) -> dict[str, Any]:
    from sb3_drdt3 import __version__

    leaves = _leaves(policy.observation_space)
    assert sum(int(np.prod(leaf["shape"])) for leaf in leaves) == policy.obs_dim
    assert int(np.prod(flatten_space(policy.observation_space).shape)) == policy.obs_dim
    inputs = [*INPUT_NAMES, *([NOISE_INPUT] if stochastic else [])]
    return {
        "format_version": FORMAT_VERSION,
        "algorithm": type(model).__name__,
        "sb3_drdt3_version": __version__,
        "torch_version": th.__version__,
        "context_len": policy.context_len,
        "obs_dim": policy.obs_dim,
        "act_dim": policy.act_dim,
        "max_timestep": policy.max_timestep,
        "target_return": float(policy.target_return.item()),
        "return_scale": float(policy.return_scale),
        "sequence_model": policy.sequence_model,
        "refiner": policy.refiner_name,
        "refiner_condition": getattr(policy, "refiner_condition", "coarse") if policy.refiner is not None else None,
        "n_diffusion_steps": policy.n_diffusion_steps if policy.refiner is not None else None,
        "stochastic_graph": stochastic,
        "observation_space": _space_json(policy.observation_space),
        "observation_leaves": leaves,
        "dict_key_order": [leaf["key"] for leaf in leaves] if isinstance(policy.observation_space, spaces.Dict) else None,
        "action_space": _space_json(policy.action_space),
        "inputs": inputs,
        "outputs": list(OUTPUT_NAMES),
    }


def _example_inputs(policy: SeqPolicy, stochastic: bool, batch: int) -> tuple[th.Tensor, ...]:
    """Plausible context windows (left-padded, one row full) for tracing and the post-export check."""
    gen = th.Generator().manual_seed(0)
    k = policy.context_len
    mean, std = policy.obs_mean.detach().float().cpu(), policy.obs_std.detach().float().cpu()
    states = mean + std * th.randn((batch, k, policy.obs_dim), generator=gen)
    actions = th.rand((batch, k, policy.act_dim), generator=gen) * 2 - 1
    rtg = float(policy.target_return.item()) * th.rand((batch, k), generator=gen)
    timesteps = th.randint(0, max(policy.max_timestep, 2) + 5, (batch, k), generator=gen)
    lengths = th.arange(batch) % k + 1
    lengths[0] = k
    mask = th.from_numpy(window_mask(lengths.numpy(), k))
    inputs = (states, actions, rtg, timesteps, mask)
    if stochastic:
        inputs += (th.randn((policy.n_diffusion_steps, batch, policy.act_dim), generator=gen),)
    return inputs


def _policy_of(model: Any) -> SeqPolicy:
    policy = getattr(model, "policy", model)
    if not isinstance(policy, SeqPolicy):
        raise TypeError(
            f"export_onnx exports DRDT3 / DT3 / DT models (or their SeqPolicy), got {type(model).__name__}."
        )
    if not bool(policy.stats_initialized):
        raise ValueError(
            "The policy's dataset statistics (observation mean/std) were never initialised, so the exported "
            "graph could not normalise states: train the model first (model.learn), or call "
            "model.policy.set_statistics(obs_mean, obs_std) and model.set_target_return(...)."
        )
    if policy is not model and getattr(model, "target_return", 0.0) is None:
        warnings.warn(
            "The model has no target return (model.target_return is None), so the exported graph's episodes start "
            "from a return-to-go of 0. Set model.target_return (or rtg_scale_factor with target_return=None, then "
            "learn) before exporting, or call OnnxSeqPolicy(path).set_target_return(...) where it runs.",
            UserWarning,
            stacklevel=3,
        )
    return policy


def export_onnx(
    model: Any,
    path: str | os.PathLike[str],
    *,
    opset: int | None = None,
    deterministic: bool = True,
    check: bool = True,
) -> Path:
    """Write an ONNX graph of one acting step of ``model`` (DRDT3, DT3, DT, or their ``SeqPolicy``).

    The graph maps the raw context windows of a dynamic batch of envs to their actions in the env's
    bounds; dataset normalisation, return scaling, action scaling and the unrolled reverse diffusion
    chain are inside it (inputs, outputs and metadata: :mod:`sb3_drdt3.export._runtime`). Run it with
    :class:`sb3_drdt3.export.OnnxSeqPolicy` (numpy + onnxruntime), or from any ONNX runtime.

    :param model: a trained model (its dataset statistics must be set).
    :param path: the ``.onnx`` file to write (parent folders are created).
    :param opset: ONNX opset version (``None``: the exporter's default).
    :param deterministic: True (default): the refiner's deterministic mean path, as
        ``model.predict(deterministic=True)``. False: the graph takes the chain's standard-normal
        draws as an extra input ``noise`` (N, B, act_dim), so the caller owns the randomness. Models
        without a refiner (DT3, DT) are deterministic either way and never take noise.
    :param check: run the written graph once with onnxruntime (when installed) on example windows
        of another batch size and compare it with the torch policy; on a mismatch the file is removed
        and ``RuntimeError`` raised.
    :return: the path written.
    """
    policy = _policy_of(model)
    try:
        import onnx  # noqa: F401
        import onnxscript  # noqa: F401  (the exporter needs it; onnx comes with it)
    except ImportError as err:
        raise ImportError(f"ONNX export needs the onnx and onnxscript packages: {_EXPORT_HINT}") from err

    stochastic = not deterministic and policy.refiner is not None
    # A float32 CPU copy in eval mode; the memo leaves the optimizer (and its state) out of the copy.
    copied = copy.deepcopy(policy, memo={id(policy.optimizer): None})
    copied = copied.to("cpu").float().eval()
    copied.requires_grad_(False)
    step = ActingStep(copied).eval()

    example = _example_inputs(copied, stochastic, _TRACE_BATCH)
    names = [*INPUT_NAMES, *([NOISE_INPUT] if stochastic else [])]
    batch = th.export.Dim("batch", min=1)
    dynamic_shapes: list[dict[int, Any]] = [{0: batch}] * len(INPUT_NAMES) + ([{1: batch}] if stochastic else [])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx_logger = logging.getLogger("torch.onnx")
    level = onnx_logger.level
    onnx_logger.setLevel(logging.ERROR)  # "torchvision is not installed" and similar notices
    try:
        # fp32 whatever the caller's autocast state (bf16 training runs under autocast)
        with th.no_grad(), th.autocast("cpu", enabled=False), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            program = th.onnx.export(
                step,
                example,
                input_names=names,
                output_names=list(OUTPUT_NAMES),
                dynamo=True,
                dynamic_shapes=dynamic_shapes,
                opset_version=opset,
                external_data=False,
                optimize=True,
                verbose=False,
            )
    finally:
        onnx_logger.setLevel(level)
    assert program is not None
    program.model.metadata_props[METADATA_KEY] = json.dumps(_metadata(model, copied, stochastic), allow_nan=False)
    program.model.doc_string = (
        f"One acting step of a {type(model).__name__} policy (sb3_drdt3.export.export_onnx); run it with "
        "sb3_drdt3.export.OnnxSeqPolicy. Metadata: metadata_props['sb3_drdt3'] (JSON)."
    )
    program.save(path, external_data=False)
    if check:
        _check_graph(path, step, copied, stochastic)
    return path


def _check_graph(path: Path, step: ActingStep, policy: SeqPolicy, stochastic: bool) -> None:
    """Compare the written graph with the torch policy on windows of another batch size."""
    try:
        import onnxruntime as ort
    except ImportError:
        return
    example = _example_inputs(policy, stochastic, _TRACE_BATCH + 2)
    with th.no_grad():
        expected = [t.numpy() for t in step(*example)]
    session = ort.InferenceSession(os.fspath(path), providers=["CPUExecutionProvider"])
    names = [*INPUT_NAMES, *([NOISE_INPUT] if stochastic else [])]
    got = session.run(list(OUTPUT_NAMES), {n: t.numpy() for n, t in zip(names, example)})
    for name, a, b in zip(OUTPUT_NAMES, got, expected):
        if a.shape != b.shape or not np.allclose(a, b, rtol=1e-4, atol=1e-4):
            err = np.abs(a - b).max() if a.shape == b.shape else f"shape {a.shape} vs {b.shape}"
            path.unlink()  # a graph known to act differently must not be deployed by mistake
            raise RuntimeError(
                f"The exported graph's {name!r} differs from the torch policy (max error {err}), so it was "
                "not kept: the policy uses an operation the ONNX exporter does not reproduce. Please report it."
            )
