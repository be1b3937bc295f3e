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

from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.common.utils import is_vectorized_observation

from sb3_drdt3.data import flatten_observation, flatten_space
from sb3_drdt3.nn import DT3, DiffusionRefiner
from sb3_drdt3.wrappers import get_prev_rewards


class SeqContext(NamedTuple):
    """The rolling K-step context of ``n_envs`` episodes, left-aligned like the training windows.

    Real steps occupy the last ``lengths[b]`` of the K slots of row ``b``; the newest step is at
    position K-1. All arrays are numpy, so SB3's evaluation loops can pass them back verbatim.
    """

    states: np.ndarray  # (n_envs, K, obs_dim) raw (flattened) observations
    actions: np.ndarray  # (n_envs, K, act_dim) actions taken, scaled to [-1, 1]
    returns_to_go: np.ndarray  # (n_envs, K) raw (unscaled) returns-to-go
    timesteps: np.ndarray  # (n_envs, K) int64 step index within the episode
    lengths: np.ndarray  # (n_envs,) int64 number of real steps in the window (0 = no step yet)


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
    :param n_heads: attention (and TTT) heads.
    :param sequence_model: ``"attention_ttt"`` (DT3, the default), ``"gpt"`` (GPT-2 blocks: DT) or
        ``"attention_mamba"``.
    :param dropout: dropout in the sequence model.
    :param ttt_inner: TTT inner model, ``"ln_residual"`` (reference TTT-Linear) or ``"wx"`` (paper's f(x)=Wx).
    :param ttt_mini_batch_size: TTT mini-batch size (``None``: the whole 3K-token context, one chunk).
    :param refiner: ``"diffusion"`` (DRDT3) or ``None`` (the coarse action is the action: DT3/DT).
    :param n_diffusion_steps: N, the diffusion steps of the refiner.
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
        n_heads: int = 1,
        sequence_model: str = "attention_ttt",
        dropout: float = 0.1,
        ttt_inner: str = "ln_residual",
        ttt_mini_batch_size: int | None = None,
        refiner: str | None = "diffusion",
        n_diffusion_steps: int = 5,
        refiner_kwargs: dict[str, Any] | None = None,
        return_scale: float = 1000.0,
        optimizer_class: type[th.optim.Optimizer] = th.optim.AdamW,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        if not isinstance(action_space, spaces.Box):
            raise ValueError(
                f"DRDT3 needs a continuous Box action space, got {action_space}. "
                "Discrete actions are not supported."
            )
        if not np.all(np.isfinite(action_space.low)) or not np.all(np.isfinite(action_space.high)):
            raise ValueError(f"DRDT3 needs finite action bounds, got {action_space}.")
        if refiner not in ("diffusion", None):
            raise ValueError(f"refiner must be 'diffusion' or None, got {refiner!r}.")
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
        self.embed_dim = embed_dim
        self.n_layers = n_layers
        self.n_heads = n_heads
        self.sequence_model = sequence_model
        self.dropout = dropout
        self.ttt_inner = ttt_inner
        self.ttt_mini_batch_size = ttt_mini_batch_size
        self.refiner_name = refiner
        self.n_diffusion_steps = n_diffusion_steps
        self.refiner_kwargs = dict(refiner_kwargs or {})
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
        self.dt3 = DT3(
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
        )
        self.refiner: DiffusionRefiner | None = None
        if self.refiner_name == "diffusion":
            self.refiner = DiffusionRefiner(self.act_dim, n_steps=self.n_diffusion_steps, **self.refiner_kwargs)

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

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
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
            refiner=self.refiner_name,
            n_diffusion_steps=self.n_diffusion_steps,
            refiner_kwargs=self.refiner_kwargs,
            return_scale=self.return_scale,
            lr_schedule=self._dummy_schedule,
        )
        return data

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
        return self.dt3(*self.preprocess(states, actions, returns_to_go, timesteps), mask, last_only=last_only)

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

        With a refiner, the coarse action conditions the reverse diffusion; ``deterministic=True``
        runs the reverse chain's mean path (start at 0, no injected noise), so the same inputs always
        give the same action, whatever else is in the batch.
        """
        coarse = self.coarse_actions(states, actions, returns_to_go, timesteps, mask, last_only=True)
        if self.refiner is None:
            return coarse
        return self.refiner.sample(coarse, deterministic=deterministic)

    def initial_context(self, n_envs: int) -> SeqContext:
        """An empty context for ``n_envs`` episodes (no step seen yet)."""
        k = self.context_len
        return SeqContext(
            states=np.zeros((n_envs, k, self.obs_dim), dtype=np.float32),
            actions=np.zeros((n_envs, k, self.act_dim), dtype=np.float32),
            returns_to_go=np.zeros((n_envs, k), dtype=np.float32),
            timesteps=np.zeros((n_envs, k), dtype=np.int64),
            lengths=np.zeros(n_envs, dtype=np.int64),
        )

    def advance_context(
        self,
        context: SeqContext,
        observations: np.ndarray,
        episode_start: np.ndarray,
        rewards: np.ndarray | None,
    ) -> SeqContext:
        """Append the new step to every row, resetting rows where ``episode_start`` is True.

        :param observations: ``(n_envs, obs_dim)`` flattened raw observations.
        :param episode_start: ``(n_envs,)`` bool.
        :param rewards: ``(n_envs,)`` rewards of the previous step (needed for continuing rows).
        :return: the new context; the newest action slot holds a zero placeholder.
        """
        fresh = episode_start | (context.lengths == 0)
        if rewards is None:
            if not np.all(fresh):
                raise RuntimeError(
                    "DRDT3 needs the previous step's reward to update the return-to-go, but the "
                    "observation carries none. Wrap the env you evaluate on with `model.wrap_env(env)` "
                    "(EvalCallback envs and the model's own env are wrapped for you), or pass "
                    "`rewards=` to `model.predict` in a hand-written loop."
                )
            rewards = np.zeros(len(fresh))
        rewards = np.asarray(rewards, dtype=np.float64).reshape(-1)
        # Shift every window left by one and write the new step into the last slot.
        states = np.roll(context.states, -1, axis=1)
        actions = np.roll(context.actions, -1, axis=1)
        rtg = np.roll(context.returns_to_go, -1, axis=1)
        timesteps = np.roll(context.timesteps, -1, axis=1)
        lengths = np.minimum(context.lengths + 1, self.context_len)

        last_rtg = context.returns_to_go[:, -1].astype(np.float64)
        target = float(self.target_return.item())
        rtg[:, -1] = np.where(fresh, target, last_rtg - rewards)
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
        :return: actions ``(n_envs, *action_shape)`` in the env's bounds, and the new context.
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
        vectorized = is_vectorized_observation(observation, self.observation_space)
        obs = flatten_observation(observation, self.observation_space).reshape(-1, self.obs_dim)
        n_envs = obs.shape[0]

        context = SeqContext(*state) if state is not None else self.initial_context(n_envs)
        if context.lengths.shape[0] != n_envs:
            raise ValueError(
                f"The context holds {context.lengths.shape[0]} envs but the observation has {n_envs}: "
                "pass state=None when the number of envs changes."
            )
        if episode_start is None:
            episode_start = np.zeros(n_envs, dtype=bool)
        episode_start = np.asarray(episode_start, dtype=bool).reshape(-1)
        context = self.advance_context(context, obs, episode_start, rewards)

        k = self.context_len
        mask = np.arange(k)[None, :] >= (k - context.lengths)[:, None]
        device = self.device  # (a property that walks the parameters: read it once)
        with th.inference_mode():
            # Through __call__ (forward calls act), so that `policy.compile()` speeds up acting.
            scaled = self(*(th.as_tensor(x, device=device) for x in (*context[:4], mask)), deterministic=deterministic)
        scaled_np = scaled.cpu().numpy()
        context.actions[:, -1] = scaled_np
        actions = self.unscale_action(scaled_np.reshape((-1, *self.action_space.shape)))  # SB3's, in numpy
        actions = np.clip(actions, self.action_space.low, self.action_space.high)
        if not vectorized:
            actions = actions.squeeze(axis=0)
        return actions, context

    def _predict(self, observation: th.Tensor, deterministic: bool = False) -> th.Tensor:
        """One step from a fresh context (the first step of an episode); use :meth:`predict` for rollouts."""
        obs = observation.reshape(observation.shape[0], -1).cpu().numpy()
        context = self.advance_context(
            self.initial_context(obs.shape[0]), obs, np.ones(obs.shape[0], dtype=bool), None
        )
        k = self.context_len
        mask = np.arange(k)[None, :] >= (k - context.lengths)[:, None]
        tensors = [th.as_tensor(x, device=self.device) for x in context[:4]]
        return self.unscale_actions(self.act(*tensors, th.as_tensor(mask, device=self.device), deterministic))

    def forward(self, *args: Any, **kwargs: Any) -> th.Tensor:
        """:meth:`act` (same arguments). :meth:`predict` calls the policy itself, so
        ``model.policy.compile()`` (PyTorch's ``nn.Module.compile``) compiles the acting path: after a
        one-off compilation one env step runs about 2x faster on CPU, where per-op overhead dominates."""
        return self.act(*args, **kwargs)


MlpSeqPolicy = SeqPolicy
MultiInputSeqPolicy = SeqPolicy
