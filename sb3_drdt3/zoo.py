"""rl-zoo3 integration: train, tune and replay DRDT3 / DT3 / DT with rl-zoo's command line.

    python -m sb3_drdt3.train --algo drdt3 --env Hopper-v5 -conf zoo_hyperparams/drdt3.yml -f logs/
    python -m sb3_drdt3.enjoy --algo drdt3 --env Hopper-v5 -f logs/ --no-render

Every rl-zoo flag works and the logs folder has rl-zoo's layout (``logs/drdt3/Hopper-v5_1/`` with
``Hopper-v5.zip``, ``best_model.zip``, ``evaluations.npz``, ``Hopper-v5/config.yml``...). rl-zoo has no
plugin entry point, so :func:`register` adds the three algorithms to ``rl_zoo3.utils.ALGOS`` and their
Optuna samplers / converters to ``rl_zoo3.hyperparams_opt``, and the entry points run rl-zoo's own
``train()`` / ``enjoy()`` with two contained substitutions:

* ``train`` uses :class:`OfflineExperimentManager`, an ``ExperimentManager`` subclass that changes
  nothing for other algorithms. For ours: ``n_timesteps``, ``--eval-freq`` and ``--save-freq`` count
  gradient steps; ``n_envs`` is forced to 1 (no env is stepped for training); VecNormalize and frame
  stacking are refused (the policy normalises with the dataset's statistics and reads the rewards
  that :class:`~sb3_drdt3.wrappers.VecRewardFeedback` attaches, which must be the outermost
  wrapper); the YAML may hold ``eval_env_kwargs`` (the dataset's evaluation env spec),
  ``search_space`` (narrows the ``-optimize`` search), ``env_from_dataset`` and ``eval_maze`` (see
  below); ``--trial-id`` also accepts trial 0 and merges the trial's ``policy_kwargs`` into the
  YAML's instead of replacing them.
* ``enjoy`` wraps the env it creates with ``VecRewardFeedback`` (outermost), since rl-zoo's loop
  steps its own env and calls ``model.predict`` on the observations, which need the rewards; it
  replays on the ``eval_env_kwargs`` the run's ``config.yml`` recorded (with ``--env-kwargs`` on
  top) when there are some.

The YAML keys are rl-zoo's (``n_timesteps``, ``policy``, ``policy_kwargs``, ``env_kwargs``,
``vec_env_wrapper``, ``callback``...); every other key is a constructor argument of
:class:`~sb3_drdt3.DRDT3` (``dataset``, ``target_return``, ``return_scale``...), except these
zoo keys:

* ``env_from_dataset: true``: the training env is the one the dataset's ``env_spec`` names (its
  kwargs and ``max_episode_steps``), read from the metadata of the local Minari dataset (see
  :func:`read_dataset_spec`); the YAML's ``env_kwargs`` / ``eval_env_kwargs`` are then only the
  fallback, used with a printed note when the dataset is not in the local store or stores no spec.
  ``--env-kwargs`` goes on top. The dataset's reference scores are printed (they normalise scores
  through the model, see :mod:`sb3_drdt3.evaluation`); a dataset without them gets a note.
* ``eval_maze: data | eval_spec``: which env the evaluation envs (EvalCallback, enjoy) use, read from
  the dataset's metadata (with or without ``env_from_dataset``, which decides the training env only).
  ``data``: the env the data was collected in (for AntMaze, the data's maze layout: the one D4RL's
  and CORL's published numbers evaluate on); ``eval_spec``: the dataset's ``eval_env_spec``
  (Minari's, for umaze D4RL's rotated "eval" maze), else the YAML's ``eval_env_kwargs``. Without
  ``eval_maze``: ``eval_spec`` with ``env_from_dataset``; without either key the dataset's metadata is
  not read (rl-zoo's rule: ``eval_env_kwargs``, else ``env_kwargs``). ``--eval-env-kwargs`` overrides
  all of these.

The choice made is recorded in the run's ``config.yml``: ``env_kwargs`` and ``eval_env_kwargs`` as
used, ``eval_maze``, and ``dataset_envs`` (where each env came from and the reference scores); see
:func:`resolve_envs`.
"""

from __future__ import annotations

import argparse
import copy
import inspect
import os
import sys
import warnings
from collections import OrderedDict
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from pprint import pprint
from typing import Any

import gymnasium as gym
import minari
import optuna
from gymnasium.envs.registration import EnvSpec
from stable_baselines3.common.vec_env import VecEnv

from sb3_drdt3.data import DatasetError, TrajectoryBuffer
from sb3_drdt3.data._minari import dataset_exists, env_specs, load_minari
from sb3_drdt3.drdt3 import DRDT3, DT, DT3
from sb3_drdt3.serialization import load_zoo_yaml, safe_yaml
from sb3_drdt3.wrappers import VecRewardFeedback

try:  # rl-zoo is an optional dependency (extra "zoo")
    import rl_zoo3.enjoy
    import rl_zoo3.exp_manager
    import rl_zoo3.train
    import rl_zoo3.utils
    from rl_zoo3.exp_manager import ExperimentManager
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER
    from rl_zoo3.utils import ALGOS, StoreDict
except ImportError as error:  # pragma: no cover - depends on the installation
    raise ImportError(
        "sb3_drdt3.zoo needs rl-zoo3 and optuna: pip install 'sb3_drdt3[zoo]'"
    ) from error

__all__ = [
    "OFFLINE_ALGOS",
    "DEFAULT_SEARCH_SPACE",
    "EVAL_MAZE_CHOICES",
    "DatasetSpec",
    "OfflineExperimentManager",
    "ResolvedEnvs",
    "convert_drdt3_params",
    "enjoy",
    "env_kwargs_of_spec",
    "read_dataset_spec",
    "register",
    "register_envs",
    "resolve_envs",
    "sample_drdt3_params",
    "sample_dt3_params",
    "train",
]

#: rl-zoo algorithm names of this package.
OFFLINE_ALGOS: dict[str, type[DRDT3]] = {"drdt3": DRDT3, "dt3": DT3, "dt": DT}

#: Optuna search space of ``-optimize``. A list is a categorical choice; a mapping
#: ``{low, high, log}`` a range (of integers for ``batch_size``, ``context_len`` and ``n_diffusion_steps``,
#: whose bounds and choices must be whole numbers; of floats otherwise; ``embed_dim`` takes choices only, each
#: a multiple of ``n_heads``). A YAML entry's ``search_space`` overrides single parameters
#: (``null`` removes one from the search: the YAML value is used). Every value must be a number; a string
#: that spells one (PyYAML reads ``1e-4`` as the string '1e-4') is read as that number.
DEFAULT_SEARCH_SPACE: dict[str, Any] = {
    "learning_rate": {"low": 1e-5, "high": 1e-3, "log": True},
    "batch_size": [256, 512, 1024, 2048],
    "context_len": [2, 4, 6, 10, 20],
    "embed_dim": [64, 128, 256],
    "dt3_loss_coef": [0.05, 0.1, 0.2, 0.5, 1.0],  # zeta (DRDT3 only)
    "n_diffusion_steps": [3, 5, 10, 20],  # N (DRDT3 only)
    "rtg_scale_factor": {"low": 0.8, "high": 1.5},  # eta: target = eta * best dataset return
}
# Parameters that only exist with the diffusion refiner.
_REFINER_PARAMS = ("dt3_loss_coef", "n_diffusion_steps")
# Parameters that go into policy_kwargs rather than the constructor.
_POLICY_PARAMS = ("embed_dim",)
# Integer parameters: their ranges are sampled with suggest_int, their bounds and choices must be integers.
_INT_PARAMS = ("batch_size", "context_len", "embed_dim", "n_diffusion_steps")
# ... and those taken as choices only (embed_dim must be a multiple of n_heads, which a range cannot know).
_CHOICE_PARAMS = {"embed_dim": "each a multiple of the attention's n_heads, e.g. [64, 128, 256]"}


def register_envs() -> None:
    """Register Gymnasium-Robotics' envs (AntMaze, Adroit) when the package is installed."""
    try:
        import gymnasium_robotics
    except ImportError:  # pragma: no cover - an optional dependency in practice always present
        return
    gym.register_envs(gymnasium_robotics)


def _number(name: str, value: Any) -> float | int:
    """A search-space value as a number. YAML 1.1 (PyYAML) reads ``1e-4`` (no dot) as the string '1e-4':
    such strings are read as the float they spell, as in rl-zoo's own float ranges; anything else is refused."""
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise ValueError(f"search_space[{name!r}]: {value!r} is not a number (every searchable parameter is numeric).")
    if isinstance(value, str):
        try:
            return int(value) if value.strip().lstrip("+-").isdigit() else float(value)
        except ValueError:
            raise ValueError(f"search_space[{name!r}]: {value!r} is not a number (every searchable parameter is numeric).") from None
    return value


def _integer(name: str, value: float | int) -> int:
    """An integer parameter's bound or choice: an integral number (``64``, ``'1e2'``), else refused."""
    if float(value) != int(value):
        raise ValueError(
            f"search_space[{name!r}]: {value!r} is not an integer ({name} is a whole number; a range of it is "
            "sampled as integers, e.g. {low: 2, high: 20})."
        )
    return int(value)


def _check_distribution(name: str, dist: Any) -> dict[str, Any] | list[Any]:
    """``dist`` checked and with numeric values: a non-empty list of choices or a ``{low, high, log}`` range."""
    if isinstance(dist, Mapping) and name in _CHOICE_PARAMS:
        raise ValueError(f"search_space[{name!r}] = {dict(dist)!r}: {name} takes a list of choices only "
                         f"({_CHOICE_PARAMS[name]}).")
    if isinstance(dist, Mapping):
        extra = set(dist) - {"low", "high", "log"}
        if "low" not in dist or "high" not in dist or extra:
            raise ValueError(
                f"search_space[{name!r}] = {dict(dist)!r}: a range needs exactly the keys low, high and optionally "
                "log, e.g. {low: 1.0e-5, high: 1.0e-3, log: true}."
            )
        low, high = _number(name, dist["low"]), _number(name, dist["high"])
        low, high = (_integer(name, low), _integer(name, high)) if name in _INT_PARAMS else (float(low), float(high))
        log = dist.get("log", False)
        if log not in (True, False):  # (0 and 1 too, as Optuna takes them)
            raise ValueError(f"search_space[{name!r}]: log must be true or false, got {log!r}.")
        if not low <= high or (log and low <= 0):
            raise ValueError(
                f"search_space[{name!r}]: needs low <= high{' and low > 0 (log: true)' if log else ''}, got "
                f"low={low}, high={high}."
            )
        return {"low": low, "high": high, "log": bool(log)}
    if isinstance(dist, (list, tuple)):
        if not dist:
            raise ValueError(f"search_space[{name!r}] is an empty list: give at least one choice, or null to keep the YAML value.")
        choices = [_number(name, value) for value in dist]
        return [_integer(name, value) for value in choices] if name in _INT_PARAMS else choices
    raise ValueError(f"search_space[{name!r}] must be a list of choices or a {{low, high, log}} mapping, got {dist!r}.")


def _search_space(search_space: dict[str, Any] | None, with_refiner: bool) -> dict[str, Any]:
    """The default space with ``search_space``'s entries on top, each checked (:func:`_check_distribution`)."""
    space = dict(DEFAULT_SEARCH_SPACE)
    unknown = set(search_space or {}) - set(space)
    if unknown:
        raise ValueError(
            f"Unknown search_space parameters {sorted(unknown)}: the searchable ones are {sorted(space)}."
        )
    space.update(search_space or {})
    if not with_refiner:
        for name in _REFINER_PARAMS:
            space.pop(name)
    return {name: _check_distribution(name, dist) for name, dist in space.items() if dist is not None}


def _suggest(trial: optuna.Trial, name: str, dist: dict[str, Any] | list[Any]) -> Any:
    """One trial value of a distribution checked by :func:`_check_distribution`."""
    if isinstance(dist, dict):
        suggest = trial.suggest_int if name in _INT_PARAMS else trial.suggest_float
        return suggest(name, dist["low"], dist["high"], log=dist["log"])
    return trial.suggest_categorical(name, list(dist))


def _sample(trial: optuna.Trial, search_space: dict[str, Any] | None, with_refiner: bool) -> dict[str, Any]:
    params = {name: _suggest(trial, name, dist) for name, dist in _search_space(search_space, with_refiner).items()}
    return convert_drdt3_params(params)


def sample_drdt3_params(
    trial: optuna.Trial,
    n_actions: int,
    n_envs: int,
    additional_args: dict,
    search_space: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """rl-zoo sampler for DRDT3: learning rate, batch size, K, embed dim, zeta, N and eta.

    The first four arguments are rl-zoo's sampler signature (unused here). ``search_space``
    overrides :data:`DEFAULT_SEARCH_SPACE`. Sampling ``rtg_scale_factor`` sets ``target_return``
    to None, so the target is ``rtg_scale_factor * best dataset return`` (the paper's rule).
    """
    return _sample(trial, search_space, with_refiner=True)


def sample_dt3_params(
    trial: optuna.Trial,
    n_actions: int,
    n_envs: int,
    additional_args: dict,
    search_space: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """rl-zoo sampler for DT3 and DT (no refiner: no zeta, no diffusion steps)."""
    return _sample(trial, search_space, with_refiner=False)


def convert_drdt3_params(params: dict[str, Any]) -> dict[str, Any]:
    """Optuna trial params -> constructor kwargs (rl-zoo's HYPERPARAMS_CONVERTER, used by ``--trial-id``)."""
    kwargs = dict(params)
    policy_kwargs = {name: kwargs.pop(name) for name in _POLICY_PARAMS if name in kwargs}
    if policy_kwargs:
        kwargs["policy_kwargs"] = policy_kwargs
    if "rtg_scale_factor" in kwargs:
        kwargs["target_return"] = None  # let eta set the target
    return kwargs


def register() -> None:
    """Add drdt3 / dt3 / dt to rl-zoo's algorithm, sampler and converter tables (idempotent)."""
    register_envs()
    ALGOS.update(OFFLINE_ALGOS)
    HYPERPARAMS_SAMPLER.update({"drdt3": sample_drdt3_params, "dt3": sample_dt3_params, "dt": sample_dt3_params})
    HYPERPARAMS_CONVERTER.update({name: convert_drdt3_params for name in OFFLINE_ALGOS})


def is_offline_algo(algo: str) -> bool:
    """Whether rl-zoo's ``algo`` name is one of this package's algorithms (or a subclass)."""
    cls = ALGOS.get(algo)
    return isinstance(cls, type) and issubclass(cls, DRDT3)


def default_config(algo: str) -> Path:
    """``zoo_hyperparams/<algo>.yml`` of this repository (a source / editable install)."""
    return Path(__file__).resolve().parent.parent / "zoo_hyperparams" / f"{algo}.yml"


def _eval_env_kwargs(
    yaml_eval_env_kwargs: dict[str, Any] | None, cli_env_kwargs: dict[str, Any] | None, env_kwargs: dict[str, Any]
) -> dict[str, Any]:
    """Kwargs of evaluation envs: the YAML's ``eval_env_kwargs`` updated with ``--env-kwargs``, else ``env_kwargs``."""
    if yaml_eval_env_kwargs is None:
        return dict(env_kwargs)
    return {**yaml_eval_env_kwargs, **(cli_env_kwargs or {})}


def _merge_policy_kwargs(base: Any, update: dict[str, Any]) -> dict[str, Any]:
    if isinstance(base, str):  # rl-zoo evaluates string policy_kwargs in exp_manager's namespace
        base = eval(base, vars(rl_zoo3.exp_manager))
    return {**(base or {}), **update}


# ---------------------------------------------------------------------- the dataset's env spec
#: Values of the YAML key ``eval_maze``: evaluate on the env the data was collected in (``data``)
#: or on the dataset's ``eval_env_spec`` (``eval_spec``, the default with ``env_from_dataset``).
EVAL_MAZE_CHOICES: tuple[str, ...] = ("data", "eval_spec")
# Zoo keys read by resolve_envs, removed before the constructor sees the hyperparameters.
_ENV_KEYS = ("env_from_dataset", "eval_maze", "dataset_envs")


def _note(text: str) -> None:
    print(f"[sb3_drdt3.zoo] {text}", flush=True)


@dataclass(frozen=True)
class DatasetSpec:
    """What a dataset's metadata says about its envs and scores (no episode is read).

    :param dataset_id: the dataset's id (or path)
    :param found: whether the dataset exists locally (False: every other field is None)
    :param env_spec: spec of the env the data was collected with (None: not stored)
    :param eval_env_spec: the dataset's evaluation env spec (None: not stored separately)
    :param ref_min_score: reference (random policy) return of the metadata, None when absent
    :param ref_max_score: reference (expert) return of the metadata, None when absent
    """

    dataset_id: str
    found: bool
    env_spec: EnvSpec | None = None
    eval_env_spec: EnvSpec | None = None
    ref_min_score: float | None = None
    ref_max_score: float | None = None


def read_dataset_spec(dataset: Any) -> DatasetSpec | None:
    """The env specs and reference scores a dataset stores, read from its metadata only.

    :param dataset: a Minari id of the local store (``$MINARI_DATASETS_PATH``), the directory of a
        Minari dataset, a :class:`minari.MinariDataset` or a :class:`~sb3_drdt3.data.TrajectoryBuffer`
    :return: the :class:`DatasetSpec` (``found=False`` for an id missing from the local store), or
        None for sources that carry no metadata (D4RL-style files and dicts, episode lists)
    """

    def from_minari(data: minari.MinariDataset, name: str) -> DatasetSpec:
        env_spec, eval_env_spec = env_specs(data)
        metadata = data.storage.metadata
        low, high = metadata.get("ref_min_score"), metadata.get("ref_max_score")
        return DatasetSpec(
            name, True, env_spec, eval_env_spec,
            None if low is None else float(low), None if high is None else float(high),
        )

    if isinstance(dataset, TrajectoryBuffer):
        return DatasetSpec(
            str(dataset.dataset_id), True, dataset.env_spec, dataset.eval_env_spec,
            dataset.ref_min_score, dataset.ref_max_score,
        )
    if isinstance(dataset, minari.MinariDataset):
        return from_minari(dataset, str(dataset.id))
    if not isinstance(dataset, (str, os.PathLike)):
        return None
    path = Path(dataset).expanduser()  # as load_trajectories reads it
    if path.is_dir():
        data_path = path / "data" if (path / "data" / "metadata.json").is_file() else path
        if not (data_path / "metadata.json").is_file():
            return None
        return from_minari(minari.MinariDataset(data_path), str(dataset))
    if path.is_file():
        return None  # a D4RL-style .hdf5/.npz file: no env spec
    if not dataset_exists(str(dataset)):
        return DatasetSpec(str(dataset), False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Minari's version-compatibility warnings
        return from_minari(load_minari(str(dataset)), str(dataset))


def env_kwargs_of_spec(spec: EnvSpec) -> dict[str, Any]:
    """``gym.make`` kwargs that rebuild ``spec`` on its id: its kwargs plus ``max_episode_steps``."""
    kwargs = copy.deepcopy(dict(spec.kwargs))
    if spec.max_episode_steps is not None:
        kwargs["max_episode_steps"] = int(spec.max_episode_steps)
    return kwargs


@dataclass
class ResolvedEnvs:
    """The training and evaluation env kwargs of a YAML entry, and where they came from.

    :param env_kwargs: ``gym.make`` kwargs of the training env
    :param eval_env_kwargs: ``gym.make`` kwargs of the evaluation envs
    :param eval_maze: ``data`` or ``eval_spec`` (see :data:`EVAL_MAZE_CHOICES`)
    :param env_source: where ``env_kwargs`` came from
    :param eval_source: where ``eval_env_kwargs`` came from
    :param ref_min_score: the dataset's reference scores (None: unknown or absent)
    :param ref_max_score: see ``ref_min_score``
    :param notes: what was read or fallen back on, to print
    """

    env_kwargs: dict[str, Any]
    eval_env_kwargs: dict[str, Any]
    eval_maze: str
    env_source: str
    eval_source: str
    ref_min_score: float | None = None
    ref_max_score: float | None = None
    notes: list[str] = field(default_factory=list)

    def record(self) -> dict[str, Any]:
        """The entries a run's ``config.yml`` gets: the kwargs used, ``eval_maze``, ``dataset_envs``."""
        scores = None if self.ref_min_score is None else [self.ref_min_score, self.ref_max_score]
        return {
            "env_kwargs": copy.deepcopy(self.env_kwargs),
            "eval_env_kwargs": copy.deepcopy(self.eval_env_kwargs),
            "eval_maze": self.eval_maze,
            "dataset_envs": {"env": self.env_source, "eval_env": self.eval_source, "reference_scores": scores},
        }


def _differences(a: Mapping[str, Any], b: Mapping[str, Any]) -> list[str]:
    return sorted(key for key in set(a) | set(b) if a.get(key) != b.get(key))


def resolve_envs(
    hyperparams: Mapping[str, Any], env_id: str, cli_env_kwargs: Mapping[str, Any] | None = None
) -> ResolvedEnvs:
    """The env kwargs a YAML entry trains and evaluates with (the zoo keys in the module docstring).

    Without ``env_from_dataset`` and ``eval_maze`` this is rl-zoo's rule plus the YAML's
    ``eval_env_kwargs``: training on ``env_kwargs``, evaluation on ``eval_env_kwargs`` (else on
    ``env_kwargs``), ``--env-kwargs`` on top.

    :param hyperparams: the YAML entry (``dataset``, ``env_kwargs``, ``eval_env_kwargs``,
        ``env_from_dataset``, ``eval_maze``)
    :param env_id: the env id being trained (the YAML key)
    :param cli_env_kwargs: ``--env-kwargs``, applied on top of both
    :raises ValueError: for an unknown ``eval_maze``, or ``eval_maze: eval_spec`` when neither the
        dataset nor the YAML gives an evaluation env
    """
    from_dataset = bool(hyperparams.get("env_from_dataset", False))
    eval_maze = hyperparams.get("eval_maze")
    if eval_maze is not None and eval_maze not in EVAL_MAZE_CHOICES:
        raise ValueError(f"eval_maze must be one of {list(EVAL_MAZE_CHOICES)}, got {eval_maze!r}.")
    yaml_env = hyperparams.get("env_kwargs")
    yaml_eval = hyperparams.get("eval_env_kwargs")
    cli = dict(cli_env_kwargs or {})
    notes: list[str] = []
    # eval_maze alone reads the dataset's specs too (for the evaluation envs only)
    spec = read_dataset_spec(hyperparams.get("dataset")) if from_dataset or eval_maze is not None else None
    name = repr(spec.dataset_id) if spec is not None else repr(hyperparams.get("dataset"))
    data_env = spec.env_spec if spec is not None else None  # the env the data was collected in

    def check_id(found: EnvSpec, what: str) -> None:
        if found.id != env_id:
            notes.append(
                f"The dataset {name}'s {what} is {found.id!r}, but the env trained is {env_id!r}: its kwargs "
                f"are applied to {env_id!r}. Train with --env {found.id} to use the dataset's env."
            )

    # ------------------------------------------------------------ training env
    if from_dataset and data_env is not None:
        check_id(data_env, "env_spec")
        data_kwargs = env_kwargs_of_spec(data_env)
        env_source = f"dataset {spec.dataset_id} env_spec"
        steps = data_kwargs.get("max_episode_steps")
        notes.append(f"Training env from the dataset {name}'s env_spec: {spec.env_spec.id}, max_episode_steps={steps}.")
        differing = _differences({k: v for k, v in (yaml_env or {}).items() if k in data_kwargs}, data_kwargs)
        if differing:
            notes.append(
                f"The YAML's fallback env_kwargs differ from the dataset's env_spec in {differing}: the "
                "dataset's are used."
            )
    else:
        data_kwargs = dict(yaml_env or {})
        env_source = "YAML env_kwargs"
        if from_dataset:
            why = (
                "is not in the local Minari store"
                if spec is not None and not spec.found
                else "stores no env_spec"
            )
            notes.append(
                f"env_from_dataset: the dataset {name} {why}, so the training env uses the YAML's env_kwargs "
                f"{data_kwargs} (check them against minari.load_dataset(id).spec.env_spec once it is local)."
            )
    env_kwargs = {**data_kwargs, **cli}

    # ------------------------------------------------------------ evaluation env
    maze = eval_maze or "eval_spec"
    if maze == "data" and data_env is not None and not from_dataset:
        check_id(data_env, "env_spec")
        eval_kwargs = {**env_kwargs_of_spec(data_env), **cli}
        eval_source = f"dataset {spec.dataset_id} env_spec (eval_maze: data, the env the data was collected in)"
    elif maze == "data":
        eval_kwargs = dict(env_kwargs)
        eval_source = f"{env_source} (eval_maze: data, the env the data was collected in)"
    elif spec is not None and spec.eval_env_spec is not None:
        check_id(spec.eval_env_spec, "eval_env_spec")
        eval_kwargs = {**env_kwargs_of_spec(spec.eval_env_spec), **cli}
        eval_source = f"dataset {spec.dataset_id} eval_env_spec"
    elif yaml_eval is not None:
        eval_kwargs = {**yaml_eval, **cli}
        eval_source = "YAML eval_env_kwargs"
        if from_dataset:
            notes.append(
                f"env_from_dataset: the dataset {name} gives no eval_env_spec here, so the evaluation envs use the "
                f"YAML's eval_env_kwargs {dict(yaml_eval)}."
            )
    elif eval_maze == "eval_spec" and data_env is None:
        raise ValueError(
            f"eval_maze: eval_spec, but the dataset {name} gives no eval_env_spec (it is not local or stores "
            "none) and the YAML entry has no eval_env_kwargs. Add eval_env_kwargs (the dataset's "
            "eval_env_spec kwargs) or use eval_maze: data."
        )
    elif data_env is not None and not from_dataset:  # Minari stores no eval_env_spec when it is the collection env
        check_id(data_env, "env_spec")
        eval_kwargs = {**env_kwargs_of_spec(data_env), **cli}
        eval_source = f"dataset {spec.dataset_id} env_spec (the dataset names no separate eval env)"
    else:  # Minari stores no eval_env_spec when the evaluation env is the collection env
        eval_kwargs = dict(env_kwargs)
        eval_source = env_source + (" (the dataset names no separate eval env)" if from_dataset else "")
    if eval_maze is not None:
        notes.append(f"eval_maze: {maze}: evaluation envs from {eval_source}.")

    # ------------------------------------------------------------ reference scores
    low = high = None
    if spec is not None and spec.found:
        low, high = spec.ref_min_score, spec.ref_max_score
        if low is None or high is None:
            low = high = None
            notes.append(
                f"The dataset {name} stores no reference scores (ref_min_score/ref_max_score): evaluation "
                "reports raw returns. D4RL's constants are not substituted: they hold for D4RL's episode "
                "lengths and rewards."
            )
        else:
            notes.append(f"Normalised scores use the dataset {name}'s reference scores {low} / {high}.")
    return ResolvedEnvs(env_kwargs, eval_kwargs, maze, env_source, eval_source, low, high, notes)


class OfflineExperimentManager(ExperimentManager):
    """rl-zoo's ExperimentManager, adapted for offline algorithms (see the module docstring).

    For algorithms that are not DRDT3 subclasses it behaves exactly like its parent.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.offline = is_offline_algo(self.algo)
        self.search_space: dict[str, Any] | None = None
        self.resolved_envs: ResolvedEnvs | None = None  # set by _preprocess_hyperparams
        if self.offline and kwargs.get("config") is None and default_config(self.algo).is_file():
            self.config = str(default_config(self.algo))

    # ------------------------------------------------------------------ hyperparameters
    def read_hyperparameters(self) -> tuple[dict[str, Any], dict[str, Any]]:
        if not self.offline:
            return super().read_hyperparameters()
        # rl-zoo replaces the YAML's env_kwargs with --env-kwargs: keep the YAML's (the fallback of
        # resolve_envs, which puts --env-kwargs on top of whichever env kwargs it uses).
        cli_env_kwargs, self.env_kwargs = self.env_kwargs, {}
        try:
            return self._read_offline_hyperparameters()
        finally:
            self.env_kwargs = cli_env_kwargs

    def _read_offline_hyperparameters(self) -> tuple[dict[str, Any], dict[str, Any]]:
        loads_trial = bool(self.storage and self.study_name and self.trial_id is not None)
        if not loads_trial:
            return super().read_hyperparameters()
        # rl-zoo skips --trial-id 0 (falsy) and replaces policy_kwargs wholesale: load the trial here,
        # apply it over the YAML entry (merging policy_kwargs), then the -params overrides on top.
        trial_id, custom = self.trial_id, self.custom_hyperparams
        self.trial_id, self.custom_hyperparams = None, None
        try:
            hyperparams, _ = super().read_hyperparameters()
        finally:
            self.trial_id, self.custom_hyperparams = trial_id, custom
        print(f"Loading trial {trial_id} of Optuna study {self.study_name!r}...")
        study_hyperparams = self.load_trial(self.storage, self.study_name, trial_id)
        if "policy_kwargs" in study_hyperparams:
            study_hyperparams["policy_kwargs"] = _merge_policy_kwargs(
                hyperparams.get("policy_kwargs"), study_hyperparams["policy_kwargs"]
            )
        hyperparams.update(study_hyperparams)
        hyperparams.update(custom or {})
        saved_hyperparams = OrderedDict((key, hyperparams[key]) for key in sorted(hyperparams))
        print("Hyperparameters with the trial's values:")
        pprint(saved_hyperparams)
        return hyperparams, saved_hyperparams

    def _preprocess_hyperparams(self, hyperparams: dict[str, Any]) -> tuple[dict[str, Any], Any, Any, Any]:
        if not self.offline:
            return super()._preprocess_hyperparams(hyperparams)
        hyperparams = dict(hyperparams)
        # Training / evaluation env kwargs: the dataset's specs (env_from_dataset), eval_maze, the YAML's.
        # self.env_kwargs: the constructor's (rl-zoo's train passes --env-kwargs), restored by read_hyperparameters
        resolved = resolve_envs(hyperparams, self.env_name.gym_id, self.env_kwargs)
        self.resolved_envs = resolved
        for key in (*_ENV_KEYS, "eval_env_kwargs"):
            hyperparams.pop(key, None)
        hyperparams["env_kwargs"] = resolved.env_kwargs
        self.search_space = hyperparams.pop("search_space", None)
        _search_space(self.search_space, with_refiner=True)  # fail early on a bad space
        result = super()._preprocess_hyperparams(hyperparams)
        if self.normalize:
            raise ValueError(
                f"{self.algo}: 'normalize' (VecNormalize) is not supported: the policy normalises "
                "observations with the dataset's statistics. Remove it from the hyperparameters."
            )
        if self.frame_stack:
            raise ValueError(
                f"{self.algo}: 'frame_stack' is not supported: the policy keeps its own context of "
                "context_len steps. Remove it from the hyperparameters."
            )
        if self.n_envs != 1:
            warnings.warn(
                f"{self.algo} trains offline (one gradient step per timestep): n_envs={self.n_envs} is "
                "ignored. Use --n-eval-envs for parallel evaluation.",
                stacklevel=2,
            )
            self.n_envs = 1
        if self._eval_env_kwargs_args is None:
            # rl-zoo builds eval envs from --eval-env-kwargs or the *command line* env kwargs only: use
            # the resolved ones (the dataset's eval env spec, the data's env or the YAML's
            # eval_env_kwargs, with --env-kwargs on top; see resolve_envs).
            self.eval_env_kwargs = dict(resolved.eval_env_kwargs)
        else:
            resolved.eval_env_kwargs = dict(self._eval_env_kwargs_args)
            resolved.eval_source = "--eval-env-kwargs (command line)"
            resolved.notes.append(f"--eval-env-kwargs replaces the evaluation env (eval_maze {resolved.eval_maze} unused).")
        for note in resolved.notes:
            _note(note)
        return result

    def _save_config(self, saved_hyperparams: dict[str, Any]) -> None:
        if self.offline and self.resolved_envs is not None:
            # Record the envs actually used (and which maze evaluation ran on) next to the YAML entry.
            merged = {**saved_hyperparams, **self.resolved_envs.record()}
            saved_hyperparams.clear()
            saved_hyperparams.update((key, merged[key]) for key in sorted(merged))
        super()._save_config(saved_hyperparams)

    # ------------------------------------------------------------------ training
    def learn(self, model: Any) -> None:
        if self.offline and self.log_interval < -1:
            self.log_interval = 0  # rl-zoo passes log_interval=None; our learn wants 0 for "never"
        super().learn(model)

    # ------------------------------------------------------------------ optimisation
    def _trial_sampler(self, sampler: Callable[..., dict[str, Any]]) -> Callable[..., dict[str, Any]]:
        takes_space = "search_space" in inspect.signature(sampler).parameters  # a user's sampler may not

        def sample(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
            extra = {"search_space": self.search_space} if takes_space else {}
            sampled = sampler(trial, n_actions, n_envs, additional_args, **extra)
            if "policy_kwargs" in sampled:  # keep the YAML's other network options (n_heads, ...)
                sampled["policy_kwargs"] = _merge_policy_kwargs(
                    self._hyperparams.get("policy_kwargs"), sampled["policy_kwargs"]
                )
            return sampled

        return sample

    def objective(self, trial: optuna.Trial) -> float:
        try:
            return super().objective(trial)
        except optuna.exceptions.TrialPruned as pruned:
            # rl-zoo prunes a trial on any ValueError from learn (meant for NaN losses of bad hyperparameters);
            # a dataset that cannot be loaded or does not fit the env would fail every trial alike: stop the
            # study with its message instead of pruning them all.
            if isinstance(pruned.__cause__, DatasetError):
                raise pruned.__cause__ from None
            raise

    def hyperparameters_optimization(self) -> None:
        if not self.offline:
            return super().hyperparameters_optimization()
        original = HYPERPARAMS_SAMPLER[self.algo]
        HYPERPARAMS_SAMPLER[self.algo] = self._trial_sampler(original)
        try:
            return super().hyperparameters_optimization()
        finally:
            HYPERPARAMS_SAMPLER[self.algo] = original


# ---------------------------------------------------------------------- entry points
@contextmanager
def _patched(module: Any, name: str, value: Any) -> Iterator[None]:
    original = getattr(module, name)
    setattr(module, name, value)
    try:
        yield
    finally:
        setattr(module, name, original)


@contextmanager
def _argv(argv: Sequence[str] | None) -> Iterator[None]:
    if argv is None:
        yield
        return
    original = sys.argv
    sys.argv = [original[0] if original else "sb3_drdt3", *argv]
    try:
        yield
    finally:
        sys.argv = original


def train(argv: Sequence[str] | None = None) -> None:
    """``rl_zoo3.train.train()`` with our algorithms and :class:`OfflineExperimentManager`.

    :param argv: command-line arguments (default: ``sys.argv[1:]``), exactly rl-zoo's.
    """
    register()
    with _argv(argv), _patched(rl_zoo3.train, "ExperimentManager", OfflineExperimentManager):
        rl_zoo3.train.train()


# Packages whose wrapper classes a run folder's config.yml may name and `enjoy` imports to find them (importing these
# runs no code a file could choose); a wrapper of another module must be imported by the user beforehand
_WRAPPER_PACKAGES = ("gymnasium.wrappers", "stable_baselines3.common", "sb3_contrib.common", "rl_zoo3.wrappers",
                     "sb3_drdt3.wrappers")


def _check_wrappers(hyperparams: dict[str, Any], where: str) -> None:
    """Refuse a config's ``env_wrapper`` / ``vec_env_wrapper`` that names anything but a wrapper class.

    rl-zoo imports each named module and calls the name with the config's keyword arguments, so a config
    from elsewhere could otherwise run any function (``pydoc.pipepager`` runs a shell command). Allowed: a
    ``gym.Wrapper`` subclass (``env_wrapper``) or a ``VecEnvWrapper`` subclass (``vec_env_wrapper``) of a
    package in ``_WRAPPER_PACKAGES`` or of a module already imported.
    """
    import importlib

    from stable_baselines3.common.vec_env import VecEnvWrapper

    for key, base in (("env_wrapper", gym.Wrapper), ("vec_env_wrapper", VecEnvWrapper)):
        spec = hyperparams.get(key)
        if spec is None:
            continue
        for entry in spec if isinstance(spec, list) else [spec]:
            name = next(iter(entry)) if isinstance(entry, dict) and len(entry) == 1 else entry
            module, _, attr = name.rpartition(".") if isinstance(name, str) else ("", "", "")
            obj = None
            if module and (module in sys.modules or any(module == p or module.startswith(p + ".")
                                                       for p in _WRAPPER_PACKAGES)):
                try:
                    obj = getattr(importlib.import_module(module), attr, None)
                except ImportError:
                    obj = None
            if not (isinstance(obj, type) and issubclass(obj, base)):
                raise ValueError(
                    f"{where} sets {key}: {entry!r}, which is not a {base.__name__} class of a module enjoy may "
                    "import for a run folder (rl-zoo would call it with the file's arguments, and a config from "
                    f"elsewhere could name any function). Allowed: {base.__name__} subclasses in "
                    f"{', '.join(_WRAPPER_PACKAGES)}, or in a module imported first: on the command line "
                    "`--gym-packages <the module that defines it>`, in Python an import before sb3_drdt3.zoo.enjoy; "
                    "else remove the key from the file."
                )


def _offline_test_env(
    create_test_env: Callable[..., VecEnv], cli_env_kwargs: dict[str, Any] | None
) -> Callable[..., VecEnv]:
    """rl-zoo's ``create_test_env`` for our algorithms: the evaluation env spec, with reward feedback."""

    def create(env_id: str, **kwargs: Any) -> VecEnv:
        hyperparams = kwargs.get("hyperparams") or {}
        if hyperparams.get("normalize"):
            # Our runs never use VecNormalize (training refuses it); do not unpickle a vecnormalize.pkl
            # or obs_rms.pkl that a run folder from elsewhere may hold.
            raise ValueError(
                f"{kwargs.get('stats_path')!r} asks for VecNormalize statistics (a pickle), which DRDT3 runs "
                "never write: the run folder was not made by `python -m sb3_drdt3.train`. Check where it came from."
            )
        _check_wrappers(hyperparams, f"{str(Path(kwargs.get('stats_path') or '.') / 'config.yml')!r}")
        yaml_eval_env_kwargs = hyperparams.pop("eval_env_kwargs", None)
        hyperparams.pop("search_space", None)
        args_path = Path(kwargs.get("stats_path") or "") / "args.yml"
        if kwargs.get("stats_path") and args_path.is_file():
            train_args = load_zoo_yaml(args_path) or {}  # safe: rl-zoo's OrderedDicts and tuples only
            if train_args.get("eval_env_kwargs") is not None:  # --eval-env-kwargs given to train
                yaml_eval_env_kwargs = train_args["eval_env_kwargs"]
        if yaml_eval_env_kwargs is not None:
            kwargs["env_kwargs"] = _eval_env_kwargs(yaml_eval_env_kwargs, cli_env_kwargs, {})
        env = create_test_env(env_id, **kwargs)
        # The reward feedback must be the outermost wrapper (the policy reads it from observations).
        # outermost, as DRDT3._wrap_env: an inner VecRewardFeedback's tags do not reach predict
        return env if isinstance(env, VecRewardFeedback) else VecRewardFeedback(env)

    return create


def enjoy(argv: Sequence[str] | None = None) -> None:
    """``rl_zoo3.enjoy.enjoy()``; for our algorithms the env it steps gets the reward feedback.

    :param argv: command-line arguments (default: ``sys.argv[1:]``), exactly rl-zoo's.
    """
    register()
    with _argv(argv):
        parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
        parser.add_argument("--algo", default="ppo")
        parser.add_argument("--env")
        parser.add_argument("--env-kwargs", type=str, nargs="+", action=StoreDict)
        known = parser.parse_known_args()[0]
        if not is_offline_algo(known.algo):
            rl_zoo3.enjoy.enjoy()
            return
        create = _offline_test_env(rl_zoo3.enjoy.create_test_env, known.env_kwargs)
        # rl-zoo reads the run's args.yml and config.yml with yaml.UnsafeLoader (any Python object):
        # read them with a safe loader instead (the model itself loads safely in DRDT3.load).
        with (
            _patched(rl_zoo3.enjoy, "create_test_env", create),
            _patched(rl_zoo3.enjoy, "yaml", safe_yaml),
            _patched(rl_zoo3.utils, "yaml", safe_yaml),
        ):
            rl_zoo3.enjoy.enjoy()
