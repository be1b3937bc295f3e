"""Atomic saving and safe loading of model zips, in SB3's zip format (unchanged).

Saving (:func:`atomic_target`): SB3 writes the zip to a temporary file next to the destination
(same folder, so the same file system), which is flushed to disk and then moved over the
destination with :func:`os.replace`. A process killed at any moment leaves either the old complete
file or the new complete file, never a truncated one; at worst a hidden ``.<name>.<pid>-<hex>.tmp``
file stays behind, removed by the next save to the same path once its process is gone.

Loading (:func:`prepare_load`): the zip is read once, checked (complete archive, CRC of every
member, the members SB3 needs) and every pickled entry of its ``data`` member is unpickled with
:class:`SafeUnpickler`, an allow-list unpickler in the spirit of ``torch.load(weights_only=True)``:
it rebuilds only the types DRDT3 itself saves (gymnasium spaces, SB3's and rl-zoo's schedule
classes, numpy arrays, scalars, dtypes and random generators, this package's policy and tagged
observation classes, deques, paths and builtin containers) and refuses every other global with an
:class:`UnsafeModelError` naming it. The pickle ``BUILD`` opcode (which sets an object's state through
its ``__setstate__``, or its ``__dict__`` and slots) is allowed only on instances of the data
containers these files hold: numpy arrays (and the tagged observations), dtypes and random
generators, gymnasium spaces, the schedule classes, ``OrderedDict`` (a ``state_dict``'s
``_metadata``) and the tagged observation dict. Anything else (a class, whose attributes ``BUILD``
would set process-wide; a path, whose slots it would make disagree; a policy, optimizer or tensor)
is refused with an :class:`UnsafeModelError`. The decoded entries are handed to SB3's own ``load`` as
``custom_objects``, so SB3 never runs its cloudpickle on them; SB3 already loads the ``.pth``
members with ``weights_only=True``. ``trusted=True`` skips the allow-list (SB3's full unpickling)
for a file whose origin the user trusts.

Policy files (``model.policy.save(path)``, SB3's ``torch.save`` of the constructor arguments and the
``state_dict``) are read by :func:`load_policy_file` with the same allow-list plus torch's tensor
rebuilds, instead of SB3's ``torch.load(weights_only=False)``.
"""

from __future__ import annotations

import base64
import binascii
import contextlib
import importlib
import io
import json
import os
import pathlib
import pickle
import stat
import sys
import uuid
import warnings
import zipfile
import zlib
from collections.abc import Iterator
from typing import Any

__all__ = [
    "ModelFileError",
    "SafeUnpickler",
    "UnsafeModelError",
    "atomic_target",
    "load_policy_file",
    "load_zoo_yaml",
    "model_zip_path",
    "prepare_load",
    "read_model_zip",
    "safe_loads",
    "safe_yaml",
    "zoo_config_loader",
]

#: Zip members every DRDT3 model file has (SB3's layout).
REQUIRED_MEMBERS: tuple[str, ...] = ("data", "policy.pth", "policy.optimizer.pth")
#: ``data`` entries every DRDT3 model file has (SB3 saves them for every algorithm; ``load`` needs them).
REQUIRED_ENTRIES: tuple[str, ...] = ("policy_class", "observation_space", "action_space", "policy_kwargs",
                                     "context_len")

# Exact globals the unpickler may return: (module, qualified name). Importing these modules is safe.
_ALLOWED_GLOBALS: frozenset[tuple[str, str]] = frozenset(
    {
        # builtin containers and scalars (constructing them has no side effect)
        *(("builtins", name) for name in (
            "set", "frozenset", "slice", "range", "complex", "bytearray", "bytes", "tuple", "list",
            "dict", "int", "float", "bool", "str",
        )),
        ("_codecs", "encode"),  # how protocol 2 pickles bytes
        ("collections", "deque"),
        ("collections", "OrderedDict"),
        # pathlib (a str/Path dataset is saved with the model); pathlib._local on Python >= 3.13
        *((module, name) for module in ("pathlib", "pathlib._local") for name in (
            "Path", "PosixPath", "WindowsPath", "PurePath", "PurePosixPath", "PureWindowsPath",
        )),
        # numpy arrays, scalars, dtypes and random generators (numpy 2 "_core" and numpy 1 "core")
        ("numpy", "dtype"),
        ("numpy", "ndarray"),
        *((f"numpy.{core}.{module}", name) for core in ("_core", "core") for module, name in (
            ("multiarray", "_reconstruct"), ("multiarray", "scalar"), ("numeric", "_frombuffer"),
        )),
        ("numpy.random._pickle", "__generator_ctor"),
        ("numpy.random._pickle", "__bit_generator_ctor"),
        ("numpy.random._pickle", "__randomstate_ctor"),
        ("numpy.random.bit_generator", "__pyx_unpickle_SeedSequence"),
        ("numpy.random.bit_generator", "SeedSequence"),
        ("numpy.random._generator", "Generator"),
        ("numpy.random.mtrand", "RandomState"),
        ("numpy.random._pcg64", "PCG64"),
        ("numpy.random._pcg64", "PCG64DXSM"),
        ("numpy.random._mt19937", "MT19937"),
        ("numpy.random._philox", "Philox"),
        ("numpy.random._sfc64", "SFC64"),
        # learning-rate schedules: SB3's classes and rl-zoo's "lin_<value>"
        ("stable_baselines3.common.utils", "FloatSchedule"),
        ("stable_baselines3.common.utils", "LinearSchedule"),
        ("stable_baselines3.common.utils", "ConstantSchedule"),
        ("rl_zoo3.utils", "SimpleLinearSchedule"),
        # observations tagged with rewards (a model's last observation)
        ("sb3_drdt3.wrappers", "RewardTaggedArray"),
        ("sb3_drdt3.wrappers", "RewardTaggedDict"),
    }
)

# Module prefixes whose *classes* of the given kinds are allowed (see SafeUnpickler.find_class).
_SPACE_MODULES = ("gymnasium.spaces",)
_OPTIMIZER_MODULES = ("torch.optim",)

# Exact classes (module, qualified name) whose instances the pickle BUILD opcode may set state on,
# besides numpy's arrays, dtypes and random generators and gymnasium's spaces (see _may_build).
_BUILD_CLASSES: frozenset[tuple[str, str]] = frozenset(
    {
        ("collections", "OrderedDict"),  # a state_dict's ``_metadata``
        ("stable_baselines3.common.utils", "FloatSchedule"),
        ("stable_baselines3.common.utils", "LinearSchedule"),
        ("stable_baselines3.common.utils", "ConstantSchedule"),
        ("rl_zoo3.utils", "SimpleLinearSchedule"),
        ("sb3_drdt3.wrappers", "RewardTaggedDict"),
    }
)


class ModelFileError(ValueError):
    """A model file is truncated, corrupt or not a model zip; the message names the file and the fix."""


class UnsafeModelError(pickle.UnpicklingError):
    """A model file's ``data`` asks to rebuild a type outside the safe-load allow-list."""


def _within(module: str, prefixes: tuple[str, ...]) -> bool:
    return any(module == prefix or module.startswith(prefix + ".") for prefix in prefixes)


def _resolve(module: str, name: str) -> Any:
    obj: Any = sys.modules[module]
    for part in name.split("."):
        obj = getattr(obj, part)
    return obj


def _allowed_class(module: str, name: str) -> type | None:
    """The class ``module.name`` when it is one of the kinds DRDT3 saves, else None.

    A class in a module that is not imported yet is only imported when the module belongs to a
    package that is safe to import (gymnasium's spaces, torch.optim); a subclass of
    :class:`~sb3_drdt3.policies.SeqPolicy` or of torch's ``Optimizer`` defined elsewhere (a user's policy
    or optimizer) must be imported by the user before loading (this package's own modules are: some of
    them run a command line).
    """
    safe_to_import = _within(module, (*_SPACE_MODULES, *_OPTIMIZER_MODULES))
    if module not in sys.modules:
        if not safe_to_import:
            return None
        try:
            importlib.import_module(module)
        except ImportError:
            return None
    try:
        obj = _resolve(module, name)
    except AttributeError:
        return None
    if not isinstance(obj, type):
        return None
    from gymnasium import spaces

    from sb3_drdt3.policies import SeqPolicy

    if issubclass(obj, spaces.Space) and _within(obj.__module__, _SPACE_MODULES):
        return obj
    if issubclass(obj, SeqPolicy):
        return obj
    import torch

    if issubclass(obj, torch.optim.Optimizer):  # (torch.optim's, or a user's in a module already imported)
        return obj
    return None


# numpy's dtype flags for objects and pointers (NPY_ITEM_REFCOUNT, NPY_LIST_PICKLE, NPY_ITEM_IS_POINTER)
_POINTER_FLAGS = 1 | 2 | 4


def _is_dtype(obj: Any) -> bool:
    """Whether ``obj`` is a numpy dtype (imported lazily, as everywhere in this module)."""
    import numpy as np

    return isinstance(obj, np.dtype)


def _may_build(obj: Any) -> bool:
    """Whether the pickle BUILD opcode may set the state of ``obj``: an instance (never a class) of
    one of the data containers DRDT3's files hold (numpy checks the state its ``__setstate__`` gets)."""
    if isinstance(obj, type):
        return False
    cls = type(obj)
    if (cls.__module__, cls.__qualname__) in _BUILD_CLASSES:
        return True
    import numpy as np
    from gymnasium import spaces

    numpy_types = (np.ndarray, np.dtype, np.random.Generator, np.random.RandomState, np.random.BitGenerator,
                   np.random.SeedSequence)
    if isinstance(obj, numpy_types):
        return True
    return isinstance(obj, spaces.Space) and _within(cls.__module__, _SPACE_MODULES)


class SafeUnpickler(pickle._Unpickler):  # the Python unpickler: the C one cannot screen BUILD
    """An unpickler that only rebuilds the types DRDT3 saves in a model's ``data``.

    Allowed: the exact globals of an internal allow-list (builtin containers, deque, OrderedDict,
    pathlib paths, numpy arrays/scalars/dtypes/random generators, SB3's ``FloatSchedule``,
    ``LinearSchedule``, ``ConstantSchedule``, rl-zoo's ``SimpleLinearSchedule``, this package's
    tagged observations), gymnasium space classes, torch optimizer classes and
    :class:`~sb3_drdt3.policies.SeqPolicy` subclasses. Anything else (functions pickled by value,
    ``os.system``, ``builtins.eval``, arbitrary classes...) raises :class:`UnsafeModelError`, and so
    does a ``BUILD`` (state set through ``__setstate__`` or ``__dict__``) on anything but the data
    containers of :func:`_may_build` (arrays, dtypes, random generators, spaces, schedules,
    ``OrderedDict``, tagged observations), e.g. on a class or a path.

    :param file: a binary file holding one pickle.
    :param what: what is being unpickled, for the error message (e.g. ``"'m.zip' entry 'lr_schedule'"``).
    :param key: the model ``data`` entry being unpickled (for the ``custom_objects`` hint), if any.
    """

    def __init__(self, file: io.BufferedIOBase, what: str, key: str | None = None) -> None:
        super().__init__(file)
        self.what = what
        self.key = key

    trusted_call = "DRDT3.load(path, trusted=True)"  # (what an error suggests for a file the user trusts)
    dispatch = dict(pickle._Unpickler.dispatch)  # the opcodes, BUILD replaced below

    def load_build(self) -> None:
        """The BUILD opcode (``stack[-1]`` is the state, ``stack[-2]`` the object), screened by :func:`_may_build`."""
        if len(self.stack) < 2:  # (a malformed pickle: the stock BUILD raises)
            pickle._Unpickler.load_build(self)
            return
        obj = self.stack[-2]
        if not _may_build(obj):
            cls = obj if isinstance(obj, type) else type(obj)
            named = f"`{cls.__module__}.{cls.__qualname__}`"
            raise UnsafeModelError(
                f"Refusing to load {self.what}: it sets the state (pickle BUILD) of "
                f"{f'the class {named}' if isinstance(obj, type) else f'a {named} object'}, which "
                "DRDT3's files only do for arrays, dtypes, random generators, spaces, schedules and "
                "OrderedDicts; it could leave the object (or, for a class, every one of its uses) in a state "
                "its code does not expect. If you trust the file's origin, load it with "
                f"`{self.trusted_call}`; or {self._replace_hint()}."
            )
        self._check_build_state(obj, self.stack[-1])
        flags = obj.flags if _is_dtype(obj) else None
        pickle._Unpickler.load_build(self)
        if flags is not None:
            # A dtype's flags say how numpy treats its arrays' bytes (as objects, as pointers). A structured
            # dtype's BUILD sets its fields, which legitimately sets flags (16: needs the Python API; 128:
            # aligned); any other dtype's BUILD changes none, and no dtype of DRDT3's files holds objects.
            if (obj.flags & _POINTER_FLAGS) or (obj.fields is None and obj.flags != flags):
                raise UnsafeModelError(
                    f"Refusing to load {self.what}: it changes a numpy dtype's flags ({flags} -> {obj.flags}), "
                    "which no pickled dtype of DRDT3's files does; a file crafted so could make numpy read its "
                    f"bytes as object pointers. If you trust the file's origin, load it with `{self.trusted_call}`; "
                    f"or {self._replace_hint()}."
                )

    def _check_build_state(self, obj: Any, state: Any) -> None:
        """Refuse the states no DRDT3 file holds and that subvert an allowed type: an object dtype (its
        arrays' elements are objects, never in DRDT3's files), and dunder attributes (``__class__`` in a
        slot state re-classes the object)."""
        if (_is_dtype(obj) and obj.hasobject) or (
                isinstance(state, tuple) and any(_is_dtype(part) and part.hasobject for part in state)):
            raise UnsafeModelError(
                f"Refusing to load {self.what}: it holds a numpy object dtype (arrays of Python objects), which "
                "DRDT3's files never hold. If you trust the file's origin, load it with "
                f"`{self.trusted_call}`; or {self._replace_hint()}."
            )
        parts = state if isinstance(state, tuple) and len(state) == 2 else (state,)
        names = [name for part in parts if isinstance(part, dict) for name in part
                 if isinstance(name, str) and name.startswith("__") and name.endswith("__")]
        if names:
            cls = type(obj)
            raise UnsafeModelError(
                f"Refusing to load {self.what}: it sets {names} on a `{cls.__module__}.{cls.__qualname__}` "
                "object (pickle BUILD), which would change what the object is; DRDT3's files never do. If you "
                f"trust the file's origin, load it with `{self.trusted_call}`; or {self._replace_hint()}."
            )

    dispatch[pickle.BUILD[0]] = load_build

    def _replace_hint(self) -> str:
        if self.key is not None:
            return f"replace the entry with `DRDT3.load(path, custom_objects={{{self.key!r}: <value>}})`"
        return "replace the entry with `custom_objects`"

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _ALLOWED_GLOBALS:
            if module not in sys.modules:
                importlib.import_module(module)
            return _resolve(module, name)
        obj = _allowed_class(module, name)
        if obj is not None:
            return obj
        replace = self._replace_hint()
        raise UnsafeModelError(
            f"Refusing to load {self.what}: it asks for `{module}.{name}`, which is not among the "
            "types DRDT3 saves (gymnasium spaces, SB3 schedules, numpy arrays and generators, "
            "SeqPolicy classes), and unpickling it could run arbitrary code. If you trust the file's "
            f"origin, load it with `{self.trusted_call}`; or {replace} (a schedule function "
            "saved as learning_rate: custom_objects={'learning_rate': 1e-4}). A SeqPolicy or optimizer "
            "subclass of your own is allowed once its module is imported."
        )


def safe_loads(data: bytes, what: str = "pickled data", key: str | None = None) -> Any:
    """Unpickle ``data`` with :class:`SafeUnpickler` (see there for what is allowed).

    :param what: what ``data`` is, for the error message.
    :param key: the model ``data`` entry it is, for the error message's ``custom_objects`` hint.
    :raises UnsafeModelError: a type outside the allow-list.
    """
    return SafeUnpickler(io.BytesIO(data), what, key).load()



# Globals a policy file needs beyond a model's data: torch's tensor rebuilds (the storages are
# resolved by torch.load itself).
_TORCH_TENSOR_GLOBALS: frozenset[tuple[str, str]] = frozenset(
    {("torch._utils", "_rebuild_tensor_v2"), ("torch._utils", "_rebuild_parameter")}
)
# SB3 saves the policy's lr_schedule as ``getattr(BasePolicy, "_dummy_schedule")``.
_SB3_POLICY_CLASSES: frozenset[tuple[str, str]] = frozenset(
    {("stable_baselines3.common.policies", "BasePolicy"), ("stable_baselines3.common.policies", "BaseModel")}
)


def _dummy_schedule_getattr(obj: Any, name: str) -> Any:
    """``getattr`` restricted to what SB3's policy files use it for: ``<policy class>._dummy_schedule``."""
    from stable_baselines3.common.policies import BaseModel

    if name != "_dummy_schedule" or not (isinstance(obj, type) and issubclass(obj, BaseModel)):
        raise UnsafeModelError(
            f"Refusing to load a policy file: it asks for getattr({obj!r}, {name!r}), which SB3's policy "
            "files never contain, and it could reach arbitrary code. Load only files written by "
            "policy.save(), or use SB3's BasePolicy.load for a file whose origin you trust."
        )
    return getattr(obj, name)


class _PolicyFileUnpickler(SafeUnpickler):
    """:class:`SafeUnpickler` plus what ``BasePolicy.save`` adds: tensors and the dummy schedule."""

    trusted_call = "SeqPolicy.load(path, trusted=True)"

    def find_class(self, module: str, name: str) -> Any:
        module = {"__builtin__": "builtins"}.get(module, module)  # torch.save writes protocol 2
        if (module, name) in _TORCH_TENSOR_GLOBALS or (module, name) in _SB3_POLICY_CLASSES:
            return _resolve(module, name)
        if (module, name) == ("builtins", "getattr"):
            return _dummy_schedule_getattr
        return super().find_class(module, name)


def load_policy_file(path: str | os.PathLike | io.BufferedIOBase, map_location: Any = None) -> dict[str, Any]:
    """The ``{"data": constructor arguments, "state_dict": ...}`` of a file written by ``policy.save``,
    read with the allow-list of :class:`SafeUnpickler` (plus torch's tensor rebuilds).

    :raises UnsafeModelError: the file asks for a type outside the allow-list (names the type).
    """
    import types

    import torch

    what = f"policy file {str(path)!r}" if isinstance(path, (str, os.PathLike)) else "a policy file object"

    class Unpickler(_PolicyFileUnpickler):
        def __init__(self, file: io.BufferedIOBase, **_: Any) -> None:  # (torch passes encoding=)
            super().__init__(file, what)

    pickle_module = types.ModuleType("sb3_drdt3_policy_pickle")
    pickle_module.Unpickler = Unpickler  # type: ignore[attr-defined]
    pickle_module.load = lambda file, **_: Unpickler(file).load()  # type: ignore[attr-defined]
    return torch.load(path, map_location=map_location, pickle_module=pickle_module, weights_only=False)

# ---------------------------------------------------------------------------- saving
def model_zip_path(path: str | os.PathLike) -> pathlib.Path:
    """Where SB3's ``save(path)`` writes: ``path`` plus ``.zip`` when it has no suffix."""
    target = pathlib.Path(path)
    if target.suffix == "":
        target = target.with_name(target.name + ".zip")
    return target


def _pid_alive(pid: int) -> bool:
    """Whether process ``pid`` runs (also used for the dataset builds' staging folders, data/_minari.py)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove_stale_temporaries(target: pathlib.Path) -> None:
    """Delete temporary files of ``target`` left by saves whose process no longer runs."""
    prefix = f".{target.name}."
    try:
        names = os.listdir(target.parent)
    except OSError:
        return
    for name in names:
        if not (name.startswith(prefix) and name.endswith(".tmp")):
            continue
        pid = name[len(prefix):-len(".tmp")].split("-", 1)[0]
        if pid.isdigit() and int(pid) != os.getpid() and not _pid_alive(int(pid)):
            with contextlib.suppress(OSError):
                os.unlink(target.parent / name)


def _fsync_path(path: pathlib.Path, directory: bool = False) -> None:
    flags = os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0)
    try:
        fd = os.open(path, flags)
    except OSError:
        if directory:  # some platforms cannot open folders: the rename is still atomic
            return
        raise
    try:
        os.fsync(fd)
    except OSError:
        if not directory:
            raise
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_target(path: str | os.PathLike, suffix: str = "zip") -> Iterator[pathlib.Path]:
    """Yield a temporary path to write to; on success it replaces ``path`` atomically.

    ``path`` gets ``.<suffix>`` when it has none, ``_2`` when it is a folder (SB3's rules). The temporary file sits in the
    destination folder (created if missing) and is flushed to disk before :func:`os.replace`. On
    an exception it is removed and the destination is untouched.

    :param path: the destination.
    :param suffix: the suffix added to a suffix-less ``path``.
    :return: (yields) the temporary path; the caller writes the complete file there.
    """
    target = pathlib.Path(path)
    if target.suffix == "" and suffix:
        target = target.with_name(f"{target.name}.{suffix}")
    if target.is_symlink() and not target.is_dir():  # (SB3 writes through a file link, e.g. best.zip -> run_7.zip)
        target = pathlib.Path(os.path.realpath(target))
    if target.is_dir():  # SB3's rule for a destination that is a folder
        warnings.warn(f"Path '{target}' is a folder. Will save instead to {target}_2", stacklevel=3)
        target = target.with_name(f"{target.name}_2")
    target.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_temporaries(target)
    tmp = target.with_name(f".{target.name}.{os.getpid()}-{uuid.uuid4().hex[:12]}.tmp")
    try:
        yield tmp
        with contextlib.suppress(OSError):  # (a file re-saved keeps its permissions, as SB3's in-place write does)
            os.chmod(tmp, stat.S_IMODE(target.stat().st_mode))
        _fsync_path(tmp)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_path(target.parent, directory=True)


# ---------------------------------------------------------------------------- loading
def _read_source(path: str | os.PathLike | io.BufferedIOBase) -> tuple[bytes, str]:
    """The bytes of a model file and its name for messages (``path``, else ``path.zip``, like SB3)."""
    if isinstance(path, (str, os.PathLike)):
        candidate = pathlib.Path(path)
        if not candidate.is_file():
            with_zip = pathlib.Path(f"{candidate}.zip")
            if with_zip.is_file():
                candidate = with_zip
            elif not candidate.exists():
                raise FileNotFoundError(
                    f"No model file at {str(candidate)!r} (nor {str(with_zip)!r}). Check the path: "
                    "model.save(path) writes path.zip when path has no suffix."
                )
        try:
            return candidate.read_bytes(), repr(str(candidate))
        except IsADirectoryError as error:
            raise ModelFileError(f"{str(candidate)!r} is a folder, not a model file.") from error
    if hasattr(path, "read"):
        if hasattr(path, "seek"):
            with contextlib.suppress(OSError, ValueError):
                path.seek(0)
        data = path.read()
        if not isinstance(data, (bytes, bytearray)):
            raise TypeError(f"The file object {path!r} must be opened in binary mode ('rb').")
        return bytes(data), f"the file object {getattr(path, 'name', path)!r}"
    raise TypeError(f"path must be a str, a pathlib.Path or a binary file object, got {type(path).__name__}.")


def _corrupt(name: str, problem: str) -> ModelFileError:
    return ModelFileError(
        f"Model file {name} is truncated or corrupt: {problem}. It is not a complete model zip (a copy "
        "or download that stopped early, or a file written by an interrupted save of an older "
        "version). Load an intact copy, e.g. an earlier checkpoint, or save the model again."
    )


def _lacks(name: str, what: str) -> ModelFileError:
    """The error for a zip without ``what`` (members, or ``data`` entries) every model file has."""
    return ModelFileError(
        f"Model file {name} lacks {what}: it is not a model saved by DRDT3.save (or it is damaged). Load a file "
        "written by model.save."
    )


def _read_data(raw: bytes, name: str) -> dict[str, Any]:
    """Check the zip and return its ``data`` member parsed as JSON (serialized entries still encoded)."""
    try:
        with zipfile.ZipFile(io.BytesIO(raw)) as archive:
            names = archive.namelist()
            bad = archive.testzip()
            if bad is not None:
                raise _corrupt(name, f"member {bad!r} fails its CRC check")
            missing = [member for member in REQUIRED_MEMBERS if member not in names]
            if "data" not in names:
                raise _lacks(name, f"{missing} (members: {names})")
            text = archive.read("data").decode("utf-8")
    except ModelFileError:
        raise
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, UnicodeDecodeError, ValueError,
            RuntimeError, NotImplementedError) as error:  # (the last two: an encrypted or exotically compressed zip)
        raise _corrupt(name, f"{type(error).__name__}: {error}") from error
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as error:
        raise _corrupt(name, f"its 'data' member is not valid JSON ({type(error).__name__}: {error})") from error
    if not isinstance(data, dict):
        raise _corrupt(name, "its 'data' member is not a JSON object")
    policy_class = data.get("policy_class")
    module = policy_class.get("__module__") if isinstance(policy_class, dict) else None
    if isinstance(module, str) and module.split(".")[0] in ("stable_baselines3", "sb3_contrib"):
        init = policy_class.get("__init__")
        policy = init.split()[1].rsplit(".", 1)[0] if isinstance(init, str) and init.startswith("<function ") else "?"
        # (stable_baselines3.sac.policies -> SAC, sb3_contrib.tqc.policies -> TQC; the shared
        # stable_baselines3.common.policies serve PPO, A2C and others)
        parts = module.split(".")
        algo = parts[1].upper() if len(parts) > 2 and parts[1] != "common" else None
        how = f"{algo}.load(path)" if algo else "the class that saved it (e.g. PPO.load or A2C.load)"
        raise ModelFileError(
            f"Model file {name} is a model of another algorithm (its policy is {module}.{policy}, not a "
            f"sb3_drdt3 SeqPolicy): load it with {how}."
        )
    if missing:  # (the members; after the check above, which names a foreign model's algorithm instead)
        raise _lacks(name, f"{missing} (members: {names})")
    missing = [entry for entry in REQUIRED_ENTRIES if entry not in data]
    if missing:
        raise _lacks(name, f"the entries {missing} of its 'data' member")
    return data


def prepare_load(
    path: str | os.PathLike | io.BufferedIOBase,
    custom_objects: dict[str, Any] | None = None,
    trusted: bool = False,
) -> tuple[io.BytesIO, dict[str, Any] | None, dict[str, Any]]:
    """Read and check a model zip; decode its pickled ``data`` entries safely.

    :param path: the model file (SB3 rules: ``path`` or ``path.zip``) or a binary file object.
    :param custom_objects: SB3's replacements for ``data`` entries (those are not decoded).
    :param trusted: skip the allow-list: SB3 unpickles the entries itself (arbitrary code may run).
    :return: the file's bytes (to hand to SB3's ``load``), the ``custom_objects`` to pass it (the user's,
        plus every pickled entry already decoded by :class:`SafeUnpickler`), and the attributes an older zip
        lacks with the values its model was built and trained with (:func:`_missing_attributes`; for SB3's
        ``load`` kwargs, which set attributes).
    :raises FileNotFoundError: no such file.
    :raises ModelFileError: a truncated or corrupt file, or one that is not a model zip.
    :raises UnsafeModelError: an entry needs a type outside the allow-list (and not ``trusted``).
    """
    if custom_objects is not None and not isinstance(custom_objects, dict):
        raise TypeError(f"custom_objects must be a dict or None, got {type(custom_objects).__name__}.")
    raw, name = _read_source(path)
    data = _read_data(raw, name)
    if trusted:
        return io.BytesIO(raw), custom_objects, _missing_attributes(raw, data, _trusted_policy_kwargs(data))
    decoded: dict[str, Any] = dict(custom_objects or {})
    if "learning_rate" in decoded:
        # `lr_schedule` is rebuilt from `learning_rate` when the model is set up: a replaced learning rate
        # replaces the saved schedule too (which would be the saved function's wrapper).
        decoded.setdefault("lr_schedule", None)
    for key, item in data.items():
        if key in decoded or not _pickled(item):
            continue
        what = f"{name} entry {key!r} (saved as {item.get(':type:', 'an object')})"
        try:
            payload = base64.b64decode(str(item[":serialized:"]).encode(), validate=True)
        except (binascii.Error, ValueError) as error:
            raise _corrupt(name, f"entry {key!r} is not valid base64 ({error})") from error
        try:
            decoded[key] = safe_loads(payload, what, key)
        except UnsafeModelError:
            raise
        except Exception as error:  # noqa: BLE001 - any failure of a damaged pickle
            raise _corrupt(name, f"entry {key!r} cannot be unpickled ({type(error).__name__}: {error})") from error
    stored = data.get("policy_kwargs")
    policy_kwargs = decoded.get("policy_kwargs") if _pickled(stored) or "policy_kwargs" in (custom_objects or {}) else stored
    return io.BytesIO(raw), decoded, _missing_attributes(raw, data, policy_kwargs)


def read_model_zip(path: str | os.PathLike | io.BufferedIOBase) -> tuple[bytes, dict[str, Any]]:
    """A model zip's bytes and its ``data`` member as JSON (pickled entries still encoded), checked as
    :func:`prepare_load` checks them.

    :raises FileNotFoundError: no such file.
    :raises ModelFileError: a truncated or corrupt file, or one that is not a model zip.
    """
    raw, name = _read_source(path)
    return raw, _read_data(raw, name)


# Attributes a zip saved before they existed lacks, with the behaviour such a model was trained with. SB3's `load`
# builds the model with `__init__`'s defaults and then sets the zip's entries, so a missing entry would silently
# take today's default: `DRDT3.load` hands these to it as attributes to set. (0.1 before `dt3_loss_reduction`
# existed reduced the DT3 loss by the mean over action dimensions; the others equal today's defaults.)
LEGACY_DEFAULTS: dict[str, Any] = {
    "dt3_loss_reduction": "mean", "refiner_stop_gradient": False, "precision": "fp32", "compile": False,
    "window_sampling": "start",
}
_TTT_STATE = "dt3.blocks.0.ttt.W0"


def _missing_attributes(raw: bytes, data: dict[str, Any], policy_kwargs: Any) -> dict[str, Any]:
    """The attributes the zip's ``data`` lacks (:data:`LEGACY_DEFAULTS`), and ``_policy_defaults`` (the head
    count the network was built with) for a zip saved before models recorded it.

    The policy's default head count was 1 until zips began to save ``_target_return_applied`` (3 minutes
    later it was 4); a zip without a recorded count takes it from the TTT state's shape (``W0``: ``(heads,
    d, d)``), else (GPT, Mamba) from that marker. (A model saved before its first data, without that flag
    after the change, is read as 1 head: its weights were untrained.)

    :param policy_kwargs: the zip's ``policy_kwargs`` (decoded), or None where it cannot be read.
    """
    out = {key: value for key, value in LEGACY_DEFAULTS.items() if key not in data}
    if "_policy_defaults" in data:
        return out
    policy_kwargs = policy_kwargs if isinstance(policy_kwargs, dict) else {}
    heads = None if "ttt_n_heads" in policy_kwargs else _ttt_heads(raw)
    if heads is None:
        heads = 4 if "_target_return_applied" in data else 1
    out["_policy_defaults"] = {"n_heads": heads}
    return out


def _trusted_policy_kwargs(data: dict[str, Any]) -> Any:
    """The zip's ``policy_kwargs`` for a trusted load (a pickled entry unpickled as SB3 would), or None."""
    stored = data.get("policy_kwargs")
    if not _pickled(stored):
        return stored
    try:
        return pickle.loads(base64.b64decode(str(stored[":serialized:"]).encode()))
    except Exception:  # noqa: BLE001 - SB3's own load reports a damaged entry
        return None


def _pickled(entry: Any) -> bool:
    """Whether a ``data`` entry of the zip is SB3's base64 pickle (else plain JSON)."""
    return isinstance(entry, dict) and ":serialized:" in entry


def _ttt_heads(raw: bytes) -> int | None:
    """The TTT head count of the zip's policy weights (the first dimension of ``W0``), or None without TTT."""
    import torch as th

    with zipfile.ZipFile(io.BytesIO(raw)) as archive:
        state = th.load(io.BytesIO(archive.read("policy.pth")), map_location="cpu", weights_only=True)
    weight = state.get(_TTT_STATE) if isinstance(state, dict) else None
    return int(weight.shape[0]) if weight is not None and weight.dim() == 3 else None


# ---------------------------------------------------------------------------- rl-zoo's YAML files
def _yaml_loader() -> type:
    import yaml

    class ZooConfigLoader(yaml.SafeLoader):
        """PyYAML's SafeLoader plus the Python tags rl-zoo's ``args.yml``/``config.yml`` hold.

        rl-zoo writes them with ``yaml.dump`` of an ``OrderedDict`` (tag
        ``!!python/object/apply:collections.OrderedDict``), with tuples as ``!!python/tuple`` and the
        classes ``-params`` evaluated (``policy_kwargs:dict(optimizer_class=th.optim.Adam)``) as
        ``!!python/name:torch.optim.adam.Adam``, and reads them back with ``yaml.UnsafeLoader``, which
        builds any Python object a file names. This loader builds OrderedDicts, tuples and the classes a
        model zip may hold (the same allow-list as :func:`load`: torch optimizers, ``SeqPolicy``
        subclasses, gymnasium spaces), and refuses every other ``!!python/...`` tag.
        """

    def ordered_dict(loader: yaml.SafeLoader, node: yaml.Node) -> Any:
        from collections import OrderedDict

        args = loader.construct_sequence(node, deep=True)
        if len(args) > 1 or (args and not isinstance(args[0], list)):
            raise yaml.constructor.ConstructorError(
                None, None, "an OrderedDict takes one list of [key, value] pairs", node.start_mark
            )
        return OrderedDict(*args)

    def python_tuple(loader: yaml.SafeLoader, node: yaml.Node) -> tuple:
        return tuple(loader.construct_sequence(node, deep=True))

    def python_name(loader: yaml.SafeLoader, suffix: str, node: yaml.Node) -> type:
        module, _, attr = suffix.rpartition(".")
        cls = _allowed_class(module, attr) if module and attr else None
        if cls is None:
            raise yaml.constructor.ConstructorError(
                None, None, f"python/name:{suffix} is not a class a model may hold (a torch optimizer, a SeqPolicy, "
                "a gymnasium space)", node.start_mark)
        return cls

    ZooConfigLoader.add_multi_constructor("tag:yaml.org,2002:python/name:", python_name)
    ZooConfigLoader.add_constructor("tag:yaml.org,2002:python/object/apply:collections.OrderedDict", ordered_dict)
    ZooConfigLoader.add_constructor("tag:yaml.org,2002:python/tuple", python_tuple)
    return ZooConfigLoader


_ZOO_LOADER: type | None = None


def zoo_config_loader() -> type:
    """The YAML loader class for rl-zoo's run files (see ``ZooConfigLoader`` above); built once."""
    global _ZOO_LOADER
    if _ZOO_LOADER is None:
        _ZOO_LOADER = _yaml_loader()
    return _ZOO_LOADER


def load_zoo_yaml(source: Any, name: str | None = None) -> Any:
    """Read rl-zoo's ``args.yml``/``config.yml`` without building arbitrary Python objects.

    :param source: a path (str or ``os.PathLike``), an open text file, or YAML text (give ``name``).
    :param name: what ``source`` is, for messages (default: the path, or the file's ``name``).
    :raises ValueError: the file asks for a Python object other than an OrderedDict, a tuple or a class
        a model may hold.
    """
    import yaml

    if isinstance(source, os.PathLike) or (isinstance(source, str) and name is None):
        with open(source) as file:
            return load_zoo_yaml(file, repr(str(source)))
    name = name or repr(str(getattr(source, "name", "the YAML document")))
    try:
        return yaml.load(source, Loader=zoo_config_loader())  # noqa: S506 - a SafeLoader subclass
    except yaml.constructor.ConstructorError as error:
        raise ValueError(
            f"{name} asks YAML to build a Python object ({error.problem}); only OrderedDicts, tuples and the "
            "classes a model may hold (torch optimizers, SeqPolicy subclasses, gymnasium spaces; import a custom "
            "one first) are built, as building others could run code. Check where the file came from: "
            "sb3_drdt3.train writes no other."
        ) from error


class _SafeYaml:
    """Stand-in for the ``yaml`` module inside rl-zoo's enjoy: ``yaml.load`` uses :func:`load_zoo_yaml`.

    Whatever ``Loader`` rl-zoo asks for (``yaml.UnsafeLoader``), the safe zoo loader is used;
    everything else is PyYAML's.
    """

    def __getattr__(self, name: str) -> Any:
        import yaml

        if name in ("UnsafeLoader", "FullLoader", "Loader"):
            return zoo_config_loader()
        return getattr(yaml, name)

    @staticmethod
    def load(stream: Any, Loader: Any = None) -> Any:  # noqa: N803 - PyYAML's signature
        name = repr(str(getattr(stream, "name", "the YAML document")))
        document = load_zoo_yaml(stream, name)
        normalize = document.get("normalize") if isinstance(document, dict) else None
        if isinstance(normalize, str):
            # rl-zoo's get_saved_hyperparams eval()s a string "normalize": code from the file.
            raise ValueError(
                f"{name} sets normalize to the string {normalize!r}, which rl-zoo would eval() as Python code. "
                "DRDT3 runs never use VecNormalize (their config.yml has no such entry): check where the "
                "file came from."
            )
        return document


#: The module stand-in that :func:`sb3_drdt3.zoo.enjoy` puts in place of ``yaml`` in rl-zoo's modules.
safe_yaml = _SafeYaml()
