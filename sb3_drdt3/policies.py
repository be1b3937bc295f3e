"""Policies of DRDT3: a return-conditioned sequence model (DT3) with an optional diffusion refiner.

The policy carries its K-step context (states, actions, returns-to-go, timesteps) in the ``state``
that ``predict`` returns, following SB3's recurrent-policy protocol (sb3-contrib's RecurrentPPO):
pass it back on the next call together with ``episode_start``; rows whose ``episode_start`` is
True start a fresh context with the target return.

Inside the networks, actions live in ``[-1, 1]`` (the env's Box bounds mapped linearly), states
are normalised with the dataset's mean/std and returns-to-go are divided by ``return_scale``.
These statistics are buffers of the policy, so a saved model predicts without its dataset.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.common.utils import get_device

from sb3_drdt3 import context as seq_context
from sb3_drdt3.compiling import compile_method
from sb3_drdt3.context import SeqContext  # (importable from here too, as before the context module)
from sb3_drdt3.data import check_action_space, flatten_observation, flatten_space
from sb3_drdt3.fast_acting import fast_actor, forget_fast_actor
from sb3_drdt3.nn import DiffusionRefiner, DT3Network
from sb3_drdt3.serialization import load_policy_file
from sb3_drdt3.wrappers import get_prev_rewards

REFINER_CONDITIONS = ("coarse", "coarse_state", "coarse_hidden")


class SeqPolicy(BasePolicy):
    """DT3 sequence model plus (for DRDT3) a conditional diffusion refiner.

    :param observation_space: the env's observation space (Box, or Dict of Boxes, flattened in the
        order of :func:`sb3_drdt3.data.flatten_space`).
    :param action_space: the env's Box action space.
    :param lr_schedule: learning-rate schedule (gives the optimizer's initial lr).
    :param context_len: K, the number of past steps the model sees.
    :param max_timestep: size of the timestep embedding; later timesteps are clamped to its last row.
    :param embed_dim: token width.
    :param n_layers: number of sequence blocks.
    :param n_heads: attention (and, unless ``ttt_n_heads``, TTT) heads. 4 by default: the paper uses
        multi-head attention, and 4 heads won the head sweep on hopper-medium (``benchmarks/README.md``).
    :param sequence_model: ``"attention_ttt"`` (DT3, the default), ``"gpt"`` (GPT-2 blocks: DT) or
        ``"attention_mamba"``.
    :param dropout: dropout in the sequence model.
    :param ttt_inner: TTT inner model, ``"ln_residual"`` (reference TTT-Linear) or ``"wx"`` (paper's f(x)=Wx).
    :param ttt_mini_batch_size: TTT mini-batch size (``None``: the whole 3K-token context, one chunk).
    :param ttt_n_heads: TTT heads (``None``: ``n_heads``, the paper's tied heads).
    :param block_mlp: append GPT-2's 4x GELU MLP (Add & Norm) to every Attention-TTT block. The paper's
        block (its Fig. 2) has none; a measured option beyond the paper (``benchmarks/README.md``).
    :param refiner_type: ``"diffusion"`` (DRDT3) or ``None`` (the coarse action is the action: DT3/DT);
        the module it builds is :attr:`refiner`.
    :param n_diffusion_steps: N, the diffusion steps of the refiner.
    :param refiner_condition: what the refiner is conditioned on besides the diffusion step:
        ``"coarse"`` (the paper: DT3's coarse action only), ``"coarse_state"`` (also the current
        normalised state) or ``"coarse_hidden"`` (also DT3's final hidden state at the current state
        token). The last two are measured options beyond the paper (``benchmarks/README.md``).
    :param refiner_kwargs: extra keyword arguments of :class:`sb3_drdt3.nn.DiffusionRefiner`
        (noise approximator variant, conditioning, widths).
    :param return_scale: returns-to-go are divided by this before entering the network.
    :param optimizer_class: the optimizer (AdamW).
    :param optimizer_kwargs: its keyword arguments; ``weight_decay`` applies to matrices only.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        context_len: int = 6,
        max_timestep: int = 1000,
        embed_dim: int = 128,
        n_layers: int = 1,
        n_heads: int = 4,
        sequence_model: str = "attention_ttt",
        dropout: float = 0.1,
        ttt_inner: str = "ln_residual",
        ttt_mini_batch_size: int | None = None,
        ttt_n_heads: int | None = None,
        block_mlp: bool = False,
        refiner_type: str | None = "diffusion",
        n_diffusion_steps: int = 5,
        refiner_kwargs: dict[str, Any] | None = None,
        refiner_condition: str = "coarse",
        return_scale: float = 1000.0,
        optimizer_class: type[th.optim.Optimizer] = th.optim.AdamW,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        check_action_space(action_space)
        if refiner_type not in ("diffusion", None):
            raise ValueError(f"refiner_type must be 'diffusion' or None, got {refiner_type!r}.")
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs if optimizer_kwargs is not None else {},
            squash_output=True,
        )
        self.flat_observation_space = flatten_space(observation_space)
        self.obs_dim = int(np.prod(self.flat_observation_space.shape))
        self.act_dim = int(np.prod(action_space.shape))
        self.context_len = context_len
        self.max_timestep = max_timestep
        # predict warns once when called twice in a row without its state mid-episode (a loop that drops it)
        self._stateless_calls, self._warned_stateless = 0, False
        self.embed_dim = embed_dim
        self.n_layers = n_layers
        self.n_heads = n_heads
        self.sequence_model = sequence_model
        self.dropout = dropout
        self.ttt_inner = ttt_inner
        self.ttt_mini_batch_size = ttt_mini_batch_size
        self.ttt_n_heads = ttt_n_heads
        self.block_mlp = block_mlp
        self.refiner_type = refiner_type
        self.n_diffusion_steps = n_diffusion_steps
        self.refiner_kwargs = dict(refiner_kwargs or {})
        if refiner_condition not in REFINER_CONDITIONS:
            raise ValueError(f"refiner_condition must be one of {REFINER_CONDITIONS}, got {refiner_condition!r}.")
        self.refiner_condition = refiner_condition
        self.return_scale = return_scale

        # Dataset statistics and the evaluation target live in buffers: they are saved with the model.
        self.register_buffer("obs_mean", th.zeros(self.obs_dim))
        self.register_buffer("obs_std", th.ones(self.obs_dim))
        self.register_buffer("target_return", th.zeros(()))
        self.register_buffer("stats_initialized", th.zeros((), dtype=th.bool))
        self.register_buffer("action_low", th.as_tensor(action_space.low, dtype=th.float32).flatten())
        self.register_buffer("action_high", th.as_tensor(action_space.high, dtype=th.float32).flatten())

        self._build(lr_schedule)

    def _build(self, lr_schedule: Schedule) -> None:
        self.dt3 = DT3Network(
            obs_dim=self.obs_dim,
            act_dim=self.act_dim,
            context_len=self.context_len,
            embed_dim=self.embed_dim,
            n_layers=self.n_layers,
            n_heads=self.n_heads,
            max_timestep=self.max_timestep,
            sequence_model=self.sequence_model,
            dropout=self.dropout,
            ttt_inner=self.ttt_inner,
            ttt_mini_batch_size=self.ttt_mini_batch_size,
            ttt_n_heads=self.ttt_n_heads,
            block_mlp=self.block_mlp,
        )
        self.refiner: DiffusionRefiner | None = None
        if self.refiner_type == "diffusion":
            extra = {"coarse": 0, "coarse_state": self.obs_dim, "coarse_hidden": self.embed_dim}[self.refiner_condition]
            self.refiner = DiffusionRefiner(
                self.act_dim, n_steps=self.n_diffusion_steps, **{"cond_dim": self.act_dim + extra, **self.refiner_kwargs}
            )

        # AdamW decays the weights of Linear layers only: not biases, norms, embedding tables, TTT's
        # initial inner state or Mamba's A (as DT excludes embeddings and norms).
        kwargs = dict(self.optimizer_kwargs)
        weight_decay = kwargs.pop("weight_decay", 0.0)
        decay_ids = {id(m.weight) for m in self.modules() if isinstance(m, th.nn.Linear)}
        decay = [p for p in self.parameters() if id(p) in decay_ids]
        no_decay = [p for p in self.parameters() if id(p) not in decay_ids]
        groups = [
            {"params": decay, "weight_decay": weight_decay},
            {"params": no_decay, "weight_decay": 0.0},
        ]
        if self.optimizer_class in (th.optim.Adam, th.optim.AdamW):
            kwargs.setdefault("fused", True)  # one kernel for all parameters: ~4x faster steps on CPU
        self.optimizer = self.optimizer_class(groups, lr=lr_schedule(1), **kwargs)  # type: ignore[call-arg]
        # Eager predict acts on weights prepared from the parameters (sb3_drdt3/fast_acting.py), rebuilt when a
        # version counter moves; the fused AdamW step updates in place without moving them, so every step of
        # this optimizer also drops the prepared weights.
        self.optimizer.register_step_post_hook(self._weights_stepped)

    def _weights_stepped(self, optimizer: th.optim.Optimizer, args: Any, kwargs: Any) -> None:
        """The optimizer's step post-hook: the next eager ``predict`` prepares its weights again."""
        forget_fast_actor(self)

    def __setstate__(self, state: dict[str, Any]) -> None:
        # An optimizer unpickled or deep-copied with the policy comes back without its hooks (torch keeps
        # only defaults, state and param groups): register the step hook again.
        super().__setstate__(state)
        optimizer = self.__dict__.get("optimizer")
        if isinstance(optimizer, th.optim.Optimizer):
            optimizer.register_step_post_hook(self._weights_stepped)

    @classmethod
    def load(cls, path: str | Any, device: th.device | str = "auto", trusted: bool = False) -> SeqPolicy:  # type: ignore[override]
        """SB3's ``BasePolicy.load`` (a file written by ``policy.save(path)``), safe: the file is read
        with the allow-list of :mod:`sb3_drdt3.serialization` instead of ``torch.load(weights_only=False)``.

        :param trusted: read it as SB3 does (``torch.load(weights_only=False)``: any type, arbitrary code may
            run), for a file whose origin you trust.
        :raises UnsafeModelError: the file asks for a type outside the allow-list (it could run code).
        """
        device = get_device(device)
        saved = (th.load(path, map_location=device, weights_only=False) if trusted
                 else load_policy_file(path, map_location=device))
        model = cls(**saved["data"])
        model.load_state_dict(saved["state_dict"])
        return model.to(device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.pop("normalize_images", None)  # (SB3's image option: SeqPolicy takes flat float observations only)
        data.update(
            context_len=self.context_len,
            max_timestep=self.max_timestep,
            embed_dim=self.embed_dim,
            n_layers=self.n_layers,
            n_heads=self.n_heads,
            sequence_model=self.sequence_model,
            dropout=self.dropout,
            ttt_inner=self.ttt_inner,
            ttt_mini_batch_size=self.ttt_mini_batch_size,
            ttt_n_heads=self.ttt_n_heads,
            block_mlp=self.block_mlp,
            refiner_type=self.refiner_type,
            n_diffusion_steps=self.n_diffusion_steps,
            refiner_kwargs=self.refiner_kwargs,
            refiner_condition=self.refiner_condition,
            return_scale=self.return_scale,
            lr_schedule=self._dummy_schedule,
            optimizer_class=self.optimizer_class,  # (as SB3's ActorCriticPolicy: a loaded policy trains on alike)
            optimizer_kwargs=self.optimizer_kwargs,
        )
        return data

    @property
    def refiner_name(self) -> str | None:
        """(Old name of :attr:`refiner_type`.)"""
        return self.refiner_type

    # ------------------------------------------------------------------ statistics and scaling
    def set_statistics(self, obs_mean: np.ndarray, obs_std: np.ndarray) -> None:
        """Store the dataset's observation statistics ``(obs_dim,)`` used to normalise states."""
        self.obs_mean.copy_(th.as_tensor(obs_mean, dtype=th.float32))
        self.obs_std.copy_(th.as_tensor(obs_std, dtype=th.float32))
        self.stats_initialized.fill_(True)

    def set_target_return(self, target_return: float) -> None:
        """Set the return-to-go that every new episode starts from."""
        self.target_return.fill_(float(target_return))

    def normalize_states(self, states: th.Tensor) -> th.Tensor:
        """``(..., obs_dim)`` raw -> normalised with the dataset's mean/std."""
        return (states - self.obs_mean) / self.obs_std

    def scale_actions(self, actions: th.Tensor) -> th.Tensor:
        """``(..., act_dim)`` in the env's bounds -> ``[-1, 1]``."""
        return 2.0 * (actions - self.action_low) / (self.action_high - self.action_low) - 1.0

    def unscale_actions(self, scaled: th.Tensor) -> th.Tensor:
        """``(..., act_dim)`` in ``[-1, 1]`` -> the env's bounds."""
        return self.action_low + 0.5 * (scaled + 1.0) * (self.action_high - self.action_low)

    def preprocess(
        self, states: th.Tensor, actions: th.Tensor, returns_to_go: th.Tensor, timesteps: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """Raw window tensors ``(B, K, .)`` -> the network's inputs (normalised, scaled, clamped).

        ``actions`` must already be in ``[-1, 1]``.
        """
        return (
            self.normalize_states(states),
            actions,
            returns_to_go / self.return_scale,
            timesteps.clamp(0, self.max_timestep - 1),
        )

    def batch_to_tensors(self, batch: Any) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """A :class:`~sb3_drdt3.data.TrajectoryBatch` -> the tensors the networks train on, on this device.

        :return: ``states (B, K, obs_dim)`` raw, ``actions (B, K, act_dim)`` scaled to ``[-1, 1]``,
            ``returns_to_go (B, K)`` raw, ``timesteps (B, K)`` int64, ``mask (B, K)`` bool. On CUDA the
            arrays go through pinned memory with asynchronous copies (no host synchronisation).
        """
        device = self.device
        if device.type == "cuda":
            tensors = [th.from_numpy(np.ascontiguousarray(x)).pin_memory().to(device, non_blocking=True)
                       for x in batch]
        else:
            tensors = [th.as_tensor(x, device=device) for x in batch]
        states, actions, rtg, timesteps, mask = tensors
        return states, self.scale_actions(actions).clamp(-1.0, 1.0), rtg, timesteps, mask

    # ------------------------------------------------------------------ acting
    def coarse_actions(
        self,
        states: th.Tensor,
        actions: th.Tensor,
        returns_to_go: th.Tensor,
        timesteps: th.Tensor,
        mask: th.Tensor,
        last_only: bool = False,
    ) -> th.Tensor:
        """DT3's coarse actions ``(B, K, act_dim)`` in ``[-1, 1]`` for raw windows ``(B, K, .)``
        (``last_only``: the newest step's only, ``(B, act_dim)``)."""
        return self.coarse_and_condition(states, actions, returns_to_go, timesteps, mask, last_only)[0]

    def coarse_and_condition(
        self,
        states: th.Tensor,
        actions: th.Tensor,
        returns_to_go: th.Tensor,
        timesteps: th.Tensor,
        mask: th.Tensor,
        last_only: bool = False,
    ) -> tuple[th.Tensor, th.Tensor]:
        """DT3's coarse actions and the refiner's condition for raw windows ``(B, K, .)``.

        :return: ``coarse (B, K, act_dim)`` and ``condition (B, K, C)`` (``last_only``: ``(B, act_dim)``
            and ``(B, C)``, the newest step's). The condition is the coarse action (``C = act_dim``), or
            it followed by the normalised state or DT3's hidden state (see ``refiner_condition``).
        """
        inputs = self.preprocess(states, actions, returns_to_go, timesteps)
        if self.refiner_condition == "coarse_hidden":
            coarse, hidden = self.dt3(*inputs, mask, last_only=last_only, return_hidden=True)
            return coarse, th.cat((coarse, hidden.to(coarse.dtype)), dim=-1)
        coarse = self.dt3(*inputs, mask, last_only=last_only)
        if self.refiner_condition == "coarse_state":
            state = inputs[0][:, -1] if last_only else inputs[0]
            return coarse, th.cat((coarse, state.to(coarse.dtype)), dim=-1)
        return coarse, coarse

    def act(
        self,
        states: th.Tensor,
        actions: th.Tensor,
        returns_to_go: th.Tensor,
        timesteps: th.Tensor,
        mask: th.Tensor,
        deterministic: bool = False,
    ) -> th.Tensor:
        """The action ``(B, act_dim)`` in ``[-1, 1]`` for the newest step (position K-1) of each window.

        With a refiner, the coarse action (and, per ``refiner_condition``, the state or DT3's hidden
        state) conditions the reverse diffusion; ``deterministic=True`` runs the reverse chain's mean
        path (start at 0, no injected noise), so the same inputs always give the same action,
        whatever else is in the batch (to float32 rounding: a matmul over another batch size may sum
        in another order, ~1e-6).
        """
        coarse, condition = self.coarse_and_condition(
            states, actions, returns_to_go, timesteps, mask, last_only=True
        )
        if self.refiner is None:
            return coarse
        return self.refiner.sample(condition, deterministic=deterministic)

    def initial_context(self, n_envs: int) -> SeqContext:
        """An empty context for ``n_envs`` episodes (no step seen yet)."""
        return seq_context.initial_context(n_envs, self.context_len, self.obs_dim, self.act_dim)

    def advance_context(
        self,
        context: SeqContext,
        observations: np.ndarray,
        episode_start: np.ndarray,
        rewards: np.ndarray | None,
    ) -> SeqContext:
        """Append the new step to every row, resetting rows where ``episode_start`` is True
        (:func:`sb3_drdt3.context.advance_context`, from this policy's target return).

        :param observations: ``(n_envs, obs_dim)`` flattened raw observations.
        :param episode_start: ``(n_envs,)`` bool.
        :param rewards: ``(n_envs,)`` rewards of the previous step (needed for continuing rows; the
            rewards of rows that start an episode are ignored).
        :return: the new context; the newest action slot holds a zero placeholder.
        :raises ValueError: ``rewards`` of the wrong length, or a non-finite reward (or one whose
            return-to-go leaves float32's range) for a continuing row; nothing is changed then.
        """
        return seq_context.advance_context(
            context, observations, episode_start, rewards, float(self.target_return.item()),
            missing_rewards=_MISSING_REWARDS,
        )

    def predict(  # type: ignore[override]
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
        rewards: np.ndarray | None = None,
    ) -> tuple[np.ndarray, SeqContext]:
        """Act in ``n_envs`` episodes and return the updated context (SB3 recurrent protocol).

        :param observation: ``(n_envs, *obs_shape)`` (or one unbatched observation), or a dict of those.
        :param state: the context returned by the previous call, ``None`` at the start.
        :param episode_start: ``(n_envs,)`` True where a new episode starts (the context row is reset).
        :param deterministic: mean path of the diffusion sampler (see :meth:`act`).
        :param rewards: ``(n_envs,)`` previous rewards; by default read from observations tagged by
            :class:`sb3_drdt3.wrappers.VecRewardFeedback`.
        :return: actions ``(n_envs, *action_shape)`` in the env's bounds (always finite), and the new
            context. The ``state`` passed in is never modified, so after an error it is still valid.
        :raises TypeError: an observation, flag or reward that is not real numbers, a dict for a Box
            space (or the reverse), or a ``state`` that is not a DRDT3 context.
        :raises ValueError: wrong shapes or lengths (observation, ``episode_start``, ``rewards``), a
            ``state`` of another model or number of envs, missing Dict keys, a NaN/inf observation
            or reward (the message names the env), or inputs so far outside the dataset's range
            that the network overflows. Nothing of the failing call enters the context.
        """
        if self.training:
            self.set_training_mode(False)
        if isinstance(observation, tuple) and len(observation) == 2 and isinstance(observation[1], dict):
            raise ValueError(
                "You passed a tuple `(obs, info)` to predict(): use the observation only "
                "(Gym API `obs, info = env.reset()` vs VecEnv API `obs = vec_env.reset()`)."
            )
        if rewards is None:
            rewards = get_prev_rewards(observation)
        flat = flatten_observation(_numeric_observation(observation, self.observation_space), self.observation_space)
        vectorized = flat.ndim == 2
        obs = flat.reshape(-1, self.obs_dim)
        n_envs = obs.shape[0]
        _check_finite_observations(obs)

        if state is None:
            # (one such call is a loop that resets the state at an episode's end; two in a row drop it)
            self._stateless_calls = getattr(self, "_stateless_calls", 0) + 1 if _mid_episode(
                rewards, episode_start, n_envs) else 0
            if self._stateless_calls >= 2 and not getattr(self, "_warned_stateless", False):
                self._warned_stateless = True
                warnings.warn(
                    "predict() got state=None twice in a row in the middle of an episode (non-zero previous "
                    "rewards, no episode start): every call without the returned state starts a new context, "
                    "so the model acts without its history and its return-to-go. Pass the state back, as with "
                    "RecurrentPPO: `action, state = model.predict(obs, state=state, episode_start=dones)`.",
                    stacklevel=_caller_stacklevel(),
                )
            context = self.initial_context(n_envs)
        else:
            self._stateless_calls = 0
            context = _checked_context(state, n_envs, self.context_len, self.obs_dim, self.act_dim)
        episode_start = _episode_start_flags(episode_start, n_envs)
        context = self.advance_context(context, obs, episode_start, rewards)

        scaled_np = self._act_on_context(context, deterministic).cpu().numpy()
        _check_finite_actions(self, scaled_np, context)
        context.actions[:, -1] = scaled_np
        actions = self.unscale_action(scaled_np.reshape((-1, *self.action_space.shape)))  # SB3's, in numpy
        actions = np.clip(actions, self.action_space.low, self.action_space.high)
        if not np.all(np.isfinite(actions)):
            raise ValueError(
                f"The action space {self.action_space} is too wide to unscale actions in float32 "
                "(high - low overflows): use bounds within +-1e38."
            )
        if not vectorized:
            actions = actions.squeeze(axis=0)
        return actions, context

    def _predict(self, observation: th.Tensor, deterministic: bool = False) -> th.Tensor:
        """SB3's hook: the action ``(n, act_dim)`` in ``[-1, 1]`` (``squash_output``: SB3's
        ``unscale_action`` maps it to the bounds, as :meth:`predict` does) for ``observation`` ``(n, ...)``
        flattened, from a fresh context (the first step of an episode); use :meth:`predict` for rollouts."""
        obs = observation.reshape(observation.shape[0], -1).cpu().numpy()
        context = self.advance_context(
            self.initial_context(obs.shape[0]), obs, np.ones(obs.shape[0], dtype=bool), None
        )
        return self._act_on_context(context, deterministic)

    def _window_mask(self, lengths: np.ndarray) -> np.ndarray:
        """``(n, K)`` bool, True on the real steps of left-padded windows holding ``lengths`` ``(n,)`` steps."""
        return seq_context.window_mask(lengths, self.context_len)

    def _act_on_context(self, context: SeqContext, deterministic: bool) -> th.Tensor:
        """The newest step's action ``(n_envs, act_dim)`` in ``[-1, 1]`` for ``context``, on this device.

        On CPU, up to :data:`SINGLE_THREAD_ACTING_ENVS` envs act on one thread (see :func:`acting_threads`)."""
        device = self.device  # (a property that walks the parameters: read it once)
        with th.inference_mode(), acting_threads(device, context.states.shape[0]):
            fast = fast_actor(self)  # the same function as `act` with fewer ops (sb3_drdt3/fast_acting.py)
            if fast is not None:
                return fast(context, deterministic)
            mask = self._window_mask(context.lengths)
            # Through __call__ (forward calls act), so that `policy.compile()` speeds up acting.
            return self(*(th.as_tensor(x, device=device) for x in (*context[:4], mask)), deterministic=deterministic)

    def compile(self, **kwargs: Any) -> None:
        """``nn.Module.compile`` (``torch.compile`` of the acting path, see :meth:`forward`), with a dynamo
        cache of this policy's own (:func:`sb3_drdt3.compiling.compile_method`): many compiled policies in
        one process all stay compiled."""
        self._compile_kwargs = dict(kwargs)  # (DRDT3 compiles a rebuilt policy the same way)
        self._compiled_call_impl = compile_method(self._call_impl, **kwargs)

    def forward(self, *args: Any, **kwargs: Any) -> th.Tensor:
        """:meth:`act` (same arguments). :meth:`predict` calls the policy itself, so
        ``model.policy.compile()`` (PyTorch's ``nn.Module.compile``) compiles the acting path: after a
        one-off compilation one env step runs about 2x faster on CPU, where per-op overhead dominates."""
        return self.act(*args, **kwargs)


# ---------------------------------------------------------------------- acting threads
#: On CPU, :meth:`SeqPolicy.predict` for up to this many envs runs on one torch thread; 0 switches that off.
SINGLE_THREAD_ACTING_ENVS = 8
# (torch's native thread pool, unlike OpenMP, cannot change its size once parallel work has started)
_OPENMP = "OpenMP" in th.__config__.parallel_info()


@contextlib.contextmanager
def acting_threads(device: th.device, n_envs: int):
    """Run the block on one torch thread when acting for few envs on CPU; restore the count after.

    One env step is a few hundred tiny ops (18 tokens x 128 features): with more threads each of them
    pays OpenMP's fork/join, and the idle workers spin, so acting gets slower in wall time and burns
    several times the CPU (``benchmarks/acting_threads.py``; numbers in ``benchmarks/README.md``). Larger
    batches are left to the caller's thread count. Only the main thread does this (``torch.set_num_threads``
    is process-wide: a thread that first touches torch meanwhile would keep one thread), and only with
    OpenMP. A ``policy.compile()``'d policy that acts both below and above the limit compiles twice (inductor's
    CPU kernels are specialised to the thread count).
    """
    n = th.get_num_threads()
    if (device.type != "cpu" or n == 1 or n_envs > SINGLE_THREAD_ACTING_ENVS or not _OPENMP
            or threading.current_thread() is not threading.main_thread()):
        yield
        return
    th.set_num_threads(1)
    try:
        yield
    finally:
        th.set_num_threads(n)


# ---------------------------------------------------------------------- input checks of predict
# (the checks a torch-free runtime shares live in sb3_drdt3.context)
_real_array = seq_context.real_array
_episode_start_flags = seq_context.episode_start_flags
_checked_context = seq_context.checked_context


_MISSING_REWARDS = (
    "DRDT3 needs the previous step's reward to update the return-to-go, but the "
    "observation carries none. Wrap the env you evaluate on with `model.wrap_env(env)` "
    "(EvalCallback envs and the model's own env are wrapped for you; a policy used on its own: "
    "`VecRewardFeedback(vec_env)` from sb3_drdt3), or pass `rewards=` to `predict` in a hand-written loop."
)


def _numeric_observation(observation: Any, space: spaces.Space, what: str = "observation") -> Any:
    """The observation with every leaf a float32 array (keys and shapes are checked by the flattening).

    :raises TypeError: a non-numeric leaf, a dict for a Box space or the reverse.
    :raises ValueError: a Dict observation that lacks keys of the space (the message lists them).
    """
    if isinstance(space, spaces.Dict):
        if not isinstance(observation, Mapping):
            raise TypeError(
                f"The observation space is a Dict with keys {list(space.spaces)}: pass {what} as a dict of "
                f"arrays, got {type(observation).__name__}."
            )
        missing = [key for key in space.spaces if key not in observation]
        if missing:
            shapes = {key: tuple(sub.shape) if sub.shape is not None else "dict" for key, sub in space.spaces.items()}
            raise ValueError(
                f"{what} lacks key(s) {missing} (it has {sorted(map(str, observation))}). A Dict observation "
                f"needs every key of the space, each of shape (n_envs, *shape) or unbatched: {shapes}."
            )
        out = dict(observation)
        for key, sub in space.spaces.items():
            out[key] = _numeric_observation(observation[key], sub, f"{what}[{key!r}]")
        return out
    if isinstance(observation, Mapping):
        raise TypeError(
            f"{what} is a dict but the observation space is {space}: pass an array of shape "
            f"{tuple(space.shape)} or (n_envs, *{tuple(space.shape)})."
        )
    array = _real_array(observation, what)
    with np.errstate(over="ignore"):  # values beyond float32's range become inf, reported next
        return array.astype(np.float32, copy=False)


def _check_finite_observations(obs: np.ndarray) -> None:
    """Refuse NaN/inf in flat observations ``(n_envs, obs_dim)``, naming the envs and features.

    :raises ValueError: an empty batch, or a non-finite value.
    """
    if obs.shape[0] == 0:
        raise ValueError("The observation batch is empty (0 envs): pass at least one observation.")
    finite = np.isfinite(obs)
    if finite.all():
        return
    parts = []
    for env in np.flatnonzero(~finite.all(axis=1))[:5]:
        row = obs[env]
        nan = np.flatnonzero(np.isnan(row)).tolist()
        inf = np.flatnonzero(np.isinf(row)).tolist()
        kinds = ([f"NaN at flat feature(s) {nan[:8]}"] if nan else []) + ([f"inf at flat feature(s) {inf[:8]}"] if inf else [])
        parts.append(f"env {int(env)}: {', '.join(kinds)}")
    raise ValueError(
        f"Non-finite observation ({'; '.join(parts)}; values beyond float32's +-3.4e38 count as inf). "
        "It would poison the env's K-step context and every later action of the episode, so it was "
        "not used. Fix the environment (or clip its observations in a wrapper) before predict."
    )


def _caller_stacklevel() -> int:
    """The ``stacklevel`` of a warning that names the first frame outside this package (the user's call
    of ``model.predict`` or ``policy.predict``), counted from the function that calls this one."""
    package = os.path.dirname(os.path.abspath(__file__))
    frame, level = sys._getframe(2), 2  # (the warning's caller, then its caller)
    while frame is not None and os.path.abspath(frame.f_code.co_filename).startswith(package + os.sep):
        frame, level = frame.f_back, level + 1
    return level


def _mid_episode(rewards: Any, episode_start: Any, n_envs: int) -> bool:
    """Whether some env of a ``predict`` call has a non-zero previous reward and no episode start asked
    for (a step from the middle of an episode); False for inputs of the wrong size (checked later)."""
    try:
        rewards = np.asarray(rewards, dtype=np.float64).reshape(-1) if rewards is not None else None
        starts = np.zeros(n_envs, bool) if episode_start is None else np.asarray(episode_start).reshape(-1)
        if rewards is None or rewards.size != n_envs or starts.size != n_envs:
            return False
        with np.errstate(invalid="ignore"):
            return bool(np.any((rewards != 0) & ~starts.astype(bool)))
    except (TypeError, ValueError):  # (bad inputs get their own errors below)
        return False


def _check_finite_actions(policy: SeqPolicy, scaled: np.ndarray, context: SeqContext) -> None:
    """Refuse non-finite network outputs ``(n_envs, act_dim)`` before they enter the context.

    :raises ValueError: inputs so extreme that the network overflows (the message names the envs).
    :raises RuntimeError: the policy's own parameters are not finite.
    """
    bad = np.flatnonzero(~np.isfinite(scaled).all(axis=1))
    if not bad.size:
        return
    if not all(bool(th.isfinite(p).all()) for p in policy.parameters()):
        raise RuntimeError(
            "The policy's parameters contain NaN/inf (training diverged, or they were overwritten), so "
            "its actions are not finite. Load an earlier checkpoint, or retrain with a lower learning rate."
        )
    mean, std = policy.obs_mean.cpu().numpy().astype(np.float64), policy.obs_std.cpu().numpy().astype(np.float64)
    listing = []
    for env in bad[:5]:
        z = float(np.max(np.abs((context.states[env].astype(np.float64) - mean) / std)))
        g = float(np.max(np.abs(context.returns_to_go[env]))) / policy.return_scale
        listing.append(f"env {int(env)}: |normalised observation| up to {z:.3g}, |return-to-go / return_scale| up to {g:.3g}")
    raise ValueError(
        f"The policy's action is not finite for {'; '.join(listing)}: these inputs lie so far outside the "
        "dataset's range that the network overflows in float32, so they were not added to the context. "
        "Check the observations and rewards you pass (units, scaling) and the target return."
    )


MlpSeqPolicy = SeqPolicy
MultiInputSeqPolicy = SeqPolicy
