"""Reliability of dataset files and builds: corrupt files get DatasetErrors naming the file and the fix,
and interrupted builds (exceptions, SIGKILL at random moments) leave nothing that Minari lists."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import h5py
import minari
import numpy as np
import pytest

from sb3_drdt3.data import (
    DatasetError,
    collect_dataset,
    concatenate_datasets,
    load_trajectories,
    replay_buffer_to_minari,
)
from sb3_drdt3.data import _minari as minari_helpers

N_DATASET_KILLS = 12
REF = dict(ref_min_score=-1200.0, ref_max_score=-150.0)


def listed() -> list[str]:
    return sorted(minari.list_local_datasets())


def build(dataset_id: str, n_steps: int = 60, **kwargs) -> minari.MinariDataset:
    return collect_dataset("Pendulum-v1", None, dataset_id, n_steps, seed=0, **{**REF, **kwargs})


def assert_complete(dataset_id: str, n_steps: int = 60) -> None:
    buffer = load_trajectories(dataset_id)
    assert len(buffer.rewards) == n_steps
    assert (buffer.ref_min_score, buffer.ref_max_score) == (REF["ref_min_score"], REF["ref_max_score"])


# ---------------------------------------------------------------------------- corrupt files
def test_corrupt_npz_and_hdf5_files_name_the_file(tmp_path, make_d4rl_arrays):
    arrays = make_d4rl_arrays(n_episodes=20)
    np.savez(tmp_path / "good.npz", **arrays)
    with h5py.File(tmp_path / "good.hdf5", "w") as file:
        for key, value in arrays.items():
            file[key] = value
    assert len(load_trajectories(tmp_path / "good.npz").rewards) == len(arrays["rewards"])
    garbage = np.random.default_rng(0).bytes(3000)
    for suffix in (".npz", ".hdf5"):
        raw = (tmp_path / f"good{suffix}").read_bytes()
        for name, content in (("garbage", garbage), ("half", raw[: len(raw) // 2]), ("empty", b"")):
            path = tmp_path / f"{name}{suffix}"
            path.write_bytes(content)
            with pytest.raises(DatasetError, match="truncated, corrupt") as error:
                load_trajectories(path)
            assert str(path) in str(error.value) and "write it again with" in str(error.value)


def test_damaged_minari_datasets_name_the_file_and_the_fix(minari_tmp):
    root = Path(minari_helpers.minari_root())
    for i in range(5):
        build(f"test/damaged/d{i}-v0")
    data = [root / "test" / "damaged" / f"d{i}-v0" / "data" for i in range(5)]
    # 0: main_data.hdf5 missing; 1: metadata.json not JSON; 2: metadata.json without data_format;
    # 3: an episode group missing; 4: main_data.hdf5 truncated.
    (data[0] / "main_data.hdf5").unlink()
    (data[1] / "metadata.json").write_text('{"dataset_id": "test/damaged/d1-v0", ')
    metadata = json.loads((data[2] / "metadata.json").read_text())
    del metadata["data_format"]
    (data[2] / "metadata.json").write_text(json.dumps(metadata))
    with h5py.File(data[3] / "main_data.hdf5", "a") as file:
        n_groups = len([k for k in file if k.startswith("episode_")])
        del file["episode_0"]
    assert n_groups >= 1
    raw = (data[4] / "main_data.hdf5").read_bytes()
    (data[4] / "main_data.hdf5").write_bytes(raw[: len(raw) // 3])
    expected = [
        (0, r"main_data\.hdf5' is missing"),
        (1, r"metadata\.json' is not valid JSON"),
        (2, r"metadata\.json' lacks the key\(s\) \['data_format'\]"),
        (3, r"main_data\.hdf5' cannot be read .*episode_0"),
        (4, r"main_data\.hdf5' cannot be read"),
    ]
    for i, pattern in expected:
        dataset_id = f"test/damaged/d{i}-v0"
        for source in (dataset_id, data[i].parent):  # by id and by folder
            with pytest.raises(DatasetError, match=pattern) as error:
                load_trajectories(source)
            message = str(error.value)
            assert str(data[i]) in message and "Rebuild it" in message and "delete_dataset" in message, message


# ---------------------------------------------------------------------------- interrupted builds
class Interrupted(BaseException):
    """Stands for a kill: not an Exception, so nothing on the way swallows it."""


def interrupt_before_metadata(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make the reference-score (metadata) update of every Minari write raise, as if killed just then."""
    from minari.dataset.minari_storage import MinariStorage

    real = MinariStorage.update_metadata

    def update(self, metadata):
        if "ref_min_score" in metadata:
            raise Interrupted
        return real(self, metadata)

    monkeypatch.setattr(MinariStorage, "update_metadata", update)


def test_interrupted_builds_leave_nothing_listed_and_can_be_rebuilt(minari_tmp, make_d4rl_arrays):
    build("test/src/a-v0")
    build("test/src/b-v0")
    arrays = make_d4rl_arrays(n_episodes=5, obs_dim=3, act_dim=1)
    arrays["actions"] = np.clip(arrays["actions"], -1, 1)
    before = listed()
    builders = {
        "test/new/collect-v0": lambda i, **kw: build(i, **kw),
        "test/new/replay-v0": lambda i, **kw: replay_buffer_to_minari(arrays, i, "Pendulum-v1", **REF, **kw),
        "test/new/concat-v0": lambda i, **kw: concatenate_datasets(["test/src/a-v0", "test/src/b-v0"], i, **REF, **kw),
    }
    with pytest.MonkeyPatch.context() as patch:  # (not the fixture's: its undo would reset the store path)
        interrupt_before_metadata(patch)
        for dataset_id, make in builders.items():
            with pytest.raises(Interrupted):
                make(dataset_id)
            assert listed() == before and not minari_helpers.dataset_exists(dataset_id)
    assert not (minari_tmp / minari_helpers.STAGING_DIR).exists()  # the staging folders were cleaned
    for dataset_id, make in builders.items():
        make(dataset_id)  # the same id, without overwrite=True
        buffer = load_trajectories(dataset_id)
        assert (buffer.ref_min_score, buffer.ref_max_score) == (REF["ref_min_score"], REF["ref_max_score"])
    assert len(load_trajectories("test/new/concat-v0").rewards) == 120


def test_overwrite_replaces_only_a_complete_dataset(minari_tmp):
    build("test/ow/x-v0", n_steps=60)
    with pytest.MonkeyPatch.context() as patch, pytest.raises(Interrupted):
        interrupt_before_metadata(patch)
        build("test/ow/x-v0", n_steps=80, overwrite=True)
    assert_complete("test/ow/x-v0", 60)  # the old dataset survived the failed rebuild
    build("test/ow/x-v0", n_steps=80, overwrite=True)
    assert_complete("test/ow/x-v0", 80)
    with pytest.raises(DatasetError, match="already exists"):
        build("test/ow/x-v0")


def failing_renames(monkeypatch: pytest.MonkeyPatch, fail_calls: set[int]) -> list[tuple[str, str]]:
    """Make the calls number ``fail_calls`` (1-based, counted from now) of ``os.rename`` raise
    OSError; return the list of the ``(src, dst)`` of every call."""
    real = os.rename
    calls: list[tuple[str, str]] = []

    def rename(src, dst, *args, **kwargs):
        calls.append((str(src), str(dst)))
        if len(calls) in fail_calls:
            raise OSError(f"rename #{len(calls)} failed (test)")
        return real(src, dst, *args, **kwargs)

    monkeypatch.setattr(minari_helpers.os, "rename", rename)
    return calls


def test_overwrite_whose_move_in_fails_puts_the_old_dataset_back(minari_tmp):
    build("test/ow/y-v0", n_steps=60)
    with pytest.MonkeyPatch.context() as patch, pytest.raises(OSError, match="rename #2 failed"):
        calls = failing_renames(patch, {2})  # 1: old dataset aside; 2: new one in (fails); 3: old one back
        build("test/ow/y-v0", n_steps=80, overwrite=True)
    assert listed() == ["test/ow/y-v0"]
    assert_complete("test/ow/y-v0", 60)  # the old dataset, in its place
    assert len(calls) == 3 and calls[2] == calls[0][::-1]
    assert not (minari_tmp / minari_helpers.STAGING_DIR).exists()

    # Putting it back fails too: the error names where the old dataset is, and that folder is kept.
    with pytest.MonkeyPatch.context() as patch, pytest.raises(DatasetError, match="putting the old one back") as error:
        failing_renames(patch, {2, 3})
        build("test/ow/y-v0", n_steps=80, overwrite=True)
    aside = Path(str(error.value).split("the old dataset is at ")[1].split("'")[1])
    assert (aside / "data" / "metadata.json").is_file() and str(minari_tmp / "test/ow/y-v0") in str(error.value)
    os.rename(aside, minari_tmp / "test/ow/y-v0")  # the fix the message names
    assert_complete("test/ow/y-v0", 60)
    build("test/ow/y-v0", n_steps=80, overwrite=True)
    assert_complete("test/ow/y-v0", 80)


def _build_forever() -> None:
    """Child process: build datasets with fresh ids until killed."""
    try:
        i = 0
        while True:
            build(f"test/kill/run{os.getpid()}-{i}-v0")
            i += 1
    finally:
        os._exit(0)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_sigkill_at_random_moments_of_dataset_builds_leaves_only_complete_datasets(minari_tmp, capsys):
    build("test/kill/warmup-v0")  # imports and first-call costs paid before forking
    gen = np.random.default_rng(0)
    start = time.perf_counter()
    for _ in range(N_DATASET_KILLS):
        pid = os.fork()
        if pid == 0:
            _build_forever()
        time.sleep(float(gen.uniform(0.05, 0.4)))
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
    ids = listed()
    for dataset_id in ids:
        assert_complete(dataset_id)  # every listed dataset has all its steps and its scores
    staged = os.listdir(minari_tmp / minari_helpers.STAGING_DIR) if (minari_tmp / minari_helpers.STAGING_DIR).exists() else []
    build("test/kill/after-v0")  # the next build removes what killed builds left in staging
    assert not (minari_tmp / minari_helpers.STAGING_DIR).exists()
    with capsys.disabled():
        print(f"\ndataset fault test: {N_DATASET_KILLS} SIGKILLs during collect_dataset in "
              f"{time.perf_counter() - start:.1f} s: {len(ids) - 1} complete datasets listed, none incomplete; "
              f"{len(staged)} unfinished builds left hidden in staging, removed by the next build")
