"""Reliability and security of model files: atomic saves, truncated/corrupt zips, safe loading, zoo YAML.

The fault test forks a process that saves in a loop, SIGKILLs it at random moments and checks that
the file on disk always loads, and holds one of the two models that were being saved.
"""

from __future__ import annotations

import base64
import io
import json
import os
import pathlib
import pickle
import re
import signal
import stat
import time
import zipfile
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch as th
import yaml
from stable_baselines3.common import save_util
from stable_baselines3.common.callbacks import CheckpointCallback
from stable_baselines3.common.utils import LinearSchedule
from toys import ToyEnv, tiny_model, toy_episodes

from sb3_drdt3 import DRDT3, DT
from sb3_drdt3.serialization import ModelFileError, UnsafeModelError, load_zoo_yaml

N_KILLS = 20


@pytest.fixture(scope="module")
def model() -> DRDT3:
    return tiny_model()


def params(model: DRDT3) -> th.Tensor:
    return th.cat([p.detach().flatten() for p in model.policy.parameters()])


def actions(model: DRDT3) -> np.ndarray:
    obs = np.linspace(-1, 1, 6, dtype=np.float32).reshape(2, 3)
    return model.predict(obs, None, np.ones(2, bool), deterministic=True, rewards=np.zeros(2))[0]


def forbid_cloudpickle(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make SB3's own (unrestricted) unpickling of ``data`` entries fail if it is ever reached."""

    def refuse(*args, **kwargs):
        raise AssertionError("SB3's cloudpickle.loads ran on the model's data")

    monkeypatch.setattr(save_util.cloudpickle, "loads", refuse)


def rewrite_data(path: Path, out: Path, key: str, payload: bytes) -> None:
    """Copy the model zip ``path`` to ``out`` with the data entry ``key`` replaced by a raw pickle."""
    with zipfile.ZipFile(path) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(members["data"])
    data[key] = {":type:": "<class 'object'>", ":serialized:": base64.b64encode(payload).decode()}
    members["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(out, "w") as archive:
        for name, content in members.items():
            archive.writestr(name, content)


class _Exec:
    """Pickles as ``exec(code)``: the classic malicious payload (here it only writes a marker file)."""

    def __init__(self, code: str) -> None:
        self.code = code

    def __reduce__(self):
        return (exec, (self.code,))


class _System:
    """Pickles as ``os.system(command)``."""

    def __init__(self, command: str) -> None:
        self.command = command

    def __reduce__(self):
        return (os.system, (self.command,))


# ---------------------------------------------------------------------------- safe loading
@pytest.mark.parametrize(
    "variant",
    ["default", "linear_schedule", "zoo_schedule", "path_dataset", "adam", "dt", "dict_obs"],
)
def test_models_drdt3_saves_load_by_default_without_unrestricted_unpickling(variant, tmp_path, monkeypatch):
    kwargs: dict = {}
    if variant == "linear_schedule":
        kwargs["learning_rate"] = LinearSchedule(1e-3, 1e-4, 1.0)
    elif variant == "zoo_schedule":
        from rl_zoo3.utils import linear_schedule

        kwargs["learning_rate"] = linear_schedule(1e-3)
    elif variant == "adam":
        kwargs["policy_kwargs"] = {"optimizer_class": th.optim.Adam}
    if variant == "dt":
        model = DT("MlpSeqPolicy", ToyEnv(), dataset=toy_episodes(), batch_size=8,
                   context_len=3, seed=0, policy_kwargs={"embed_dim": 16, "n_heads": 1})
        model.learn(2, log_interval=None)
    else:
        model = tiny_model(dict_obs=variant == "dict_obs", **kwargs)
    if variant == "path_dataset":
        model.dataset = tmp_path / "data.npz"
    model.save(tmp_path / "m")
    forbid_cloudpickle(monkeypatch)
    loaded = type(model).load(tmp_path / "m")
    th.testing.assert_close(params(loaded), params(model), rtol=0, atol=0)
    assert loaded.observation_space == model.observation_space and loaded.action_space == model.action_space
    assert loaded._rng.bit_generator.state == model._rng.bit_generator.state
    assert loaded.lr_schedule(0.5) == pytest.approx(model.lr_schedule(0.5))
    assert loaded.policy_class is model.policy_class
    if variant == "path_dataset":
        assert loaded.dataset == tmp_path / "data.npz"
    if variant == "adam":
        assert isinstance(loaded.policy.optimizer, th.optim.Adam)
    if variant != "dict_obs":
        np.testing.assert_array_equal(actions(loaded), actions(model))


def test_a_file_loaded_by_another_of_the_three_classes_warns_naming_the_class_that_saved_it(model, tmp_path):
    """DT, DT3 and DRDT3 share one policy, so DRDT3.load reads a DT file (and DT.load a DRDT3 one); the model
    acts as saved, but its class is the loader's: a warning names the class to load it with. The saving class's
    own load is silent, and a zip that does not record its class (older versions) loads silently."""
    import warnings

    from sb3_drdt3 import DT3

    dt = DT("MlpSeqPolicy", ToyEnv(), dataset=toy_episodes(), batch_size=8, context_len=3, seed=0,
            policy_kwargs={"embed_dim": 16, "n_heads": 1})
    dt.learn(2, log_interval=None)
    dt.save(tmp_path / "dt")
    model.save(tmp_path / "drdt3")
    for cls, path, saved in ((DRDT3, "dt", "DT"), (DT3, "dt", "DT"), (DT, "drdt3", "DRDT3")):
        with pytest.warns(UserWarning, match=rf"holds a {saved} model, loaded here as a {cls.__name__}.*"
                                             rf"{saved}\.load\(path\)"):
            loaded = cls.load(tmp_path / path)
        assert type(loaded) is cls
    np.testing.assert_array_equal(actions(loaded), actions(model))  # (DT.load of the DRDT3 file acts as DRDT3)
    loaded.save(tmp_path / "again")  # saved again, the file still names the class of its network
    with pytest.warns(UserWarning, match=r"holds a DRDT3 model, loaded here as a DT\b"):
        DT.load(tmp_path / "again")

    class MyDRDT3(DRDT3):  # a user's subclass reads its base class's files (and they its files) without a word
        pass

    MyDRDT3.load(tmp_path / "again").save(tmp_path / "mine")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert type(DT.load(tmp_path / "dt")) is DT and type(DRDT3.load(tmp_path / "drdt3")) is DRDT3
        assert type(DRDT3.load(tmp_path / "again")) is DRDT3 and type(DRDT3.load(tmp_path / "mine")) is DRDT3
        with zipfile.ZipFile(tmp_path / "dt.zip") as archive:
            members = {name: archive.read(name) for name in archive.namelist()}
        data = json.loads(members["data"])
        assert data.pop("_saved_by") == "DT"
        members["data"] = json.dumps(data).encode()
        with zipfile.ZipFile(tmp_path / "old.zip", "w") as archive:
            for name, content in members.items():
                archive.writestr(name, content)
        assert type(DRDT3.load(tmp_path / "old.zip")) is DRDT3
        for odd in (["DT"], {"a": 1}, 5, None):  # (a crafted entry that is not a class name is ignored)
            members["data"] = json.dumps({**data, "_saved_by": odd}).encode()
            with zipfile.ZipFile(tmp_path / "odd.zip", "w") as archive:
                for name, content in members.items():
                    archive.writestr(name, content)
            assert type(DT.load(tmp_path / "odd.zip")) is DT


def test_a_crafted_pickle_is_refused_naming_the_type_and_runs_nothing(model, tmp_path):
    model.save(tmp_path / "good.zip")
    marker = tmp_path / "pwned"
    payload = pickle.dumps(_Exec(f"open({str(marker)!r}, 'w').write('x')"), protocol=4)
    rewrite_data(tmp_path / "good.zip", tmp_path / "evil.zip", "_last_obs", payload)
    with pytest.raises(UnsafeModelError, match=r"entry '_last_obs'.*`builtins.exec`.*trusted=True") as info:
        DRDT3.load(tmp_path / "evil.zip")
    assert "evil.zip" in str(info.value) and "custom_objects={'_last_obs'" in str(info.value)
    assert not marker.exists()
    # Other classic payloads: os.system, a function pickled by value, an arbitrary class.
    for payload, named in (
        (pickle.dumps(_System("true")), f"{os.system.__module__}.system"),
        (__import__("cloudpickle").dumps(lambda p: 1e-3 * p), "cloudpickle"),
        (pickle.dumps(OrderedDict(a=io.StringIO("x"))), "_io.StringIO"),
    ):
        rewrite_data(tmp_path / "good.zip", tmp_path / "evil2.zip", "lr_schedule", payload)
        with pytest.raises(UnsafeModelError, match=named.replace(".", r"\.")):
            DRDT3.load(tmp_path / "evil2.zip")
    # A file the user trusts: the opt-in runs SB3's full unpickling (here: the marker is written) ...
    DRDT3.load(tmp_path / "evil.zip", trusted=True)
    assert marker.read_text() == "x"
    # ... and custom_objects replaces an entry without unpickling it.
    marker.unlink()
    loaded = DRDT3.load(tmp_path / "evil.zip", custom_objects={"_last_obs": None})
    assert loaded._last_obs is None and not marker.exists()
    np.testing.assert_array_equal(actions(loaded), actions(model))


class _PathWithState:
    """Pickles as a ``PosixPath`` whose ``_str`` slot BUILD sets to another path than its parts."""

    def __reduce__(self):
        return (pathlib.PosixPath, ("data.npz",), (None, {"_str": "/elsewhere/other.npz"}))


#: A pickle that pushes the class ``ConstantSchedule`` itself (an allowed global) and BUILDs it with
#: a slot state: an unscreened BUILD does ``setattr(ConstantSchedule, "_built_by_pickle", 1)``.
CLASS_BUILD = b"cstable_baselines3.common.utils\nConstantSchedule\n(N}S'_built_by_pickle'\nI1\nstb."


def test_a_crafted_pickle_building_state_outside_the_data_containers_is_refused(model, tmp_path):
    """The pickle BUILD opcode sets state only on the data containers the files hold; on a class
    (process-wide attributes) or a path (slots that disagree with its parts) it is refused."""
    from stable_baselines3.common.utils import ConstantSchedule

    from sb3_drdt3.serialization import safe_loads

    model.save(tmp_path / "good.zip")
    try:
        for key, payload, named in (
            ("dataset", pickle.dumps(_PathWithState(), protocol=4), "PosixPath` object"),
            ("lr_schedule", CLASS_BUILD, "the class `stable_baselines3.common.utils.ConstantSchedule`"),
        ):
            rewrite_data(tmp_path / "good.zip", tmp_path / "odd.zip", key, payload)
            with pytest.raises(UnsafeModelError, match=rf"entry '{key}'.*BUILD.*{re.escape(named)}.*trusted=True"):
                DRDT3.load(tmp_path / "odd.zip")
        assert not hasattr(ConstantSchedule, "_built_by_pickle")
    finally:
        if "_built_by_pickle" in vars(ConstantSchedule):
            del ConstantSchedule._built_by_pickle
    # The containers the files do hold still get their state.
    state = {"bounds": np.arange(3.0), "dtype": np.dtype("float32"), "rng": np.random.default_rng(3),
             "schedule": ConstantSchedule(1e-3), "meta": OrderedDict(a=1)}
    state["meta"]._metadata = {"": {"version": 1}}
    loaded = safe_loads(pickle.dumps(state, protocol=4))
    np.testing.assert_array_equal(loaded["bounds"], state["bounds"])
    assert loaded["rng"].bit_generator.state == state["rng"].bit_generator.state
    assert loaded["schedule"](0.5) == 1e-3 and loaded["meta"]._metadata == {"": {"version": 1}}


class _ForgedDtype:
    """``np.dtype`` built from allowed globals, its BUILD state setting ``flags`` of the pickler's choice."""

    def __init__(self, code: str, flags: int) -> None:
        self.code, self.flags = code, flags

    def __reduce__(self):
        return np.dtype, (self.code, False, True), (3, "|", None, None, None, -1, -1, self.flags)


class _ForgedArray:
    """An array of ``dtype`` whose data are the file's raw bytes (numpy's own ``_reconstruct`` + BUILD)."""

    def __init__(self, raw: bytes, dtype: _ForgedDtype) -> None:
        self.raw, self.dtype = raw, dtype

    def __reduce__(self):
        from numpy._core.multiarray import _reconstruct

        return _reconstruct, (np.ndarray, (0,), b"b"), (1, (len(self.raw) // 8,), self.dtype, False, self.raw)


class _ClassSwap:
    """A schedule (a BUILD-allowed container) whose slot state sets ``__class__``."""

    def __reduce__(self):
        from stable_baselines3.common.utils import ConstantSchedule

        from sb3_drdt3.policies import MlpSeqPolicy

        return ConstantSchedule, (1e-3,), (None, {"__class__": MlpSeqPolicy})


def test_crafted_dtypes_and_dunder_states_are_refused(model, tmp_path):
    """numpy's dtype BUILD can clear an object dtype's flags so that the file's bytes become object
    pointers (here the address of ``None``: with any other it would crash, with a real function's it
    would call it), or set object flags on a plain dtype; a slot state's ``__class__`` re-classes an
    allowed object. All three are refused, in a model zip's entry and through ``safe_loads`` alike."""
    import struct

    from sb3_drdt3.serialization import safe_loads

    pointer = struct.pack("<Q", id(None))
    payloads = {
        "object dtype, flags cleared": (pickle.dumps(_ForgedArray(pointer, _ForgedDtype("O8", 63 & ~2)), protocol=4),
                                        "object dtype"),
        "float dtype, object flags": (pickle.dumps(_ForgedArray(pointer, _ForgedDtype("f8", 63)), protocol=4),
                                      "changes a numpy dtype's flags"),
        "__class__ in a slot state": (pickle.dumps(_ClassSwap(), protocol=4), r"\['__class__'\]"),
    }
    model.save(tmp_path / "good.zip")
    for payload, message in payloads.values():
        with pytest.raises(UnsafeModelError, match=message):
            safe_loads(payload)
        rewrite_data(tmp_path / "good.zip", tmp_path / "odd.zip", "observation_space", payload)
        with pytest.raises(UnsafeModelError, match=rf"entry 'observation_space'.*{message}"):
            DRDT3.load(tmp_path / "odd.zip")
    with pytest.raises(UnsafeModelError, match="object dtype"):  # (an honest object array: not in DRDT3's files)
        safe_loads(pickle.dumps(np.array([1, None], dtype=object), protocol=4))
    # plain, non-native and structured dtypes (whose BUILD sets their fields, and flags) still load
    structured = [np.dtype([("step", "<i8"), ("score", "<f4")]), np.dtype([("a", "<f8"), ("b", "u1")], align=True),
                  np.dtype([("pos", "<f4", (3,)), ("inner", [("x", ">i2"), ("y", "<f8")])])]
    for dtype in ("float32", "float64", "int64", "bool", "uint8", ">f8", *structured):
        array = np.zeros(4, dtype=dtype)
        for protocol in (2, 4, 5):  # (as pickle itself loads them: numpy < protocol 5 gives '>f8' back native)
            payload = pickle.dumps(array, protocol=protocol)
            loaded, reference = safe_loads(payload), pickle.loads(payload)
            assert loaded.dtype == reference.dtype and loaded.dtype.flags == reference.dtype.flags, (dtype, protocol)
            assert loaded.dtype.fields == array.dtype.fields or array.dtype.fields is None
            assert loaded.tobytes() == reference.tobytes()


def test_schedule_functions_need_the_opt_in(tmp_path):
    model = tiny_model(learning_rate=lambda progress: 1e-3 * progress)
    model.save(tmp_path / "m")
    with pytest.raises(UnsafeModelError, match="learning_rate"):
        DRDT3.load(tmp_path / "m")
    assert DRDT3.load(tmp_path / "m", trusted=True).learning_rate(0.5) == pytest.approx(5e-4)
    lr = {"learning_rate": 1e-4, "lr_schedule": lambda _: 1e-4}
    assert DRDT3.load(tmp_path / "m", custom_objects=lr).lr_schedule(1.0) == 1e-4
    # The learning rate alone replaces the saved schedule too (it is rebuilt from the learning rate).
    loaded = DRDT3.load(tmp_path / "m", custom_objects={"learning_rate": 2e-4})
    assert loaded.lr_schedule(1.0) == loaded.lr_schedule(0.1) == 2e-4


# ---------------------------------------------------------------------------- corrupt files
def test_truncated_or_corrupt_model_files_name_the_file(model, tmp_path):
    model.save(tmp_path / "m.zip")
    raw = (tmp_path / "m.zip").read_bytes()
    cases = {
        "empty.zip": b"",
        "half.zip": raw[: len(raw) // 2],
        "minus1.zip": raw[:-1],
        "garbage.zip": np.random.default_rng(0).bytes(4000),
        "head.zip": raw[:200],
    }
    # One flipped byte inside the stored weights: the zip's CRC check catches it.
    with zipfile.ZipFile(tmp_path / "m.zip") as archive:
        info = archive.getinfo("policy.pth")
    flip = info.header_offset + 30 + len(info.filename) + info.file_size // 2
    cases["flipped.zip"] = raw[:flip] + bytes([raw[flip] ^ 0xFF]) + raw[flip + 1:]
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(ModelFileError, match="truncated or corrupt") as error:
            DRDT3.load(tmp_path / name)
        assert name in str(error.value), error.value
    # A valid zip that is not a model (SB3 says "No data found").
    with zipfile.ZipFile(tmp_path / "other.zip", "w") as archive:
        archive.writestr("readme.txt", "hello")
    with pytest.raises(ModelFileError, match=r"other.zip.*lacks \['data', 'policy.pth', 'policy.optimizer.pth'\]"):
        DRDT3.load(tmp_path / "other.zip")
    with pytest.raises(FileNotFoundError, match="nope.zip"):
        DRDT3.load(tmp_path / "nope")
    # A file object works as with SB3.
    with open(tmp_path / "m.zip", "rb") as file:
        np.testing.assert_array_equal(actions(DRDT3.load(file)), actions(model))


def _members(path: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as archive:
        return {name: archive.read(name) for name in archive.namelist()}


def _write_members(path: Path, members: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(path, "w") as archive:
        for name, content in members.items():
            archive.writestr(name, content)
    return path


def test_files_of_other_kinds_get_an_error_naming_the_file_and_the_fix(model, tmp_path):
    """Another SB3 algorithm's zip, a zip missing a member or an entry, an encrypted or oddly compressed
    member, a pathologically nested 'data' and code in a weights member: each a ModelFileError (or, for
    code, an UnsafeModelError) naming the file, never a bare KeyError / RuntimeError / RecursionError."""
    from stable_baselines3 import SAC, TD3

    for algo in (SAC, TD3):
        name = algo.__name__
        algo("MlpPolicy", "Pendulum-v1", buffer_size=10, policy_kwargs=dict(net_arch=[4]), device="cpu").save(tmp_path / name)
        for trusted in (False, True):
            with pytest.raises(ModelFileError, match=rf"{name}.zip.*another algorithm.*{name}Policy.*{name}.load\(path\)"):
                DRDT3.load(tmp_path / f"{name}.zip", trusted=trusted)
    model.save(tmp_path / "m.zip")
    good = _members(tmp_path / "m.zip")
    no_optimizer = _write_members(tmp_path / "no_opt.zip", {k: v for k, v in good.items() if k != "policy.optimizer.pth"})
    with pytest.raises(ModelFileError, match=r"no_opt.zip.*lacks \['policy.optimizer.pth'\]"):
        DRDT3.load(no_optimizer)
    for entry in ("policy_kwargs", "context_len"):
        data = json.loads(good["data"])
        del data[entry]
        path = _write_members(tmp_path / f"no_{entry}.zip", {**good, "data": json.dumps(data).encode()})
        with pytest.raises(ModelFileError, match=rf"no_{entry}.zip.*lacks the entries \['{entry}'\]"):
            DRDT3.load(path)
    deep = _write_members(tmp_path / "deep.zip", {**good, "data": b"[" * 100_000 + b"]" * 100_000})
    with pytest.raises(ModelFileError, match=r"deep.zip.*RecursionError"):
        DRDT3.load(deep)
    raw = (tmp_path / "m.zip").read_bytes()
    with zipfile.ZipFile(tmp_path / "m.zip") as archive:
        local = archive.getinfo("data").header_offset
    central = [i for i in range(len(raw) - 46) if raw[i : i + 4] == b"PK\x01\x02"  # data's central directory entry
               and raw[i + 46 : i + 46 + int.from_bytes(raw[i + 28 : i + 30], "little")] == b"data"]
    # (the general-purpose flags and the compression method: at +6 / +8 in the local header, 2 bytes later centrally)
    for name, field, change in (("encrypted.zip", 6, lambda flags: flags | 1), ("method99.zip", 8, lambda _: 99)):
        content = bytearray(raw)
        for at in (local + field, *(i + field + 2 for i in central)):
            content[at : at + 2] = change(int.from_bytes(content[at : at + 2], "little")).to_bytes(2, "little")
        (tmp_path / name).write_bytes(bytes(content))
        with pytest.raises(ModelFileError, match=rf"{name}.*truncated or corrupt"):
            DRDT3.load(tmp_path / name)
    for content in (np.random.default_rng(0).bytes(300), good["policy.pth"][:40]):  # garbage, a cut-off member
        path = _write_members(tmp_path / "damaged.zip", {**good, "policy.pth": content})
        with pytest.raises(ModelFileError, match=r"damaged.zip.*truncated or corrupt.*weights member"):
            DRDT3.load(path)
    marker = tmp_path / "ran"
    buffer = io.BytesIO()
    th.save({"x": _Exec(f"open({str(marker)!r}, 'w').write('pth')")}, buffer)
    for member in ("policy.pth", "policy.optimizer.pth", "pytorch_variables.pth"):
        path = _write_members(tmp_path / "code.zip", {**good, member: buffer.getvalue()})
        with pytest.raises(UnsafeModelError, match=r"code.zip.*weights members.*beyond tensors"):
            DRDT3.load(path)
    assert not marker.exists()


# ---------------------------------------------------------------------------- atomic saving
def test_a_save_through_a_link_or_onto_a_private_file_behaves_as_sb3s(model, tmp_path):
    """SB3's save writes through a symlink and into the existing file (its mode kept): the atomic save
    replaces the link's target, not the link, and gives the new file the old one's permissions."""
    model.save(tmp_path / "run_7.zip")
    other = DRDT3.load(tmp_path / "run_7.zip")
    with th.no_grad():
        for parameter in other.policy.parameters():
            parameter.add_(0.5)
    assert not np.array_equal(actions(other), actions(model))
    (tmp_path / "best.zip").symlink_to(tmp_path / "run_7.zip")
    os.chmod(tmp_path / "run_7.zip", 0o600)
    other.save(tmp_path / "best.zip")
    assert (tmp_path / "best.zip").is_symlink()
    assert stat.S_IMODE((tmp_path / "run_7.zip").stat().st_mode) == 0o600
    np.testing.assert_array_equal(actions(DRDT3.load(tmp_path / "run_7.zip")), actions(other))
    # a link to a folder: SB3's rule for a folder (save beside it as <name>_2), at the link's place
    (tmp_path / "runs").mkdir()
    (tmp_path / "latest.zip").symlink_to(tmp_path / "runs")
    with pytest.warns(UserWarning, match="is a folder"):
        other.save(tmp_path / "latest.zip")
    assert (tmp_path / "latest.zip_2").is_file() and not any((tmp_path / "runs").iterdir())


def test_a_save_that_fails_midway_keeps_the_previous_file(model, tmp_path, monkeypatch):
    model.save(tmp_path / "m")
    before = (tmp_path / "m.zip").read_bytes()
    real_save = th.save

    def crash(obj, file, *args, **kwargs):
        file.write(b"partial")
        raise KeyboardInterrupt  # as if interrupted while writing the weights

    monkeypatch.setattr(th, "save", crash)
    with pytest.raises(KeyboardInterrupt):
        model.save(tmp_path / "m")
    monkeypatch.setattr(th, "save", real_save)
    assert (tmp_path / "m.zip").read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["m.zip"]  # no temporary file left behind
    np.testing.assert_array_equal(actions(DRDT3.load(tmp_path / "m")), actions(model))


def test_sb3_tools_still_read_the_files_and_checkpoints_go_through_save(model, tmp_path):
    model.save(tmp_path / "m")  # no suffix: .zip added, as SB3 does
    data, params_, _ = save_util.load_from_zip_file(tmp_path / "m.zip")
    assert set(params_) == {"policy", "policy.optimizer"} and data["context_len"] == model.context_len
    (tmp_path / "folder.zip").mkdir()
    with pytest.warns(UserWarning, match="is a folder"):
        model.save(tmp_path / "folder.zip")  # SB3's rule: saved to folder.zip_2
    assert (tmp_path / "folder.zip_2").is_file()
    ckpt = CheckpointCallback(save_freq=1, save_path=str(tmp_path / "ckpt"), name_prefix="c")
    model.learn(2, callback=ckpt, reset_num_timesteps=False, log_interval=None)
    assert all(name.startswith("c_") and name.endswith("_steps.zip") for name in os.listdir(tmp_path / "ckpt"))


def _save_forever(models: list[DRDT3], path: Path) -> None:
    """Child process: save the two models alternately until killed."""
    try:
        i = 0
        while True:
            models[i % 2].save(path)
            i += 1
    finally:
        os._exit(0)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_sigkill_at_random_moments_of_a_save_loop_never_breaks_the_file(tmp_path, capsys):
    a, b = tiny_model(), tiny_model(learning_rate=1e-2)
    b.learn(3, reset_num_timesteps=False, log_interval=None)
    expected = [params(a), params(b)]
    assert not th.equal(*expected)
    path = tmp_path / "m.zip"
    a.save(path)
    gen = np.random.default_rng(0)
    seen = [0, 0]
    start = time.perf_counter()
    for _ in range(N_KILLS):
        pid = os.fork()
        if pid == 0:
            _save_forever([a, b], path)
        time.sleep(float(gen.uniform(0.02, 0.2)))
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        loaded = params(DRDT3.load(path))  # always a complete file ...
        match = [th.equal(loaded, p) for p in expected]
        assert any(match)  # ... holding one of the two models
        seen[match.index(True)] += 1
    leftovers = [name for name in os.listdir(tmp_path) if name != "m.zip"]
    assert len(leftovers) <= 1 and all(name.startswith(".m.zip.") for name in leftovers)
    with capsys.disabled():
        print(f"\nsave fault test: {N_KILLS} SIGKILLs during saves in {time.perf_counter() - start:.1f} s, "
              f"every file loaded (model A {seen[0]}x, model B {seen[1]}x)")


# ---------------------------------------------------------------------------- rl-zoo YAML
def test_zoo_run_files_are_read_without_unsafe_yaml(tmp_path):
    args = OrderedDict([("algo", "drdt3"), ("env_kwargs", {"size": (2, 3)}), ("eval_env_kwargs", None)])
    (tmp_path / "args.yml").write_text(yaml.dump(args))  # exactly how rl-zoo writes it
    loaded = load_zoo_yaml(tmp_path / "args.yml")
    assert loaded == args and isinstance(loaded, OrderedDict) and loaded["env_kwargs"]["size"] == (2, 3)
    # rl-zoo's -params evaluates its values: a class there (a documented option) is dumped as python/name
    import torch as th

    with_class = OrderedDict(policy_kwargs=dict(embed_dim=16, optimizer_class=th.optim.Adam))
    (tmp_path / "config.yml").write_text(yaml.dump(with_class))
    assert "!!python/name:torch.optim.adam.Adam" in (tmp_path / "config.yml").read_text()
    assert load_zoo_yaml(tmp_path / "config.yml")["policy_kwargs"]["optimizer_class"] is th.optim.Adam
    marker = tmp_path / "pwned"
    for other in ("os.system", "builtins.eval", "subprocess.Popen", "collections.OrderedDict"):
        (tmp_path / "config.yml").write_text(f"f: !!python/name:{other} ''\n")
        with pytest.raises(ValueError, match=f"python/name:{other} is not a class a model may hold"):
            load_zoo_yaml(tmp_path / "config.yml")
    evil = f"!!python/object/apply:os.system ['touch {marker}']\n"
    (tmp_path / "config.yml").write_text(evil)
    with pytest.raises(ValueError, match="config.yml.*Python object"):
        load_zoo_yaml(tmp_path / "config.yml")
    assert not marker.exists()
    # rl-zoo's enjoy reads through our stand-in for its `yaml` module.
    import rl_zoo3.enjoy
    import rl_zoo3.utils

    from sb3_drdt3 import zoo
    from sb3_drdt3.serialization import safe_yaml

    with zoo._patched(rl_zoo3.utils, "yaml", safe_yaml):
        with pytest.raises(ValueError, match="Python object"):
            rl_zoo3.utils.get_saved_hyperparams(str(tmp_path))
        # rl-zoo eval()s a string "normalize" from config.yml: refused before it gets there.
        (tmp_path / "config.yml").write_text(yaml.dump(OrderedDict(normalize=f"open({str(marker)!r}, 'w')")))
        with pytest.raises(ValueError, match="eval"):
            rl_zoo3.utils.get_saved_hyperparams(str(tmp_path))
    assert not marker.exists()
    # A run folder asking for VecNormalize statistics (pickles) is refused before they are unpickled.
    create = zoo._offline_test_env(lambda *args, **kwargs: pytest.fail("create_test_env reached"), None)
    with pytest.raises(ValueError, match="VecNormalize"):
        create("Pendulum-v1", stats_path=str(tmp_path), hyperparams={"normalize": True})


# ---------------------------------------------------------------------------- kill -9 during learn
@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_kill_during_learn_with_checkpoints_then_resume_equals_an_uninterrupted_run(tmp_path):
    n_steps = 40
    model = tiny_model()  # the parent's copy stays untouched by the child's training
    ckpt_dir = tmp_path / "ckpt"
    pid = os.fork()
    if pid == 0:
        try:
            model.learn(n_steps, callback=CheckpointCallback(save_freq=4, save_path=str(ckpt_dir), name_prefix="c"),
                        log_interval=None)
            time.sleep(60)  # finished early: wait for the kill
        finally:
            os._exit(0)
    deadline = time.perf_counter() + 60
    while not (ckpt_dir.is_dir() and len(os.listdir(ckpt_dir)) >= 3) and time.perf_counter() < deadline:
        time.sleep(0.01)
    time.sleep(float(np.random.default_rng(1).uniform(0.0, 0.1)))
    os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)
    steps = sorted(int(name.split("_")[1]) for name in os.listdir(ckpt_dir) if name.endswith("_steps.zip"))
    latest = steps[-1]
    resumed = DRDT3.load(ckpt_dir / f"c_{latest}_steps.zip", env=ToyEnv(), dataset=toy_episodes())
    assert resumed.num_timesteps == latest
    resumed.learn(n_steps - latest, reset_num_timesteps=False, log_interval=None)
    assert resumed.num_timesteps == n_steps
    model.learn(n_steps, log_interval=None)  # the uninterrupted run
    th.testing.assert_close(params(resumed), params(model), rtol=0, atol=0)


def test_seeded_training_is_identical_across_processes(tmp_path):
    import subprocess
    import sys

    script = (
        "import sys, torch as th; sys.path.insert(0, sys.argv[1]); th.set_num_threads(1)\n"
        "from toys import tiny_model\n"
        "m = tiny_model(); m.learn(10, log_interval=None)\n"
        "th.save(th.cat([p.detach().flatten() for p in m.policy.parameters()]), sys.argv[2])\n"
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONHASHSEED": "random"}
    subprocess.run([sys.executable, "-c", script, str(Path(__file__).parent), str(tmp_path / "p.pt")],
                   check=True, env=env, timeout=300)
    model = tiny_model()
    model.learn(10, log_interval=None)
    th.testing.assert_close(th.load(tmp_path / "p.pt"), params(model), rtol=0, atol=0)
