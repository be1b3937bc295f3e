"""Acting with an exported policy: numpy + onnxruntime only (no torch, no Stable-Baselines3).

This module imports nothing from the rest of the package but :mod:`sb3_drdt3.context` (the K-step
context rule it shares with :class:`sb3_drdt3.policies.SeqPolicy`, numpy only), besides the standard
library, numpy and, when a policy is built, onnxruntime. To run it on a machine without torch and
without sb3_drdt3, copy this file and ``sb3_drdt3/context.py`` into one folder: there the runtime
imports ``context`` as a sibling module.

The graph that :func:`sb3_drdt3.export.export_onnx` writes computes one acting step for ``B`` envs
(``B`` is a dynamic axis) from their raw K-step context windows, exactly the arrays of
:class:`sb3_drdt3.policies.SeqContext`:

=================  =========================  =============================================================
input              shape, dtype               meaning
=================  =========================  =============================================================
``states``         (B, K, obs_dim) float32    raw flattened observations (``metadata["observation_leaves"]``
                                              gives the flattening order of a Dict space)
``actions``        (B, K, act_dim) float32    actions taken, scaled to [-1, 1] (the ``scaled_action``
                                              outputs of earlier steps); the newest slot is a 0 placeholder
``returns_to_go``  (B, K) float32             raw (unscaled) returns-to-go
``timesteps``      (B, K) int64               step index within the episode
``mask``           (B, K) bool                True at real steps (the last ``length`` slots of the row)
``noise``          (N, B, act_dim) float32    only in a stochastic graph (``deterministic=False`` export):
                                              the N standard-normal draws of the diffusion chain; zeros
                                              give the deterministic (mean-path) action
=================  =========================  =============================================================

Outputs: ``action`` (B, act_dim) float32 in the env's bounds (clipped), to send to the env, and
``scaled_action`` (B, act_dim) float32 in [-1, 1], to write into the newest ``actions`` slot.
Dataset normalisation, return scaling, the timestep clamp and the unrolled reverse diffusion chain are
inside the graph.

The ONNX file's ``metadata_props`` hold one JSON document under the key ``"sb3_drdt3"`` (see
:data:`METADATA_KEY`) with the spaces, K, the target return, the return scale, the Dict key order,
the input and output names and whether the graph is deterministic; non-finite bounds are the
strings ``"inf"``, ``"-inf"``, ``"nan"``.

Rewards: a return-conditioned policy needs the previous step's reward (``g_t = g_{t-1} - r_{t-1}``).
``predict`` reads it from ``rewards=`` or, like :class:`sb3_drdt3.policies.SeqPolicy`, from the
``prev_rewards`` attribute that :class:`sb3_drdt3.wrappers.VecRewardFeedback` attaches to
observations. In a loop of your own pass ``rewards=`` (the rewards the env returned with the
observation you pass; ignored where ``episode_start`` is True)::

    policy = OnnxSeqPolicy("policy.onnx")
    obs, _ = env.reset()
    state, start, reward = None, True, 0.0
    while True:
        action, state = policy.predict(obs, state, np.array([start]), deterministic=True, rewards=np.array([reward]))
        obs, reward, terminated, truncated, _ = env.step(action)
        start = terminated or truncated
        if start:
            obs, _ = env.reset()
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

try:
    from sb3_drdt3 import context as _context
except ImportError:  # copied next to context.py, without the package (see the module docstring)
    import context as _context  # type: ignore[no-redef]

SeqContext = _context.SeqContext
advance_context, checked_context, initial_context = (
    _context.advance_context, _context.checked_context, _context.initial_context
)
episode_start_flags, real_array, window_mask = _context.episode_start_flags, _context.real_array, _context.window_mask

#: Key of the JSON metadata document in the ONNX file's ``metadata_props``.
METADATA_KEY = "sb3_drdt3"
#: Version of the metadata layout and of the graph's inputs and outputs.
FORMAT_VERSION = 1
#: The graph's inputs, in order (a stochastic graph has :data:`NOISE_INPUT` last).
INPUT_NAMES: tuple[str, ...] = ("states", "actions", "returns_to_go", "timesteps", "mask")
NOISE_INPUT = "noise"
#: The graph's outputs, in order.
OUTPUT_NAMES: tuple[str, ...] = ("action", "scaled_action")

_EXPORT_HINT = "pip install sb3_drdt3[export]"


#: The rolling K-step context of ``n_envs`` episodes: :class:`sb3_drdt3.context.SeqContext`, the
#: context of :class:`sb3_drdt3.policies.SeqPolicy` (either policy accepts the other's).
OnnxContext = SeqContext


# ---------------------------------------------------------------------- JSON helpers (shared with export)
def encode_floats(values: Any) -> list[Any]:
    """A float array -> a flat JSON-safe list (non-finite values as ``"inf"``, ``"-inf"``, ``"nan"``)."""
    out: list[Any] = []
    for v in np.asarray(values, dtype=np.float64).reshape(-1).tolist():
        out.append(v if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")))
    return out


def decode_floats(values: Sequence[Any], shape: Sequence[int], dtype: Any = np.float32) -> np.ndarray:
    """Inverse of :func:`encode_floats`: the array of ``shape``."""
    return np.array([float(v) for v in values], dtype=dtype).reshape(tuple(shape))


def read_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The JSON metadata of an exported policy, read with onnxruntime (no ``onnx`` package needed)."""
    return _parse_metadata(_make_session(path, None, None).get_modelmeta().custom_metadata_map, path)


def _parse_metadata(props: Mapping[str, str], path: Any) -> dict[str, Any]:
    if METADATA_KEY not in props:
        raise ValueError(
            f"{os.fspath(path)!r} has no {METADATA_KEY!r} metadata: it was not written by "
            "sb3_drdt3.export.export_onnx. Export the model with export_onnx(model, path)."
        )
    meta = json.loads(props[METADATA_KEY])
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{os.fspath(path)!r} was exported in format version {meta.get('format_version')}, this "
            f"sb3_drdt3 reads version {FORMAT_VERSION}: export the model again with this version."
        )
    return meta


def _import_onnxruntime() -> Any:
    try:
        import onnxruntime
    except ImportError as err:
        raise ImportError(f"OnnxSeqPolicy needs onnxruntime: {_EXPORT_HINT} (or pip install onnxruntime).") from err
    return onnxruntime


def _make_session(path: str | os.PathLike[str], num_threads: int | None, providers: Sequence[Any] | None) -> Any:
    ort = _import_onnxruntime()
    options = ort.SessionOptions()
    if num_threads is not None:
        options.intra_op_num_threads = int(num_threads)
        options.inter_op_num_threads = 1
    if not os.path.exists(path):
        raise FileNotFoundError(f"No ONNX file at {os.fspath(path)!r}.")
    return ort.InferenceSession(
        os.fspath(path), sess_options=options, providers=list(providers or ["CPUExecutionProvider"])
    )


# ---------------------------------------------------------------------- the policy
class OnnxSeqPolicy:
    """An exported DRDT3 / DT3 / DT policy with :meth:`SeqPolicy.predict`'s protocol, on onnxruntime.

    :param path: an ``.onnx`` file written by :func:`sb3_drdt3.export.export_onnx`.
    :param num_threads: onnxruntime's intra-op threads (``None``: onnxruntime's default, all cores;
        1 is usually fastest for a few envs).
    :param providers: onnxruntime execution providers (default ``["CPUExecutionProvider"]``).
    :param seed: seed of the noise of stochastic actions (a stochastic graph's ``predict``, unless
        ``deterministic=True``).

    Attributes: ``metadata`` (the file's JSON metadata), ``context_len`` (K), ``obs_dim``, ``act_dim``,
    ``action_shape``, ``action_low``/``action_high`` (flat), ``target_return`` (settable; applies
    to episodes that start afterwards), ``return_scale``, ``deterministic_only`` (the graph takes no
    noise while the model has a refiner), ``observation_keys`` (Dict key paths in flattening order,
    ``None`` for a Box).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        num_threads: int | None = None,
        providers: Sequence[Any] | None = None,
        seed: int | None = None,
    ) -> None:
        self.path = os.fspath(path)
        self.session = _make_session(path, num_threads, providers)
        meta = _parse_metadata(self.session.get_modelmeta().custom_metadata_map, path)
        self.metadata = meta
        self.context_len = int(meta["context_len"])
        self.obs_dim = int(meta["obs_dim"])
        self.act_dim = int(meta["act_dim"])
        self.return_scale = float(meta["return_scale"])
        self.target_return = float(meta["target_return"])
        self.n_diffusion_steps = int(meta["n_diffusion_steps"] or 0)
        self.has_refiner = meta["refiner"] is not None
        self.stochastic_graph = bool(meta["stochastic_graph"])
        self.deterministic_only = self.has_refiner and not self.stochastic_graph
        act = meta["action_space"]
        self.action_shape = tuple(int(s) for s in act["shape"])
        self.action_low = decode_floats(act["low"], (self.act_dim,))
        self.action_high = decode_floats(act["high"], (self.act_dim,))
        self._obs_is_dict = meta["observation_space"]["type"] == "Dict"
        self._leaves = [(tuple(leaf["key"]), tuple(int(s) for s in leaf["shape"])) for leaf in meta["observation_leaves"]]
        self.observation_keys = [key for key, _ in self._leaves] if self._obs_is_dict else None
        self._rng = np.random.default_rng(seed)

        names = [i.name for i in self.session.get_inputs()]
        expected = [*INPUT_NAMES, *([NOISE_INPUT] if self.stochastic_graph else [])]
        if names != expected:
            raise ValueError(f"{self.path!r} has inputs {names}, expected {expected}: export the model again.")

    # ------------------------------------------------------------------ spaces (optional gymnasium)
    @property
    def observation_space(self) -> Any:
        """The env's observation space as a gymnasium space (imports gymnasium on first use)."""
        return _space_from_json(self.metadata["observation_space"])

    @property
    def action_space(self) -> Any:
        """The env's action space as a gymnasium Box (imports gymnasium on first use)."""
        return _space_from_json(self.metadata["action_space"])

    def set_target_return(self, target_return: float) -> None:
        """Set the return-to-go that every new episode starts from (as ``model.set_target_return``)."""
        self.target_return = float(target_return)

    # ------------------------------------------------------------------ context
    def initial_context(self, n_envs: int) -> OnnxContext:
        """An empty context for ``n_envs`` episodes (no step seen yet)."""
        return initial_context(n_envs, self.context_len, self.obs_dim, self.act_dim)

    def advance_context(
        self, context: OnnxContext, observations: np.ndarray, episode_start: np.ndarray, rewards: Any
    ) -> OnnxContext:
        """Append the new step to every row, resetting rows where ``episode_start`` is True.

        The same rule as :meth:`sb3_drdt3.policies.SeqPolicy.advance_context` (both are
        :func:`sb3_drdt3.context.advance_context`): a fresh row starts at the target return and
        timestep 0; a continuing row's return-to-go drops by its reward.

        :param observations: ``(n_envs, obs_dim)`` flattened raw observations.
        :param episode_start: ``(n_envs,)`` bool.
        :param rewards: ``(n_envs,)`` rewards of the previous step (needed for continuing rows).
        :return: the new context; the newest action slot holds a zero placeholder.
        """
        target = float(np.float32(self.target_return))  # SeqPolicy keeps it in a float32 buffer
        return advance_context(context, observations, episode_start, rewards, target)

    def flatten_observation(self, observation: Any) -> tuple[np.ndarray, bool]:
        """``observation`` (one, or a batch of ``n``; a dict of arrays for a Dict space) ->
        ``(n, obs_dim)`` float32 in the export's flattening order, and whether it was batched."""
        if self._obs_is_dict:
            if not isinstance(observation, Mapping):
                raise ValueError(
                    f"The observation space is a Dict with keys {self.observation_keys}; got a "
                    f"{type(observation).__name__}. Pass a dict of arrays."
                )
            _check_keys(observation, self._leaves)
        parts, batched_flags = [], []
        for key, shape in self._leaves:
            value: Any = observation
            for k in key:
                value = value[k]
            name = "".join(f"[{k!r}]" for k in key)
            arr = real_array(value, f"Observation{name}")
            if arr.shape == shape:
                parts.append(arr.reshape(1, -1))
                batched_flags.append(False)
            elif arr.ndim == len(shape) + 1 and arr.shape[1:] == shape:
                parts.append(arr.reshape(arr.shape[0], -1))
                batched_flags.append(True)
            else:
                raise ValueError(
                    f"Observation{name} has shape {arr.shape} but the exported policy expects {shape} "
                    f"(single observation) or (n_envs, *{shape}) (batch)."
                )
        if len(set(batched_flags)) > 1 or len({p.shape[0] for p in parts}) > 1:
            raise ValueError(
                "Observation mixes single and batched entries (or batches of different sizes): leading "
                f"sizes {[p.shape[0] for p in parts]}. Give every key the same batch dimension."
            )
        return np.concatenate(parts, axis=1).astype(np.float32, copy=False), batched_flags[0]

    def _checked_context(self, state: Any, n_envs: int) -> OnnxContext:
        """``state`` (the 5 arrays a previous ``predict`` returned) as a context of ``n_envs`` rows
        (:func:`sb3_drdt3.context.checked_context`: the torch policy's checks)."""
        return checked_context(state, n_envs, self.context_len, self.obs_dim, self.act_dim)

    # ------------------------------------------------------------------ acting
    def act(self, context: OnnxContext, deterministic: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Run the graph on a context whose newest slot holds the current step.

        :return: ``action (n_envs, act_dim)`` in the env's bounds and ``scaled_action (n_envs, act_dim)``
            in [-1, 1].
        """
        if not deterministic and self.deterministic_only:
            raise ValueError(
                f"{self.path!r} is a deterministic graph (it takes no noise): pass deterministic=True, or "
                "export the model with export_onnx(model, path, deterministic=False) for stochastic actions."
            )
        mask = window_mask(context.lengths, self.context_len)
        feeds = dict(zip(INPUT_NAMES, (*context[:4], mask)))
        if self.stochastic_graph:
            shape = (self.n_diffusion_steps, context.lengths.shape[0], self.act_dim)
            noise = np.zeros(shape, np.float32) if deterministic else self._rng.standard_normal(shape, np.float32)
            feeds[NOISE_INPUT] = noise
        action, scaled = self.session.run(list(OUTPUT_NAMES), feeds)
        return action, scaled

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool | None = None,
        rewards: np.ndarray | None = None,
    ) -> tuple[np.ndarray, OnnxContext]:
        """Act in ``n_envs`` episodes and return the updated context (SB3's recurrent protocol,
        as :meth:`sb3_drdt3.policies.SeqPolicy.predict`).

        :param observation: ``(n_envs, *obs_shape)`` (or one unbatched observation), or a dict of those.
        :param state: the context returned by the previous call, ``None`` at the start.
        :param episode_start: ``(n_envs,)`` True where a new episode starts (the context row is reset).
        :param deterministic: True: the diffusion chain's mean path (zero noise in a stochastic
            graph). False: standard-normal noise, drawn with ``seed``; a deterministic graph (the
            default export) of a model with a refiner takes none and raises. ``None`` (default): the
            graph's own mode, deterministic for a deterministic graph, stochastic for a stochastic one.
        :param rewards: ``(n_envs,)`` rewards returned with ``observation`` (the previous step's); by
            default read from observations tagged by :class:`sb3_drdt3.wrappers.VecRewardFeedback`.
        :return: actions ``(n_envs, *action_shape)`` float32 in the env's bounds, and the new context.
        """
        if isinstance(observation, tuple) and len(observation) == 2 and isinstance(observation[1], dict):
            raise ValueError(
                "You passed a tuple `(obs, info)` to predict(): use the observation only "
                "(Gym API `obs, info = env.reset()` vs VecEnv API `obs = vec_env.reset()`)."
            )
        if rewards is None:
            rewards = getattr(observation, "prev_rewards", None)
        obs, vectorized = self.flatten_observation(observation)
        n_envs = obs.shape[0]
        bad = np.flatnonzero(~np.all(np.isfinite(obs), axis=1))
        if bad.size:
            raise ValueError(f"The observation of envs {bad.tolist()} has non-finite (NaN or inf) values.")
        context = self._checked_context(state, n_envs) if state is not None else self.initial_context(n_envs)
        episode_start = episode_start_flags(episode_start, n_envs)
        context = self.advance_context(context, obs, episode_start, rewards)
        if deterministic is None:
            deterministic = not self.stochastic_graph
        action, scaled = self.act(context, deterministic)
        bad = np.flatnonzero(~np.isfinite(scaled).all(axis=1))
        if bad.size:  # as the torch policy: nothing of this call enters the context
            raise ValueError(
                f"The exported policy's action is not finite for envs {bad[:8].tolist()}: their inputs (observations, "
                "return-to-go) lie so far outside the dataset's range that the network overflows in float32 (or "
                "the exported weights are not finite). Check the observations and rewards of those envs."
            )
        context.actions[:, -1] = scaled
        actions = action.reshape((-1, *self.action_shape))
        if not vectorized:
            actions = actions.squeeze(axis=0)
        return actions, context

    def __repr__(self) -> str:
        kind = "deterministic" if not self.stochastic_graph else "stochastic"
        return (
            f"OnnxSeqPolicy({self.path!r}, {self.metadata.get('algorithm')}, K={self.context_len}, "
            f"obs_dim={self.obs_dim}, act_dim={self.act_dim}, {kind} graph)"
        )


def _check_keys(observation: Mapping[str, Any], leaves: list[tuple[tuple[str, ...], tuple[int, ...]]]) -> None:
    """Missing or extra Dict keys (at any depth) -> ValueError naming them."""
    expected: dict[tuple[str, ...], set[str]] = {}
    for key, _ in leaves:
        for depth in range(len(key)):
            expected.setdefault(key[:depth], set()).add(key[depth])
    for prefix, keys in expected.items():
        value: Any = observation
        for k in prefix:
            value = value[k]
        name = "".join(f"[{k!r}]" for k in prefix)
        if not isinstance(value, Mapping):
            raise ValueError(f"Observation{name} is a {type(value).__name__}, expected a dict with keys {sorted(keys)}.")
        missing, extra = sorted(keys - set(value)), sorted(set(value) - keys)
        if missing or extra:
            raise ValueError(
                f"Observation{name} has keys {sorted(value)} but the exported policy expects {sorted(keys)} "
                f"(missing {missing}, unexpected {extra})."
            )


def _space_from_json(desc: Mapping[str, Any]) -> Any:
    from gymnasium import spaces

    if desc["type"] == "Dict":
        return spaces.Dict({key: _space_from_json(sub) for key, sub in desc["spaces"].items()})
    shape = tuple(int(s) for s in desc["shape"])
    dtype = np.dtype(desc["dtype"])
    return spaces.Box(decode_floats(desc["low"], shape, dtype), decode_floats(desc["high"], shape, dtype), shape, dtype)
