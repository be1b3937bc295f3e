"""DRDT3: Diffusion-Refined Decision Test-Time Training (offline RL), as an SB3 algorithm.

``DRDT3`` learns from a fixed dataset of trajectories. One "timestep" of ``learn`` is one gradient
step on a batch of K-step windows. The env is only used to evaluate (``EvalCallback``,
``evaluate_policy``); DRDT3 wraps it with :class:`~sb3_drdt3.wrappers.VecRewardFeedback` so the
policy sees the rewards it needs for the return-to-go.

``DT3`` (no diffusion refiner) and ``DT`` (GPT-2 blocks, no refiner) are presets of the same class,
so the paper's comparison is three class names.
"""

from __future__ import annotations

import contextlib
import contextvars
import copy
import inspect
import io
import os
import pickle
import random
import re
import time
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    ConvertCallback,
    EvalCallback,
    ProgressBarCallback,
    StopTrainingOnMaxEpisodes,
)
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import safe_mean
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecNormalize

from sb3_drdt3.compiling import compile_method
from sb3_drdt3.data import (
    DatasetError,
    TrajectoryBatch,
    TrajectoryBuffer,
    check_action_space,
    load_trajectories,
)
from sb3_drdt3.data.checks import check_actions_within
from sb3_drdt3.fast_acting import forget_fast_actor
from sb3_drdt3.policies import MlpSeqPolicy, MultiInputSeqPolicy, SeqPolicy
from sb3_drdt3.serialization import (
    ModelFileError,
    UnsafeModelError,
    atomic_target,
    prepare_load,
    read_model_zip,
)
from sb3_drdt3.wrappers import VecRewardFeedback

SelfDRDT3 = TypeVar("SelfDRDT3", bound="DRDT3")

_UNSET: Any = object()  # (an argument not given)
# The policy's arguments the algorithm owns (its constructor takes them and passes them on): not policy_kwargs
_ALGORITHM_LEVEL_POLICY_ARGS = ("context_len", "refiner_type", "n_diffusion_steps", "return_scale")
# Policy arguments whose default value a model records when it is built (`_policy_defaults`, saved): the head count
# became 4 by default after models had been saved with 1.
RECORDED_POLICY_DEFAULTS = ("n_heads",)


def _names_parameter(cls: type, name: str) -> bool:
    """Whether ``cls.__init__`` takes ``name`` by that name (not only through ``**kwargs``)."""
    try:
        parameter = inspect.signature(cls.__init__).parameters.get(name)
    except (TypeError, ValueError):
        return False
    return parameter is not None and parameter.kind in (parameter.POSITIONAL_OR_KEYWORD, parameter.KEYWORD_ONLY)


# True while SB3's `load` moves a zip's weights in: the zip's own target-return flags are in force then.
_LOADING: contextvars.ContextVar[bool] = contextvars.ContextVar("sb3_drdt3_loading", default=False)


@contextlib.contextmanager
def _global_generators_kept() -> Iterator[None]:
    """Restore the global generators of torch (CPU, and CUDA once initialised), numpy and ``random`` on exit: what
    runs inside may seed them (the policy's rebuild for the dataset's timestep table seeds them with the model's
    seed, as SB3's set-up does at construction) without rewinding the caller's draws. (A seed torch queues for a
    CUDA that is not initialised yet stays queued: torch offers no way to read it back.)"""
    np_state, py_state = np.random.get_state(), random.getstate()
    with th.random.fork_rng(devices=range(th.cuda.device_count()) if th.cuda.is_initialized() else []):
        try:
            yield
        finally:
            np.random.set_state(np_state)
            random.setstate(py_state)


def _cpu_flags() -> set[str] | None:
    """The CPU's feature flags from /proc/cpuinfo (Linux), or None where they cannot be read."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return None


def bf16_support(device: th.device) -> tuple[bool, str]:
    """Whether bf16 autocast runs fast on ``device``, and if not why (for the fallback warning)."""
    if device.type == "cuda":
        # (emulated bf16, e.g. on pre-Ampere GPUs, is slower than fp32: not counted, as on CPU)
        return (th.cuda.is_bf16_supported(including_emulation=False), "this GPU has no native bf16")
    if device.type == "cpu":
        mkldnn = getattr(th.ops, "mkldnn", None)
        check = getattr(mkldnn, "_is_mkldnn_bf16_supported", None)
        if not th.backends.mkldnn.is_available() or check is None:
            return False, "this torch build has no oneDNN bf16 kernels"
        if not check():
            return False, "oneDNN has no bf16 kernels for this CPU"
        flags = _cpu_flags()
        if flags is not None and not flags & {"avx512_bf16", "amx_bf16"}:
            # oneDNN also runs bf16 on plain AVX512 by converting, which is no faster than fp32
            return False, "this CPU lacks AVX512-BF16 and AMX-BF16 (bf16 would be emulated, no faster than fp32)"
        return True, ""
    return False, f"bf16 autocast is not set up for device type {device.type!r}"


class GradientStepProgressBar(ProgressBarCallback):
    """SB3's progress bar, counting one gradient step per call whatever the number of eval envs."""

    def _on_step(self) -> bool:
        self.pbar.update(1)
        return True


#: The hint for a number given as a string: PyYAML (YAML 1.1) reads a float only with a dot and, with an
#: exponent, its sign: ``1e-4`` and ``1.0e3`` are strings, ``1.0e-4``, ``1.0e+3`` and ``1000.0`` numbers.
YAML_NUMBER_HINT = " (in a YAML file write 1.0e+3 or 1000.0: YAML reads 1e3, 1e-4 and 1.0e3 as strings)"


def _check_number(name: str, value: Any, what: str, *, low: float | None = 0.0, strict: bool = True,
                  integer: bool = False, allow_inf: bool = False) -> Any:
    """``value`` when it is a finite number (an integral one with ``integer``, returned as an int) above ``low``
    (or at it, unless ``strict``; ``None``: any); ``allow_inf``: +inf too. Strings are refused, not parsed
    (YAML 1.1 reads ``1e-4`` as text); a 0-d array counts as its number."""
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value.item()
    bad = isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating))
    if not bad:
        bad = not (np.isfinite(value) or (allow_inf and value == np.inf))
        if integer and not bad:
            bad = float(value) != int(value)  # (an integral float, e.g. rl-zoo's -params warmup_steps:1e4, counts)
        if not bad and low is not None:
            bad = value <= low if strict else value < low
    if bad:
        bound = "" if low is None else f" {'>' if strict else '>='} {low:g}"
        yaml = ""
        if isinstance(value, str):
            yaml = " (in a YAML file write a plain integer, e.g. 10000)" if integer else YAML_NUMBER_HINT
        kind = "an integer" if integer else "a finite number" + (" or inf" if allow_inf else "")
        raise ValueError(f"{name} must be {kind}{bound}, got {value!r}{yaml} ({what}).")
    return int(value) if integer else value


class DRDT3(BaseAlgorithm):
    """Diffusion-Refined Decision Test-Time Training (Huang et al., TMLR 2025).

    A DT3 sequence model (Decision Transformer tokens through Attention-TTT blocks) predicts a coarse
    action; a conditional DDPM refines it. Both train jointly on
    ``L = L_diff + dt3_loss_coef * L_dt3`` from a fixed dataset.

    :param policy: ``"MlpSeqPolicy"`` (or ``"MultiInputSeqPolicy"`` for Dict observations, the same
        class) or a :class:`~sb3_drdt3.policies.SeqPolicy` subclass.
    :param env: the env to evaluate on (gym env, VecEnv or id). ``None``: recovered from the dataset.
    :param dataset: where the trajectories come from: a Minari id or ``MinariDataset``, a D4RL-style
        dict or ``.hdf5``/``.npz`` path, a list of episodes, or a ready
        :class:`~sb3_drdt3.data.TrajectoryBuffer`. Loaded when ``learn`` first needs it (or at once
        when ``env`` is ``None``). Never saved with the model.
    :param learning_rate: AdamW learning rate (a constant or an SB3 schedule of progress remaining).
    :param batch_size: windows per gradient step.
    :param context_len: K, the steps of history the model sees.
    :param n_diffusion_steps: N, the refiner's diffusion steps.
    :param dt3_loss_coef: zeta, the weight of the DT3 (coarse action) loss.
    :param dt3_loss: ``"l1"`` (the paper), ``"l2"`` or ``None`` (diffusion loss only).
    :param dt3_loss_reduction: how the DT3 loss reduces the action dimensions: ``"sum"`` (the paper's
        ``||a - a~||_1 / (K a_max)``: summed over dimensions, averaged over the batch's real steps, as DT's
        masked loss is, which is the paper's per-window ``1 / K`` when no window is padded; actions are
        scaled so that ``a_max = 1``) or ``"mean"`` (averaged over dimensions too, as DT's MSE; before
        0.2 this was DRDT3's only reduction). The diffusion loss is the mean over action dimensions of
        the squared noise error (as DDPM and Diffusion-QL code compute it), so against it ``"sum"`` weighs
        the DT3 term ``zeta * act_dim`` per dimension and ``"mean"`` weighs it ``zeta``. The paper writes
        both terms as norms (sums over dimensions); read literally, its balance is ``"mean"``'s.
    :param refiner_stop_gradient: detach the coarse action the refiner is conditioned on, so that
        the diffusion loss trains the refiner only and the sequence model learns from ``L_dt3`` alone
        (not in the paper: a measured option, see ``benchmarks/README.md``).
    :param window_sampling: which end of each training window is drawn uniformly over the dataset's
        steps (:meth:`TrajectoryBuffer.sample`): ``"start"`` (Decision Transformer's sampling; the
        diffusion loss, which trains on the newest step only, then never sees an episode's first
        ``K - 1`` steps and sees its last one ``K`` times as often, in episodes of ``K`` steps or more)
        or ``"end"`` (every step equally often the newest, short windows at episode starts as when
        acting; not in the paper, measured on medium-replay in ``benchmarks/README.md``).
    :param precision: ``"fp32"`` or ``"bf16"``: run the training forward in bfloat16 autocast (AMX or
        AVX512-BF16 on recent Intel and AMD CPUs, tensor cores on CUDA). Master weights, optimizer state, the diffusion
        noise and the losses stay fp32. Falls back to fp32 with a warning where bf16 is unsupported.
    :param compile: compile the training step's forward and loss with ``torch.compile`` (once per
        batch shape; the first step takes a minute or more on CPU) and the acting path (what
        ``model.policy.compile()`` does: once per number of envs). Acting always runs in fp32.
    :param refiner_type: ``"diffusion"`` (DRDT3) or ``None`` (DT3 / DT: the coarse action is the
        action). The refiner *module* is ``model.policy.refiner``.
    :param target_return: the return-to-go each evaluation episode starts from (kept in the policy's
        ``target_return`` buffer, see :attr:`target_return`). ``None``: the paper's rule,
        ``rtg_scale_factor * max dataset return`` (``max / rtg_scale_factor`` if the best return is
        negative), applied by :meth:`setup_dataset`.
    :param rtg_scale_factor: eta of that rule.
    :param return_scale: returns-to-go are divided by this inside the network (1000 for MuJoCo).
    :param warmup_steps: linear learning-rate warm-up, in gradient steps.
    :param weight_decay: AdamW weight decay (matrices only).
    :param max_grad_norm: gradient-norm clip.
    :param seed: seed of torch, numpy and the window sampler.
    :param device: ``"auto"``, ``"cpu"`` or ``"cuda"``.
    :param verbose: 0 silent, 1 training info, 2 debug.
    :param tensorboard_log: TensorBoard log folder.
    :param policy_kwargs: network options of :class:`~sb3_drdt3.policies.SeqPolicy` (``embed_dim``,
        ``n_layers``, ``sequence_model``, ``refiner_kwargs``, ...).
    :param stats_window_size: SB3's window for rollout statistics (unused by offline training).
    :param _init_setup_model: build the networks at once (``load`` passes False).
    :param refiner: the old name of ``refiner_type`` (still accepted, e.g. as an rl-zoo YAML key).
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpSeqPolicy": MlpSeqPolicy,
        "MultiInputSeqPolicy": MultiInputSeqPolicy,
    }
    policy: SeqPolicy

    def __init__(
        self,
        policy: str | type[SeqPolicy],
        env: GymEnv | str | None = None,
        dataset: Any = None,
        learning_rate: float | Schedule = 3e-4,
        batch_size: int = 2048,
        context_len: int = 6,
        n_diffusion_steps: int = 5,
        dt3_loss_coef: float = 0.2,
        dt3_loss: str | None = "l1",
        dt3_loss_reduction: str = "sum",
        refiner_stop_gradient: bool = False,
        window_sampling: str = "start",
        precision: str = "fp32",
        compile: bool = False,
        refiner_type: str | None = "diffusion",
        target_return: float | None = None,
        rtg_scale_factor: float = 1.0,
        return_scale: float = 1000.0,
        warmup_steps: int = 10_000,
        weight_decay: float = 1e-4,
        max_grad_norm: float = 0.25,
        seed: int | None = None,
        device: th.device | str = "auto",
        verbose: int = 0,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        _init_setup_model: bool = True,
        refiner: Any = _UNSET,
    ) -> None:
        if refiner is not _UNSET:
            refiner_type = refiner
        if isinstance(context_len, bool) or not isinstance(context_len, (int, np.integer)) or context_len < 1:
            raise ValueError(f"context_len (K, the steps of history the model sees) must be an int >= 1, got "
                             f"{context_len!r} (the paper and this package use 6).")
        _check_number("return_scale", return_scale, "returns-to-go are divided by it")
        _check_number("rtg_scale_factor", rtg_scale_factor, "eta: the target return is eta x the best dataset return")
        _check_number("dt3_loss_coef", dt3_loss_coef, "zeta, the weight of the DT3 loss", strict=False)
        _check_number("weight_decay", weight_decay, "AdamW's weight decay", strict=False)
        _check_number("max_grad_norm", max_grad_norm, "the gradient-norm clip; inf: no clipping", allow_inf=True)
        warmup_steps = _check_number("warmup_steps", warmup_steps, "gradient steps of learning-rate warm-up",
                                     strict=False, integer=True)
        if target_return is not None:
            _check_number("target_return", target_return, "the return-to-go episodes start from; None: the paper's "
                          "rule", low=None)
        if refiner_type == "diffusion" and (isinstance(n_diffusion_steps, bool)
                                            or not isinstance(n_diffusion_steps, (int, np.integer))
                                            or n_diffusion_steps < 1):
            raise ValueError(f"n_diffusion_steps (N, the refiner's diffusion steps) must be an int >= 1, got "
                             f"{n_diffusion_steps!r} (the paper uses 5).")
        if dt3_loss not in ("l1", "l2", None):
            raise ValueError(f"dt3_loss must be 'l1', 'l2' or None, got {dt3_loss!r}.")
        if refiner_type not in ("diffusion", None):
            raise ValueError(f"refiner_type must be 'diffusion' or None, got {refiner_type!r}.")
        if dt3_loss_reduction not in ("sum", "mean"):
            raise ValueError(f"dt3_loss_reduction must be 'sum' (the paper) or 'mean', got {dt3_loss_reduction!r}.")
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be 'fp32' or 'bf16', got {precision!r}.")
        if window_sampling not in ("start", "end"):
            raise ValueError(f"window_sampling must be 'start' (Decision Transformer's) or 'end', got {window_sampling!r}.")
        if refiner_type is None and dt3_loss is None:
            raise ValueError("Without a refiner the DT3 loss is the only loss: set dt3_loss='l1' or 'l2'.")
        batch_size = _check_number("batch_size", batch_size, "windows per gradient step", low=1, strict=False,
                                   integer=True)
        if refiner_stop_gradient and refiner_type is not None and dt3_loss is not None and dt3_loss_coef == 0:
            raise ValueError(
                "refiner_stop_gradient=True leaves the DT3 loss as the sequence model's only training signal, "
                "and dt3_loss_coef=0 weighs it 0 (the sequence model would never train): set dt3_loss_coef > 0, "
                "or refiner_stop_gradient=False."
            )
        if refiner_stop_gradient and dt3_loss is None:
            raise ValueError(
                "refiner_stop_gradient=True leaves the DT3 loss as the sequence model's only training signal, "
                "and dt3_loss=None removes it (the sequence model would never train): set dt3_loss='l1' or "
                "'l2', or refiner_stop_gradient=False."
            )

        clash = sorted(set(policy_kwargs or {}) & set(_ALGORITHM_LEVEL_POLICY_ARGS))
        if clash:
            raise ValueError(
                f"policy_kwargs sets {', '.join(clash)}, which is an argument of {type(self).__name__} itself (the "
                "algorithm passes it to the policy and saves it with the model): give it as "
                + ", ".join(f"{type(self).__name__}(..., {name}=...)" for name in clash)
                + " and drop it from policy_kwargs."
            )
        self.dataset = dataset
        self.seed = seed
        # Whether the timestep-embedding size was chosen by the user (else it follows the dataset).
        self._max_timestep_given = "max_timestep" in (policy_kwargs or {})
        # The loaded training data, and whether setup_dataset has checked it and initialised from it.
        self._buffer: TrajectoryBuffer | None = None
        self._dataset_ready = False
        # Whether the target return follows the paper's rule (applied, again, by every setup_dataset),
        # and whether the policy's buffer holds a target yet (chosen, or by the rule).
        self._target_return_rule = target_return is None
        if target_return is not None:  # (unset: the property infers it, also for zips saved without it)
            self._target_return_applied = True
        if env is None and dataset is not None:
            self._buffer = self._load_dataset(dataset)
            env = self._buffer.make_env(eval_env=True)

        super().__init__(
            policy=policy,
            env=env,
            learning_rate=learning_rate,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            support_multi_env=True,
            seed=seed,
        )
        if self.env is not None:
            check_action_space(self.action_space)
        self.batch_size = batch_size
        self.context_len = context_len
        self.n_diffusion_steps = n_diffusion_steps
        self.dt3_loss_coef = dt3_loss_coef
        self.dt3_loss = dt3_loss
        self.dt3_loss_reduction = dt3_loss_reduction
        self.refiner_stop_gradient = refiner_stop_gradient
        self.window_sampling = window_sampling
        self.precision = precision
        self.compile = compile
        self.refiner_type = refiner_type
        self.rtg_scale_factor = rtg_scale_factor
        self.return_scale = return_scale
        self.warmup_steps = warmup_steps
        self.weight_decay = weight_decay
        self.max_grad_norm = max_grad_norm
        # Without a seed, drawn from numpy's global generator (not the OS), so that a global seed
        # (`set_random_seed(s)` before building the model) makes training reproducible, as with SB3's algorithms.
        # (`load` builds the model unseeded and then sets the saved generator: it takes no draw)
        self._rng = np.random.default_rng(
            seed if seed is not None or _LOADING.get() else np.random.randint(2**63 - 1, dtype=np.int64))
        # The dataset's reference scores (for normalised scores), kept when the dataset is not.
        self.ref_min_score: float | None = None
        self.ref_max_score: float | None = None

        if _init_setup_model:
            if self.env is None:
                raise ValueError(
                    "DRDT3 needs an env to evaluate on: pass env=..., or a dataset that stores its "
                    "environment spec (a Minari dataset built with its env) and env=None."
                )
            self._setup_model()
            if target_return is not None:
                self.policy.set_target_return(target_return)
            if self._buffer is not None:
                self.setup_dataset()

    # ------------------------------------------------------------------ set-up
    def _setup_model(self) -> None:
        self._setup_lr_schedule()
        # (zips saved before an option existed get the value they were trained with from `load`: see
        # `serialization.LEGACY_DEFAULTS`)
        self._load_legacy_attributes()
        self._amp_dtype = self._resolve_precision()
        self._compiled_losses = None
        BaseAlgorithm.set_random_seed(self, self.seed)  # (not ours: that would also restart `_rng`, restored by load)
        self.policy_kwargs = {**self.policy_kwargs}
        self.policy_kwargs.setdefault("max_timestep", self._default_max_timestep())
        policy_kwargs = dict(self.policy_kwargs)  # (the stored kwargs keep `optimizer_kwargs` for rebuilds and zips)
        optimizer_kwargs = dict(policy_kwargs.pop("optimizer_kwargs", None) or {})
        optimizer_kwargs.setdefault("weight_decay", self.weight_decay)
        built_with = {name: value for name, value in (self.__dict__.get("_policy_defaults") or {}).items()
                      if name not in policy_kwargs and _names_parameter(self.policy_class, name)}
        self.policy = self.policy_class(  # type: ignore[assignment]
            self.observation_space,
            self.action_space,
            self.lr_schedule,
            **{name: getattr(self, name) for name in _ALGORITHM_LEVEL_POLICY_ARGS},
            optimizer_kwargs=optimizer_kwargs,
            **policy_kwargs,
            **built_with,
        )
        self.policy = self.policy.to(self.device)
        # The values the network took from the policy's defaults, saved with the model (outside `policy_kwargs`,
        # which stay the user's): a later change of a default cannot change a loaded network.
        self._policy_defaults = {name: getattr(self.policy, name) for name in RECORDED_POLICY_DEFAULTS
                                 if name not in self.policy_kwargs and hasattr(self.policy, name)
                                 and _names_parameter(self.policy_class, name)}
        if self.compile:
            self.policy.compile()  # acting too: predict goes through the policy's __call__ (compiled per n_envs)

    def _load_legacy_attributes(self) -> None:
        """Attributes of zips saved by 0.1 under other names (``load`` puts them in ``__dict__``)."""
        attrs = self.__dict__
        if "refiner" in attrs:  # the refiner's type was the attribute `refiner` (now the policy's module only)
            attrs["refiner_type"] = attrs.pop("refiner")
        if "target_return" in attrs:  # a float synced into the policy's buffer (which the zip's weights hold)
            attrs["_target_return_rule"] = attrs.pop("target_return") is None
            attrs["_target_return_applied"] = not attrs["_target_return_rule"]

    def _default_max_timestep(self) -> int:
        """Timestep-embedding size: the dataset's longest episode, else the env's time limit, else 1000."""
        if self._buffer is not None:
            return int(self._buffer.max_timestep)
        spec = self.env.get_attr("spec", indices=[0])[0] if self.env is not None else None
        limit = getattr(spec, "max_episode_steps", None)
        return int(limit) if limit else 1000

    # ------------------------------------------------------------------ the dataset handshake
    def setup_dataset(self, source: Any = None) -> TrajectoryBuffer:
        """Load the training data, check it against the model and initialise from it, once.

        ``learn`` calls it (a no-op after the first time); call it yourself to load or check the data
        before training, or to switch to another dataset. It

        - loads ``source`` (anything ``dataset=`` takes; ``None``: ``self.dataset``, loaded on the first
          call only; a new ``source`` becomes ``self.dataset``);
        - checks its observation and action spaces against the model's, and that its actions lie in
          the action bounds;
        - sizes the timestep table, once: a model whose policy was built before the data was seen,
          with the table's size guessed (the env's time limit) rather than given
          (``policy_kwargs=dict(max_timestep=...)``), is rebuilt with one row per step of the longest
          episode, before any training (the same network as a model given the data at construction);
        - stores the observation statistics (unless set already: a trained or loaded model keeps its
          own), the dataset's reference scores, and the target return by the paper's rule when none
          was chosen.

        :return: the loaded :class:`~sb3_drdt3.data.TrajectoryBuffer`.
        :raises DatasetError: no dataset, an unreadable one, or one that does not fit the model.
        """
        if source is None and self._dataset_ready:
            return self._buffer  # type: ignore[return-value]
        buffer = self._get_buffer() if source is None else self._load_dataset(source)
        # Checked before anything changes: refused data leaves the model with the data it had
        buffer.check_env(self.observation_space, self.action_space)
        check_actions_within(buffer.actions, self.action_space)
        if source is not None:
            self.dataset, self._buffer = source, buffer
        if self._timestep_table_is_a_guess() and buffer.max_timestep != self.policy.max_timestep:
            self._rebuild_policy(buffer.max_timestep)
        self._init_from_buffer(buffer)
        self._dataset_ready = True
        return buffer

    def _timestep_table_is_a_guess(self) -> bool:
        """Whether the policy's timestep table still has its guessed size (untrained, no data seen, no
        ``max_timestep`` asked for): the dataset or incoming weights may resize it."""
        return not bool(self.policy.stats_initialized) and not getattr(self, "_max_timestep_given", False)

    def _rebuild_policy(self, max_timestep: int) -> None:
        """Build the (untrained) policy again with a timestep table of ``max_timestep`` rows, keeping an
        asked target return and a ``policy.compile()`` done on the old one."""
        target = None if self._target_return_rule else self.target_return
        compiled = getattr(self.policy, "_compiled_call_impl", None) is not None
        compile_kwargs = getattr(self.policy, "_compile_kwargs", {})
        self.policy_kwargs["max_timestep"] = int(max_timestep)
        with _global_generators_kept():  # (the rebuild seeds them with the model's seed, as the model's set-up did)
            self._setup_model()
        if target is not None:
            self.policy.set_target_return(target)
        if compiled and not self.compile:
            self.policy.compile(**compile_kwargs)

    def _load_dataset(self, source: Any) -> TrajectoryBuffer:
        if isinstance(source, TrajectoryBuffer):
            return source
        if source is None:
            raise DatasetError(
                "DRDT3 learns from a fixed dataset and none was given: pass dataset=... to "
                "DRDT3(...) or to DRDT3.load(path, env=env, dataset=...), or call model.setup_dataset(source)."
            )
        return load_trajectories(source, seed=self.seed or 0)

    def _get_buffer(self) -> TrajectoryBuffer:
        """The training data, loaded from ``self.dataset`` on first use (unchecked: see :meth:`setup_dataset`)."""
        if self._buffer is None:
            self._buffer = self._load_dataset(self.dataset)
        return self._buffer

    def _init_from_buffer(self, buffer: TrajectoryBuffer) -> None:
        """Store statistics, reference scores and the target return from ``buffer`` (the part of
        :meth:`setup_dataset` after loading and checking; every caller passes data that passed its checks)."""
        if buffer.max_timestep > self.policy.max_timestep and self.verbose >= 1:
            warnings.warn(
                f"The dataset has episodes of {buffer.max_timestep} steps but the timestep embedding "
                f"has {self.policy.max_timestep} rows: later timesteps share the last row. Set "
                "policy_kwargs=dict(max_timestep=...) to change it.",
                stacklevel=2,
            )
        if not bool(self.policy.stats_initialized):
            self.policy.set_statistics(buffer.obs_mean, buffer.obs_std)
        self.ref_min_score, self.ref_max_score = buffer.ref_min_score, buffer.ref_max_score
        if self._target_return_rule:
            # The rule stays in force (a later setup_dataset with other data re-applies it).
            best = float(np.max(buffer.episode_returns))
            eta = self.rtg_scale_factor
            self.policy.set_target_return(best * eta if best >= 0 else best / eta)
            self._target_return_applied = True

    # ------------------------------------------------------------------ env handling
    @staticmethod
    def _wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        env = BaseAlgorithm._wrap_env(env, verbose, monitor_wrapper)
        layer = env
        while isinstance(layer, VecEnvWrapper):
            if isinstance(layer, VecNormalize) and layer.norm_obs:
                warnings.warn(
                    "The env chain holds a VecNormalize with norm_obs=True: the policy normalises observations "
                    "with the dataset's statistics itself, so it would see them normalised twice (unless the "
                    "dataset holds normalised observations). Use VecNormalize(..., norm_obs=False), or no "
                    "VecNormalize (its rewards are not needed: the return-to-go uses the env's own).",
                    UserWarning,
                    stacklevel=3,
                )
                break
            layer = layer.venv
        # The tag must come from the outermost wrapper: a VecRewardFeedback further in a user's chain
        # gets one more on top, which passes on the inner one's rewards (see sb3_drdt3.wrappers).
        if not isinstance(env, VecRewardFeedback):
            env = VecRewardFeedback(env)
        return env

    def wrap_env(self, env: GymEnv | str) -> VecEnv:
        """A gym env, VecEnv or env id -> a VecEnv ready for ``evaluate_policy(model, env)``.

        Adds SB3's ``Monitor`` (single envs) and the reward feedback the policy needs.
        """
        if isinstance(env, str):
            import gymnasium as gym

            env = gym.make(env)
        return self._wrap_env(env, self.verbose)

    @property
    def target_return(self) -> float | None:
        """The return-to-go every new episode starts from: the policy's ``target_return`` buffer (saved
        with the weights). ``None`` until chosen or set from the dataset by the paper's rule
        (:meth:`setup_dataset`). Setting ``None`` goes back to the rule (applied now if the data is set up,
        else by the next :meth:`setup_dataset` or ``learn``)."""
        if self.__dict__.get("policy") is None:
            return None
        rule = self.__dict__.get("_target_return_rule", True)
        # (zips from before `_target_return_applied` existed: a value was set iff the rule was off)
        if not self.__dict__.get("_target_return_applied", not rule):
            return None
        return float(self.policy.target_return.item())

    @target_return.setter
    def target_return(self, value: float | None) -> None:
        if value is not None:
            self.set_target_return(value)
            return
        self._target_return_rule = True
        self._target_return_applied = False
        self.policy.set_target_return(0.0)  # (predict acts on no stale target: the fresh model's value)
        if self._dataset_ready:
            self._init_from_buffer(self._buffer)  # type: ignore[arg-type]

    @contextlib.contextmanager
    def _target_return_kept(self) -> Iterator[None]:
        """Restore the target return afterwards, and whether the paper's rule (``target_return=None``) is in
        force for a later :meth:`setup_dataset` (target sweeps set other targets meanwhile)."""
        value = float(self.policy.target_return.item())
        names = ("_target_return_rule", "_target_return_applied")
        saved = {name: self.__dict__[name] for name in names if name in self.__dict__}  # (older zips lack some)
        try:
            yield
        finally:
            self.policy.set_target_return(value)
            for name in names:
                if name in saved:
                    self.__dict__[name] = saved[name]
                else:
                    self.__dict__.pop(name, None)

    def set_target_return(self, target_return: float) -> None:
        """Change the return-to-go new episodes start from (e.g. to sweep target returns)."""
        self.policy.set_target_return(float(target_return))
        self._target_return_rule = False
        self._target_return_applied = True

    @property
    def refiner(self) -> str | None:
        """Deprecated: :attr:`refiner_type` (the refiner *module* is ``model.policy.refiner``)."""
        warnings.warn("DRDT3.refiner is now DRDT3.refiner_type.", DeprecationWarning, stacklevel=2)
        return self.refiner_type

    # ------------------------------------------------------------------ learning
    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        if isinstance(callback, list):
            callback = CallbackList(callback)
        if not isinstance(callback, BaseCallback):
            callback = ConvertCallback(callback)
        if type(callback) is ProgressBarCallback:
            callback = GradientStepProgressBar()
        if progress_bar:
            callback = CallbackList([callback, GradientStepProgressBar()])
        self._adapt_callbacks(callback)
        callback.init_callback(self)
        return callback

    def _adapt_callbacks(self, callback: BaseCallback) -> None:
        """Fit SB3's callbacks to offline training, recursing into lists and children: every EvalCallback's
        env gets the reward feedback, SB3's progress bar counts gradient steps, and a callback that counts
        env episodes (which offline training never runs) is refused."""
        if isinstance(callback, StopTrainingOnMaxEpisodes):
            raise ValueError(
                "StopTrainingOnMaxEpisodes counts the episodes of the training env, and offline training steps "
                "no env (one timestep is one gradient step), so it would never stop training. Use "
                "total_timesteps, or StopTrainingOnRewardThreshold / StopTrainingOnNoModelImprovement inside "
                "an EvalCallback."
            )
        if isinstance(callback, EvalCallback):
            callback.eval_env = self._wrap_env(callback.eval_env, self.verbose)
        if isinstance(callback, CallbackList):  # SB3's progress bar advances by n_envs per call
            callback.callbacks = [
                GradientStepProgressBar() if type(child) is ProgressBarCallback else child
                for child in callback.callbacks
            ]
        for child in getattr(callback, "callbacks", []):
            self._adapt_callbacks(child)
        for attr in ("callback", "callback_on_new_best", "callback_after_eval"):
            child = getattr(callback, attr, None)
            if isinstance(child, BaseCallback):
                self._adapt_callbacks(child)

    def learn(
        self: SelfDRDT3,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int | None = 1000,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfDRDT3:
        """Train for ``total_timesteps`` gradient steps on the dataset.

        :param total_timesteps: gradient steps (one callback ``on_step`` each).
        :param callback: SB3 callback(s): EvalCallback, CheckpointCallback, the StopTraining callbacks of an
            EvalCallback... work; ``StopTrainingOnMaxEpisodes`` is refused (no env episodes run here), and
            ``self.locals`` holds no ``dones`` / ``infos`` / ``rewards``.
        :param log_interval: dump the logger every this many gradient steps (``None`` or 0: never).
        :param tb_log_name: TensorBoard run name (default: the algorithm's class name, ``"DRDT3"``, ``"DT3"``
            or ``"DT"``, as SB3's algorithms use theirs).
        :param reset_num_timesteps: start the step count at 0 (False: continue it).
        :param progress_bar: show a tqdm/rich progress bar.

        A learning-rate schedule sees SB3's progress remaining, ``1 - num_timesteps / total`` before
        each step, where ``total`` is this call's end (``total_timesteps``, plus the steps already
        done when ``reset_num_timesteps=False``). So ``learn(a); learn(b, reset_num_timesteps=False)``
        runs the schedule over ``a`` steps, then over the last ``b`` of ``a + b``: it equals
        ``learn(a + b)`` only with a constant learning rate. Resuming a checkpoint saved at step ``a``
        of ``learn(a + b)`` with ``learn(b, reset_num_timesteps=False)`` equals ``learn(a + b)``. The
        warm-up counts gradient steps (``_n_updates``) and never restarts.
        """
        buffer = self.setup_dataset()
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name or type(self).__name__, progress_bar
        )
        callback.on_training_start(locals(), globals())
        start = time.time()
        steps_at_start = self.num_timesteps
        while self.num_timesteps < total_timesteps:
            callback.on_rollout_start()
            # The progress before this step (SB3's off-policy algorithms train on the progress after the
            # step's count, 1 - k / total for step k; here step k sees 1 - (k - 1) / total, so a schedule's
            # first value is used and its last is not): the first step of a continued learn() must not
            # reuse the previous call's final value.
            self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
            losses = self.train_step(buffer)  # (counts itself in _n_updates)
            self.num_timesteps += 1
            self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
            callback.update_locals(locals())
            keep_going = callback.on_step()
            callback.on_rollout_end()
            if log_interval and (self.num_timesteps % log_interval == 0 or not keep_going):
                self._record_losses(losses, start, steps_at_start)
                self.logger.dump(step=self.num_timesteps)
            if not keep_going:
                break
        callback.on_training_end()
        return self

    def _learning_rate_now(self) -> float:
        warmup = min(1.0, (self._n_updates + 1) / max(1, self.warmup_steps))
        return float(self.lr_schedule(self._current_progress_remaining)) * warmup

    def train_step(self, buffer: TrajectoryBuffer) -> dict[str, th.Tensor | float]:
        """One gradient step on ``batch_size`` windows; returns the losses (detached tensors) for logging.

        They are turned into floats only when logged, so the step never waits for the device. The step counts in
        ``_n_updates`` (the learning-rate warm-up's clock), called from ``learn`` or on its own.
        """
        batch = buffer.sample(self.batch_size, self.context_len, rng=self._rng,
                              align=self.window_sampling)
        # Dropout and diffusion noise draw from torch's RNG seeded from the model's own generator
        # (saved with the model), so a run depends only on its seed, even across save/load.
        step_seed = int(self._rng.integers(2**62))
        devices = [self.device.index or 0] if self.device.type == "cuda" else []
        with th.random.fork_rng(devices=devices):
            if devices:
                th.manual_seed(step_seed)
            else:  # (th.manual_seed would also queue the seed for CUDA, changing a GPU's generator outside the fork)
                th.random.default_generator.manual_seed(step_seed)
            return self._gradient_step(batch)

    def _gradient_step(self, batch: TrajectoryBatch) -> dict[str, th.Tensor | float]:
        policy = self.policy
        if not policy.training:
            policy.set_training_mode(True)
        states, actions, rtg, timesteps, mask = policy.batch_to_tensors(batch)
        losses = self._loss_function()(states, actions, rtg, timesteps, mask)

        lr = self._learning_rate_now()
        for group in policy.optimizer.param_groups:
            group["lr"] = lr
        policy.optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        grad_norm = th.nn.utils.clip_grad_norm_(policy.parameters(), self.max_grad_norm)
        policy.optimizer.step()
        self._n_updates += 1
        forget_fast_actor(policy)  # (also for an optimizer without the policy's step hook: eager predict re-prepares)
        out: dict[str, th.Tensor | float] = {k: v.detach() for k, v in losses.items()}
        out.update(learning_rate=lr, grad_norm=grad_norm.detach())
        return out

    def _loss_function(self):
        """:meth:`compute_losses`, or its ``torch.compile``'d version with ``compile=True`` (built once)."""
        if not self.compile:
            return self.compute_losses
        if getattr(self, "_compiled_losses", None) is None:
            # On CPU, inductor's own per-element random numbers (dropout masks, diffusion noise) cost more
            # than fusing saves; `fallback_random` draws them with torch's own kernels instead
            # (benchmarks/README.md, "Training fast path"). On GPUs inductor's fused RNG is the fast one.
            options = {"fallback_random": True} if self.device.type == "cpu" else None
            self._compiled_losses = compile_method(self.compute_losses, options=options)  # (own dynamo cache)
        return self._compiled_losses

    def compute_losses(
        self, states: th.Tensor, actions: th.Tensor, returns_to_go: th.Tensor, timesteps: th.Tensor, mask: th.Tensor
    ) -> dict[str, th.Tensor]:
        """The training losses of one batch of windows (the forward pass of a gradient step).

        :param states: ``(B, K, obs_dim)`` raw states; ``actions`` ``(B, K, act_dim)`` scaled to
            ``[-1, 1]``; ``returns_to_go`` ``(B, K)`` raw; ``timesteps`` ``(B, K)`` int64; ``mask``
            ``(B, K)`` bool (see :meth:`SeqPolicy.batch_to_tensors`).
        :return: fp32 scalars ``loss`` (what is minimised), and ``dt3_loss`` / ``diffusion_loss``
            where they apply: ``loss = diffusion_loss + zeta * dt3_loss`` with a refiner, else
            ``loss = dt3_loss``.
        """
        policy = self.policy
        with self._autocast():
            # coarse (B, K, A); condition (B, K, C): what the refiner sees (the coarse action, by default)
            coarse, condition = policy.coarse_and_condition(states, actions, returns_to_go, timesteps, mask)
        coarse = coarse.float()
        loss = th.zeros((), device=coarse.device)
        out: dict[str, th.Tensor] = {}
        if self.dt3_loss is not None:
            real = mask.unsqueeze(-1).to(coarse.dtype)  # (B, K, 1)
            error = (coarse - actions).abs() if self.dt3_loss == "l1" else (coarse - actions).square()
            per_step = real.sum() * (coarse.shape[-1] if self.dt3_loss_reduction == "mean" else 1)
            dt3 = (error * real).sum() / per_step
            weight = self.dt3_loss_coef if policy.refiner is not None else 1.0
            loss = loss + weight * dt3
            out["dt3_loss"] = dt3
        if policy.refiner is not None:
            # The newest position (K-1) is real in every left-padded window. (With DT's uniform window starts
            # it is never one of an episode's first K-1 steps: `TrajectoryBuffer.sample`.)
            condition = condition[:, -1].detach() if self.refiner_stop_gradient else condition[:, -1]
            with self._autocast():
                diff = policy.refiner.loss(actions[:, -1], condition)
            loss = loss + diff
            out["diffusion_loss"] = diff
        out["loss"] = loss
        return out

    def _autocast(self):
        """bf16 autocast on the model's device with ``precision="bf16"`` (where supported), else a no-op."""
        dtype = getattr(self, "_amp_dtype", None)
        if dtype is None:
            return contextlib.nullcontext()
        return th.autocast(self.device.type, dtype=dtype)

    @property
    def trains_in(self) -> str:
        """The precision the training forward actually runs in: ``"bf16"`` where ``precision="bf16"`` and this
        device supports it, else ``"fp32"`` (``precision`` keeps what was asked, for a machine that has it)."""
        return "bf16" if getattr(self, "_amp_dtype", None) is not None else "fp32"

    def _resolve_precision(self) -> th.dtype | None:
        """The autocast dtype for ``self.precision``; warns and returns None (fp32) where bf16 is unsupported."""
        if self.precision == "fp32":
            return None
        supported, why = bf16_support(self.device)
        if not supported:
            if not self.__dict__.get("_precision_warned", False):  # (once per model, not per rebuild)
                warnings.warn(f"precision='bf16' is not supported here ({why}): training in fp32.", stacklevel=3)
                self._precision_warned = True
            return None
        return th.bfloat16

    def _record_losses(self, losses: dict[str, th.Tensor | float], start: float, steps_at_start: int) -> None:
        for key, value in losses.items():
            self.logger.record(f"train/{key}", float(value))
        elapsed = max(time.time() - start, 1e-9)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")  # (as SB3's algorithms)
        self.logger.record("time/time_elapsed", int(elapsed), exclude="tensorboard")
        self.logger.record("time/gradient_steps_per_s", (self.num_timesteps - steps_at_start) / elapsed)
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        if self.ep_info_buffer:
            self.logger.record("rollout/ep_rew_mean", safe_mean([ep["r"] for ep in self.ep_info_buffer]))

    # ------------------------------------------------------------------ predict / save
    def predict(  # type: ignore[override]
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
        rewards: np.ndarray | None = None,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Actions for ``n_envs`` envs and the new K-step context (see :meth:`SeqPolicy.predict`).

        Pass the returned ``state`` back with ``episode_start`` on the next call, as with
        RecurrentPPO. Rewards are read from observations of a wrapped env (``model.wrap_env``) or
        given as ``rewards`` ``(n_envs,)``, the rewards of the previous step.
        """
        return self.policy.predict(observation, state, episode_start, deterministic, rewards=rewards)

    def set_random_seed(self, seed: int | None = None) -> None:
        """SB3's ``set_random_seed`` (torch, numpy, ``random``, the env's action space), and also this model's
        own generator, which draws the training windows and the seeds of dropout and diffusion noise: so
        ``set_random_seed(s)`` before ``learn`` makes the training reproducible, as with SB3's algorithms."""
        super().set_random_seed(seed)
        if seed is not None:
            self._rng = np.random.default_rng(seed)

    def set_parameters(
        self,
        load_path_or_dict: str | os.PathLike | io.BufferedIOBase | dict[str, Any],
        exact_match: bool = True,
        device: th.device | str = "auto",
    ) -> None:
        """SB3's ``set_parameters`` (a zip or ``get_parameters()``'s dict). A model that has not seen its data
        yet (before the first ``learn`` or ``setup_dataset``) still has a guessed timestep table; it is
        first rebuilt at the incoming weights' size, so weights move into a fresh model built with the same
        arguments. So are untrained weights (no observation statistics: a model's initial weights, taken
        before its data resized the table) restored after ``learn``: the model takes them at their table size,
        and the data's statistics and target again (the warm-up's step count ``_n_updates`` is not reset,
        as in SB3)."""
        flags = None  # the source's target-return flags: a zip saves them; weights alone (a dict) do not
        if isinstance(load_path_or_dict, dict):
            params = dict(load_path_or_dict)
            if "policy.optimizer" in params:
                # (torch's load_state_dict keeps the given state tensors: without a copy, two models given one
                # get_parameters() dict would share, and both update, the same AdamW moments)
                params["policy.optimizer"] = copy.deepcopy(params["policy.optimizer"])
        else:
            raw, data = read_model_zip(load_path_or_dict)
            params = load_from_zip_file(io.BytesIO(raw), device=device, load_data=False)[1]
            rule = data.get("_target_return_rule", True)
            flags = (rule, data.get("_target_return_applied", not rule))
        policy = params.get("policy") or {}
        table = policy.get("dt3.embed_timestep.weight")
        untrained = not bool(policy.get("stats_initialized", True))
        if table is None or table.shape[0] == self.policy.max_timestep:
            super().set_parameters(params, exact_match=exact_match, device=device)
        elif not (self._timestep_table_is_a_guess() or (untrained and not getattr(self, "_max_timestep_given", False))):
            raise ValueError(
                f"These weights' timestep table has {table.shape[0]} rows but this model's has "
                f"{self.policy.max_timestep} ("
                + ("policy_kwargs=dict(max_timestep=...)" if getattr(self, "_max_timestep_given", False) else "sized by its dataset's "
                   "longest episode") + f"). Build the model with policy_kwargs=dict(max_timestep={table.shape[0]}) "
                f"to take them, or load the weights' own zip with {type(self).__name__}.load."
            )
        else:
            old_policy, old_size = self.policy, self.policy_kwargs["max_timestep"]
            self._rebuild_policy(table.shape[0])
            try:
                super().set_parameters(params, exact_match=exact_match, device=device)
            except Exception:
                self.policy, self.policy_kwargs["max_timestep"] = old_policy, old_size  # (the model as it was)
                raise
        # The target return lives in the weights: they bring whether it was chosen (or set by the paper's rule,
        # which then re-applies to other data), so that `target_return`, `evaluate` and a later `learn` agree
        # with what predict starts from. Weights alone (`get_parameters()`): a nonzero target counts as
        # chosen, zero as none (what a model without a target holds).
        target = policy.get("target_return")
        if _LOADING.get():
            return  # (`load`: the zip's own flags are in force)
        if target is not None:
            if flags is None:
                flags = (False, True) if float(target) != 0.0 else (True, False)
            self._target_return_rule, self._target_return_applied = flags
        # Weights of a model that had not seen data (no statistics, or the paper's rule not applied yet) on a model
        # that has: take the data's statistics and target again, as a fresh model would, rather than train or act
        # on unnormalised observations from a zero return (setup_dataset() would see the data as done).
        if self._dataset_ready and (not bool(self.policy.stats_initialized)
                                    or (self._target_return_rule and not self._target_return_applied)):
            self._init_from_buffer(self._buffer)

    def _excluded_save_params(self) -> list[str]:
        # (the compiled loss and the autocast dtype are rebuilt from `compile`/`precision` on load)
        excluded = [*super()._excluded_save_params(), "_buffer", "_dataset_ready", "_compiled_losses", "_amp_dtype",
                    "_precision_warned"]
        if not isinstance(self.dataset, (str, Path)):
            excluded.append("dataset")  # never pickle a dataset object into the zip
        return excluded

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []

    def _setup_learn(self, *args: Any, **kwargs: Any) -> tuple[int, BaseCallback]:
        if self.env is None:
            raise ValueError(
                "DRDT3.learn needs an env for evaluation callbacks: load with "
                "DRDT3.load(path, env=env, dataset=...) or call model.set_env(env)."
            )
        return super()._setup_learn(*args, **kwargs)

    # ------------------------------------------------------------------ atomic save, safe load
    def save(
        self,
        path: str | os.PathLike | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """SB3's ``save`` (same zip format), atomic for a path: a complete file or the old one.

        The zip is written to a temporary file in the destination folder and moved over ``path``
        (``path.zip`` when ``path`` has no suffix) with ``os.replace`` once complete, so a crash or
        kill during the save (``CheckpointCallback``, ``EvalCallback``'s ``best_model.zip``, rl-zoo's
        final save) never destroys the last good model. File objects are written directly.
        """
        # The class the file is a model of (`load` compares it with the class that loads the file): this class,
        # or, for a model another of the three classes loaded, the class that file named.
        self.__dict__.setdefault("_saved_by", type(self).__name__)
        if isinstance(path, (str, os.PathLike)):
            with atomic_target(path) as tmp:
                super().save(tmp, exclude=exclude, include=include)
        else:
            super().save(path, exclude=exclude, include=include)

    #: policy_kwargs a subclass's constructor fills in when they are not given (DT: GPT-2 blocks)
    _policy_kwargs_defaults: dict[str, Any] = {}

    @classmethod
    def _completed_policy_kwargs(cls, given: dict[str, Any], raw: bytes, decoded: dict[str, Any] | None) -> dict[str, Any]:
        """``load(policy_kwargs=...)``'s dict completed as the constructor completed the saved one (SB3 refuses a
        load whose policy_kwargs differ from the zip's): the class's defaults, and the timestep table's size where
        the data chose it (not the user). So the dict a model was built with loads it."""
        given = {**cls._policy_kwargs_defaults, **given}
        data = read_model_zip(io.BytesIO(raw))[1]
        saved = (decoded or {}).get("policy_kwargs", data.get("policy_kwargs"))  # (decoded where it was pickled)
        if isinstance(saved, dict) and "max_timestep" in saved and "max_timestep" not in given \
                and not data.get("_max_timestep_given", False):
            given["max_timestep"] = saved["max_timestep"]
        return given

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfDRDT3],
        path: str | os.PathLike | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        trusted: bool = False,
        **kwargs: Any,
    ) -> SelfDRDT3:
        """SB3's ``load``, safe by default: nothing in the file can run code.

        The pickled entries of the zip's ``data`` are rebuilt by an allow-list unpickler
        (:class:`sb3_drdt3.serialization.SafeUnpickler`: spaces, schedules, numpy arrays and
        generators, policy classes); the weights are read with ``torch.load(weights_only=True)``.

        :param path: the model file (``path`` or ``path.zip``) or a binary file object.
        :param env: the env to evaluate on (optional); other arguments as in SB3's ``load``.
        :param trusted: also unpickle types outside the allow-list (SB3's full cloudpickle), for a
            file whose origin you trust, e.g. one saved with a schedule *function*.
        :param kwargs: attributes to set on the loaded model (``dataset=...``, ``target_return=...``;
            ``target_return=None`` applies the paper's rule to the dataset at once, so it needs one).
            Without ``seed=...`` further training continues the saved run's random stream exactly (a resumed
            run equals an uninterrupted one); ``seed=s`` restarts it from ``s`` (and seeds the global
            generators, as SB3's ``load`` does), so two loads with different seeds train differently.
        :raises ModelFileError: a truncated, corrupt or non-model file (a ``ValueError``; names the file).
        :raises UnsafeModelError: the file asks for a type outside the allow-list (names the type).
        """
        source, custom_objects, missing = prepare_load(path, custom_objects, trusted=trusted)
        seed = kwargs.get("seed")
        kwargs = {**missing, **kwargs}  # (what an older zip lacks: the values it was trained with)
        if isinstance(kwargs.get("policy_kwargs"), dict):
            kwargs["policy_kwargs"] = cls._completed_policy_kwargs(kwargs["policy_kwargs"], source.getvalue(),
                                                                   custom_objects)
        # (the target lives in the policy's weights, loaded after SB3 sets the kwargs: set it after them)
        target = kwargs.pop("target_return", _UNSET)
        token = _LOADING.set(True)
        try:
            model = super().load(
                source,
                env=env,
                device=device,
                custom_objects=custom_objects,
                print_system_info=print_system_info,
                force_reset=force_reset,
                **kwargs,
            )
        except (pickle.UnpicklingError, EOFError, RuntimeError) as error:  # (SB3: torch.load(weights_only=True))
            where = repr(str(path)) if isinstance(path, (str, os.PathLike)) else "the file object"
            asked = re.search(r"GLOBAL ([\w.]+)", str(error))
            if not asked:
                if isinstance(error, RuntimeError) and "PytorchStreamReader" not in str(error):
                    raise
                raise ModelFileError(
                    f"Model file {where} is truncated or corrupt: a weights member (policy.pth, policy.optimizer.pth, "
                    f"pytorch_variables.pth) cannot be read ({type(error).__name__}: {str(error).splitlines()[0]}). "
                    "Load an intact copy, e.g. an earlier checkpoint, or save the model again."
                ) from error
            raise UnsafeModelError(
                f"Refusing to load {where}: one of its weights members (policy.pth, policy.optimizer.pth, "
                f"pytorch_variables.pth) holds pickled objects beyond tensors (it asks for `{asked.group(1)}`), which "
                "DRDT3's files never do. Load an intact copy, or one saved by model.save."
            ) from error
        finally:
            _LOADING.reset(token)
        saved_by = model.__dict__.pop("_saved_by", None)  # (older zips do not say)
        ours = (DRDT3, DT3, DT)  # (one policy, so each one's load reads the others' files; a user's subclass loading
        # its base class's file is the subclass's business; a list `in`, as a crafted entry may be unhashable)
        if cls in ours and saved_by in [c.__name__ for c in ours] and saved_by != cls.__name__:
            where = repr(str(path)) if isinstance(path, (str, os.PathLike)) else "The file object"
            warnings.warn(
                f"{where} holds a {saved_by} model, loaded here as a {cls.__name__}: it acts and trains as the saved "
                f"{saved_by} does (its network and options come from the file), but it is a {cls.__name__} instance. "
                f"Load it with {saved_by}.load(path) to keep its class.",
                UserWarning, stacklevel=2,
            )
            model._saved_by = saved_by  # (saved again, the file still names the class of its network)
        if seed is not None:
            model._rng = np.random.default_rng(seed)
        if target is not _UNSET:
            model.target_return = target
            if target is None:  # the paper's rule, applied now (else the saved target would act until learn)
                if model.dataset is None and model._buffer is None:
                    raise DatasetError(
                        "target_return=None asks for the paper's rule (eta x the best return of the training "
                        "data), which needs the dataset: pass dataset=... to DRDT3.load, or a number as target_return."
                    )
                model.setup_dataset()
        return model


class DT3(DRDT3):
    """Decision TTT: DRDT3 without the diffusion refiner (the coarse action is the action, L1 loss)."""

    def __init__(self, policy: str | type[SeqPolicy], env: GymEnv | str | None = None, dataset: Any = None, **kwargs: Any):
        kwargs.setdefault("refiner_type", None)
        kwargs.setdefault("dt3_loss", "l1")
        super().__init__(policy, env, dataset, **kwargs)


class DT(DRDT3):
    """Decision Transformer: GPT-2 blocks, no refiner, MSE action loss (Chen et al., 2021)."""

    _policy_kwargs_defaults = {"sequence_model": "gpt"}

    def __init__(self, policy: str | type[SeqPolicy], env: GymEnv | str | None = None, dataset: Any = None, **kwargs: Any):
        kwargs.setdefault("refiner_type", None)
        kwargs.setdefault("dt3_loss", "l2")
        kwargs.setdefault("dt3_loss_reduction", "mean")  # DT's MSE: the mean over action dimensions too
        kwargs["policy_kwargs"] = {**self._policy_kwargs_defaults, **(kwargs.pop("policy_kwargs", None) or {})}
        super().__init__(policy, env, dataset, **kwargs)
