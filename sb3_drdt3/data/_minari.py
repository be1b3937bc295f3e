"""Helpers shared by the loaders and writers that talk to the local Minari store."""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import shutil
import threading
import uuid
import warnings
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import minari
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec
from minari.data_collector import EpisodeBuffer
from minari.dataset.minari_dataset import parse_dataset_id
from minari.namespace import create_namespace, list_local_namespaces
from minari.storage.datasets_root_dir import get_dataset_path

from sb3_drdt3.data.errors import DatasetError
from sb3_drdt3.serialization import _pid_alive

#: Messages of Minari's "optional metadata missing" warnings, silenced while we write datasets.
_MINARI_NOISE = r"`(code_permalink|author|author_email|algorithm_name|description|eval_env)` is set to None"


def minari_root() -> str:
    """Directory of the local Minari store (``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``)."""
    path = os.environ.get("MINARI_DATASETS_PATH")
    if path is not None:
        return path
    return os.path.join(os.path.expanduser("~"), ".minari", "datasets")


def dataset_exists(dataset_id: str) -> bool:
    """Whether ``dataset_id`` exists in the local Minari store."""
    return os.path.exists(os.path.join(minari_root(), dataset_id, "data"))


def local_dataset_ids() -> list[str]:
    """Ids of the datasets in the local Minari store (empty list on any problem)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return list(minari.list_local_datasets().keys())
    except Exception:  # noqa: BLE001 - only used to enrich an error message
        return []


def not_found_error(dataset_id: str) -> DatasetError:
    """The error for a Minari id missing from the local store."""
    ids = local_dataset_ids()
    listing = ", ".join(ids[:20]) + (" ..." if len(ids) > 20 else "") if ids else "none"
    return DatasetError(
        f"Minari dataset {dataset_id!r} is not in the local Minari store at {minari_root()!r} "
        f"(set MINARI_DATASETS_PATH to use another directory; local datasets: {listing}). "
        f"Downloading it (`minari download {dataset_id}` or minari.load_dataset({dataset_id!r}, download=True)) "
        "needs network access. Without network, build a local dataset instead with "
        "sb3_drdt3.data.collect_dataset(env, policy, dataset_id, n_steps) (or replay_buffer_to_minari), "
        "or pass a D4RL-style .hdf5/.npz file or dict of arrays."
    )


def load_minari(dataset_id: str) -> minari.MinariDataset:
    """``minari.load_dataset`` with a :class:`DatasetError` naming the fix when the id is not local
    or its files are damaged (see :func:`open_minari`)."""
    if not dataset_exists(dataset_id):
        raise not_found_error(dataset_id)
    return open_minari(os.path.join(minari_root(), dataset_id, "data"), dataset_id)


def _damaged(what: str, dataset_id: str | None, problem: str) -> DatasetError:
    label = f"Minari dataset {dataset_id!r}" if dataset_id else "The Minari dataset"
    if dataset_id:
        fix = (
            f"Rebuild it (e.g. collect_dataset(..., {dataset_id!r}, ..., overwrite=True)), or delete it with "
            f"minari.delete_dataset({dataset_id!r}) (or download it again where there is network access)."
        )
    else:
        fix = "Rebuild it, or delete its folder."
    return DatasetError(f"{label}: {what} {problem}. The dataset is damaged or incomplete. {fix}")


def open_minari(data_path: str | os.PathLike, dataset_id: str | None = None) -> minari.MinariDataset:
    """``minari.MinariDataset(data_path)`` with a :class:`DatasetError` naming the damaged file.

    Checks what Minari would otherwise fail on with a raw error: a missing or invalid
    ``metadata.json`` (not JSON, or without ``dataset_id`` / ``data_format``) and, for HDF5
    datasets, a missing ``main_data.hdf5``.

    :param data_path: the dataset's ``data/`` folder.
    :param dataset_id: the id, for messages (default: read from the metadata when possible).
    """
    data_path = pathlib.Path(data_path)
    if dataset_id is None:  # a folder of the local store: its place is its id
        with contextlib.suppress(ValueError):
            dataset_id = data_path.resolve().parent.relative_to(pathlib.Path(minari_root()).resolve()).as_posix()
    metadata_path = data_path / "metadata.json"
    if not metadata_path.is_file():
        raise _damaged(f"{str(metadata_path)!r}", dataset_id, "is missing")
    try:
        metadata = json.loads(metadata_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise _damaged(f"{str(metadata_path)!r}", dataset_id, f"is not valid JSON ({error})") from error
    if not isinstance(metadata, dict):
        raise _damaged(f"{str(metadata_path)!r}", dataset_id, "does not hold a JSON object")
    missing = [key for key in ("dataset_id", "data_format", "total_episodes", "total_steps") if key not in metadata]
    if missing:
        raise _damaged(f"{str(metadata_path)!r}", dataset_id, f"lacks the key(s) {missing}")
    if metadata["data_format"] == "hdf5" and not (data_path / "main_data.hdf5").is_file():
        raise _damaged(f"{str(data_path / 'main_data.hdf5')!r}", dataset_id, "is missing")
    try:
        return minari.MinariDataset(data_path)
    except DatasetError:
        raise
    except Exception as error:  # noqa: BLE001 - Minari's own checks raise assorted types
        raise _damaged(f"{str(data_path)!r}", dataset_id, f"cannot be opened ({type(error).__name__}: {error})") from error


def damaged_dataset_error(dataset: minari.MinariDataset, file: str, error: BaseException) -> DatasetError:
    """The error for a Minari dataset whose data file fails while being read."""
    return _damaged(f"{file!r}", dataset.id, f"cannot be read ({type(error).__name__}: {error})")


def check_new_dataset_id(dataset_id: str, overwrite: bool) -> None:
    """Validate a dataset id to be created (an existing one is only replaced, when ``overwrite``, by
    :func:`build_staged` once the new one is complete)."""
    if not isinstance(dataset_id, str):
        raise DatasetError(f"dataset_id must be a str like 'my-namespace/env/name-v0', got {dataset_id!r}.")
    try:
        namespace, name, version = parse_dataset_id(dataset_id)
    except (ValueError, TypeError):
        version = None
    if version is None:
        raise DatasetError(
            f"Malformed Minari dataset id {dataset_id!r}: ids look like '(namespace/)name-v<version>', "
            "e.g. 'd4rl-local/hopper/medium-v0'."
        )
    if dataset_exists(dataset_id):
        if not overwrite:
            raise DatasetError(
                f"A Minari dataset {dataset_id!r} already exists in {minari_root()!r}. Pick another id, delete it "
                f"with minari.delete_dataset({dataset_id!r}), or pass overwrite=True."
            )
    elif os.path.exists(get_dataset_path(dataset_id)):
        raise DatasetError(
            f"{get_dataset_path(dataset_id)} exists but is not a Minari dataset (it has no data/ folder), so "
            f"{dataset_id!r} cannot be created there. Pick another id or remove that directory."
        )


def parse_env_spec(value: Any) -> EnvSpec | None:
    """EnvSpec from a Minari metadata JSON string (with Minari's gymnasium-1.0 compatibility edits)."""
    if value is None:
        return None
    if isinstance(value, EnvSpec):
        return value
    text = (
        str(value)
        .replace('"order_enforce": true,', "")
        .replace('"apply_api_compatibility": false,', "")
        .replace('"autoreset": false, ', "")
    )
    return EnvSpec.from_json(text)


def env_specs(dataset: minari.MinariDataset) -> tuple[EnvSpec | None, EnvSpec | None]:
    """``(env_spec, eval_env_spec)`` of a Minari dataset (eval spec None when not stored)."""
    metadata = dataset.storage.metadata
    return dataset.env_spec, parse_env_spec(metadata.get("eval_env_spec"))


def check_ref_scores(ref_min_score: float | None, ref_max_score: float | None) -> None:
    """Both reference scores or neither (Minari would otherwise estimate or drop one silently), finite and
    different (normalised scores divide by their difference)."""
    if (ref_min_score is None) != (ref_max_score is None):
        raise DatasetError(
            f"Got ref_min_score={ref_min_score} and ref_max_score={ref_max_score}: pass both or neither. "
            "(Minari would estimate a missing ref_min_score by running 100 random-policy episodes; do that "
            "explicitly with minari.utils.get_average_reference_score if you want it.)"
        )
    if ref_min_score is None:
        return
    low, high = float(ref_min_score), float(ref_max_score)
    if not (np.isfinite(low) and np.isfinite(high)) or low == high:
        raise DatasetError(
            f"Got ref_min_score={ref_min_score} and ref_max_score={ref_max_score}: they must be finite and differ "
            "(a normalised score is 100 * (return - ref_min_score) / (ref_max_score - ref_min_score)). Pass the "
            "returns of a random and an expert policy, or neither."
        )


#: Hidden folder of the local Minari store where datasets are built (Minari lists no hidden folder).
STAGING_DIR = ".sb3_drdt3-staging"
_BUILD_LOCK = threading.Lock()


def _remove_stale_staging(staging: pathlib.Path) -> None:
    """Delete the build folders of processes that no longer run (killed builds)."""
    if not staging.is_dir():
        return
    for entry in staging.iterdir():
        pid = entry.name.split("-", 1)[0]
        if pid.isdigit() and int(pid) != os.getpid() and not _pid_alive(int(pid)):
            shutil.rmtree(entry, ignore_errors=True)


def build_staged(dataset_id: str, build: Callable[[], Any], overwrite: bool = False) -> minari.MinariDataset:
    """Run ``build()``, which writes the Minari dataset ``dataset_id``, out of sight; then move it in.

    While ``build`` runs, Minari's store (``MINARI_DATASETS_PATH``) points at a private folder inside
    the hidden ``<store>/.sb3_drdt3-staging/``, so everything Minari writes for ``dataset_id``
    (episodes, metadata, reference scores) lands there. Once ``build`` returns, the complete
    dataset folder is renamed into the store (atomic on one file system): an interrupted or failing
    build leaves nothing listed, and the same id can be built again without ``overwrite``. With
    ``overwrite`` an existing dataset is replaced only then: it is moved aside, the new one is moved
    in, and the old one is deleted only after that; if moving the new one in fails, the old one is
    moved back (and the error raised). Folders of killed builds are deleted by the next build.
    Changing the environment variable is process-wide: do not use Minari from other threads during
    a build (builds themselves are serialised).

    :param dataset_id: the id ``build`` writes.
    :param build: writes the dataset through Minari's API, using ``dataset_id``.
    :param overwrite: replace an existing dataset with this id.
    :return: the new dataset, opened at its final place.
    """
    check_new_dataset_id(dataset_id, overwrite)
    root = pathlib.Path(minari_root())
    staging = root / STAGING_DIR
    with _BUILD_LOCK:
        _remove_stale_staging(staging)
        stage = staging / f"{os.getpid()}-{uuid.uuid4().hex[:12]}"
        stage.mkdir(parents=True)
        keep_stage = False  # True only when the stage holds an old dataset that could not be put back
        try:
            previous = os.environ.get("MINARI_DATASETS_PATH")
            os.environ["MINARI_DATASETS_PATH"] = str(stage)
            try:
                build()
            finally:
                if previous is None:
                    os.environ.pop("MINARI_DATASETS_PATH", None)
                else:
                    os.environ["MINARI_DATASETS_PATH"] = previous
            built = stage / dataset_id
            if not (built / "data" / "metadata.json").is_file():
                raise DatasetError(f"Building {dataset_id!r} wrote no Minari dataset (nothing in {str(built)!r}).")
            namespace = parse_dataset_id(dataset_id)[0]
            if namespace is not None and namespace not in list_local_namespaces():
                create_namespace(namespace)
            final = root / dataset_id
            final.parent.mkdir(parents=True, exist_ok=True)
            if final.exists():
                if not overwrite:
                    raise DatasetError(
                        f"A Minari dataset {dataset_id!r} appeared in {str(root)!r} while this one was built. "
                        "Pick another id, or pass overwrite=True."
                    )
                # The old dataset goes aside into the stage and is deleted with it only once the new one
                # is in place; if moving the new one in fails, the old one is put back.
                aside = stage / "replaced"
                os.rename(final, aside)
                try:
                    os.rename(built, final)
                except BaseException as error:
                    try:
                        os.rename(aside, final)
                    except OSError as restore_error:
                        keep_stage = True
                        raise DatasetError(
                            f"Replacing the Minari dataset {dataset_id!r} failed ({type(error).__name__}: "
                            f"{error}) and putting the old one back failed too ({restore_error}): the old "
                            f"dataset is at {str(aside)!r}. Move that folder back to {str(final)!r} by hand "
                            "before the next dataset build (which deletes the folders of ended builds)."
                        ) from error
                    raise
            else:
                os.rename(built, final)
        finally:
            if not keep_stage:
                shutil.rmtree(stage, ignore_errors=True)
            with contextlib.suppress(OSError):
                staging.rmdir()  # only when empty
    return open_minari(final / "data", dataset_id)


def write_dataset(
    dataset_id: str,
    episodes: list[EpisodeBuffer],
    *,
    env: str | gym.Env | EnvSpec | None,
    observation_space: spaces.Space,
    action_space: spaces.Space,
    eval_env: str | gym.Env | EnvSpec | None = None,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    description: str | None = None,
    extra_metadata: dict[str, Any] | None = None,
    overwrite: bool = False,
    **minari_kwargs: Any,
) -> minari.MinariDataset:
    """Write whole-array episode buffers to a new local Minari dataset, all or nothing.

    Reference scores are written to the metadata directly (never estimated by Minari), before the
    dataset is moved into the store (:func:`build_staged`): an interrupted write leaves nothing
    listed, never a dataset without its episodes or scores. Minari's warnings about optional
    metadata left as None are silenced.

    :param overwrite: replace an existing dataset with this id (once the new one is complete).
    """
    if not episodes:
        raise DatasetError(f"No episodes to write to {dataset_id!r}: there must be at least one step.")

    def build() -> None:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=_MINARI_NOISE)
            warnings.filterwarnings("ignore", message="env_spec is None")
            dataset = minari.create_dataset_from_buffers(
                dataset_id,
                episodes,
                env=env,
                eval_env=eval_env,
                observation_space=observation_space,
                action_space=action_space,
                description=description,
                **minari_kwargs,
            )
        metadata: dict[str, Any] = dict(extra_metadata or {})
        if ref_min_score is not None and ref_max_score is not None:
            metadata["ref_min_score"] = float(ref_min_score)
            metadata["ref_max_score"] = float(ref_max_score)
        if metadata:
            dataset.storage.update_metadata(metadata)

    return build_staged(dataset_id, build, overwrite=overwrite)


def split_flat_episodes(
    terminals: np.ndarray, timeouts: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Episode boundaries of flat D4RL-style arrays.

    An episode ends at every step where ``terminals`` or ``timeouts`` is True; trailing steps after the
    last end form a final, truncated episode.

    :param terminals: ``(N,)`` bool
    :param timeouts: ``(N,)`` bool
    :return: ``starts (E,)``, ``lengths (E,)`` int64, ``terminated (E,)``, ``timed_out (E,)`` bool
        (the trailing unfinished episode has both False)
    """
    n = len(terminals)
    ends = np.flatnonzero(terminals | timeouts)
    stops = ends + 1
    if len(stops) == 0 or stops[-1] != n:
        stops = np.append(stops, n)
    starts = np.concatenate([[0], stops[:-1]]).astype(np.int64)
    lengths = (stops - starts).astype(np.int64)
    last = stops - 1
    terminated = terminals[last].astype(bool)
    timed_out = timeouts[last].astype(bool)
    return starts, lengths, terminated, timed_out
