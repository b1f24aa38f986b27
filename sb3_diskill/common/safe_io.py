"""Files on disk: atomic writes, loading model files without unpickling, contained paths, inert ``policy_kwargs``.

- :func:`atomic_path` / :func:`atomic_write_bytes` / :func:`atomic_write_text`: a file is written to a temporary
  file in the same folder, flushed to disk and moved over the target with ``os.replace``, so that a process killed
  during the write leaves the old file (or none), never a truncated one. SB3 truncates the target and writes in
  place.
- :func:`describe_attributes` / :func:`safe_custom_objects`: SB3 stores every attribute that JSON cannot hold
  (spaces, schedules, the policy class, numpy generators, deques, ...) as a cloudpickle blob under
  ``":serialized:"``, and unpickling a blob runs whatever code it names. Our ``save`` also writes a plain-JSON
  description of each of these attributes (:data:`SPEC_KEY`); ``load(..., safe=True)`` rebuilds them from it and
  hands them to SB3 as ``custom_objects``, so that SB3 decodes no blob at all, and refuses a file with a blob it
  cannot rebuild, naming the key.
- :func:`resolve_inside`: a relative path that must stay inside a folder (no ``..``, no absolute path).
- :func:`eval_policy_kwargs`: rl-zoo3's ``policy_kwargs`` strings (``"dict(net_arch=[64], activation_fn=nn.Tanh)"``)
  evaluated by walking the expression's syntax tree: literals, ``dict(...)`` / ``list(...)`` / ``tuple(...)`` and
  the activation and optimiser classes of torch, nothing else (no builtins, no attribute access beyond those names).
"""

from __future__ import annotations

import ast
import collections
import errno
import io
import json
import math
import os
import re
import secrets
import stat
import zipfile
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

try:
    import fcntl
except ImportError:  # Windows
    fcntl = None  # type: ignore[assignment]

__all__ = [
    "SPEC_KEY",
    "SafeLoading",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_text",
    "describe_attributes",
    "eval_policy_kwargs",
    "read_model_data",
    "resolve_inside",
    "safe_custom_objects",
    "zip_target",
]

#: key of the plain-JSON descriptions in a saved model's ``data`` (written by ``BlackBoxAlgorithm.save``)
SPEC_KEY = "_safe_load_spec"

#: pickled entries that SB3's ``load`` rebuilds itself (``_setup_model``): ``lr_schedule`` from ``learning_rate``
REBUILT_ON_LOAD = frozenset({"lr_schedule"})
_ARRAY_DTYPES = frozenset(
    ("bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64", "float16", "float32", "float64")
)
_BIT_GENERATORS = ("PCG64", "PCG64DXSM", "SFC64")  # their states are plain ints (MT19937 and Philox hold arrays)


# ------------------------------------------------------------------------------------------------ atomic writes
_TEMPORARY_FLAGS = os.O_RDWR | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)


def _temporary_name(target: Path) -> re.Pattern[str]:
    """The names of ``target``'s temporary files: ``.<name>.<8 characters>.tmp`` (also ``tempfile.mkstemp``'s)."""
    return re.compile(rf"\.{re.escape(target.name)}\.[a-z0-9_]{{8}}\.tmp")


def _lock(fd: int) -> bool:
    """Take the exclusive lock that marks a temporary file as in use; False when another process holds it.

    The lock goes with the open file, so the kernel releases it when its process dies (even by SIGKILL).
    """
    if fcntl is None:
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    except OSError:
        return True  # a file system without flock (some NFS): no lock to take, none to respect
    return True


def _remove_stale_temporaries(target: Path) -> None:
    """Remove the temporary files of ``target`` that no running save holds (left by a process killed mid-save)."""
    pattern = _temporary_name(target)
    try:
        entries = [entry.path for entry in os.scandir(target.parent) if pattern.fullmatch(entry.name)]
    except OSError:
        return  # an unreadable folder: the save itself reports the error
    for path in entries:
        try:
            fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0))
        except OSError:
            continue  # renamed or removed meanwhile, or a symlink: not ours
        try:
            if _lock(fd):
                os.unlink(path)  # on Windows (no fcntl) a file another save has open cannot be removed: skipped
        except OSError:
            pass
        finally:
            os.close(fd)


def _create_temporary(target: Path) -> tuple[int, Path, int]:
    """Create a new temporary file next to ``target`` and lock it; the open descriptor, its path and final mode.

    The final mode is ``0o666`` less the process umask, as ``open(target, "w")`` gives a new file (``mkstemp``
    gives 0600): the kernel applies the umask on creation, so it is never read (``os.umask`` can only be read by
    setting it, a race with other threads). Until the rename the owner may read and write the file.
    """
    for _ in range(100):
        path = target.parent / f".{target.name}.{secrets.token_hex(4)}.tmp"
        try:
            fd = os.open(path, _TEMPORARY_FLAGS | getattr(os, "O_BINARY", 0), 0o666)
        except FileExistsError:
            continue
        if not _lock(fd):
            os.close(fd)  # a concurrent save's cleanup took it between our open and lock: it removes it
            continue
        mode = stat.S_IMODE(os.fstat(fd).st_mode)
        try:
            if mode & 0o600 != 0o600:  # a umask such as 0o277: SB3 reopens the file to write it
                os.chmod(path, mode | 0o600)
        except OSError:
            path.unlink(missing_ok=True)
            os.close(fd)
            raise
        return fd, path, mode
    raise FileExistsError(errno.EEXIST, "no unused temporary file name", str(target))


def _names(error: OSError, path: Path) -> bool:
    """Whether ``error`` is about ``path`` (as its ``filename`` or ``filename2``)."""
    return any(
        isinstance(name, (str, os.PathLike)) and os.fspath(name) == os.fspath(path)
        for name in (error.filename, error.filename2)
    )


def _about_target(error: OSError, target: Path) -> OSError:
    """``error`` told of ``target`` rather than of its temporary file (the subclass follows the errno)."""
    if error.errno is None:
        return OSError(f"cannot write {target}: {error}")
    return OSError(error.errno, error.strerror, str(target))


@contextmanager
def atomic_path(target: str | os.PathLike) -> Iterator[Path]:
    """A temporary path next to ``target``; on a clean exit its file is synced and moved onto ``target``.

    The temporary file is in the same folder (``os.replace`` is atomic only within one file system), is named
    ``.<target name>.<8 random characters>.tmp`` (ending in ``.tmp`` so that SB3 adds no ``.zip``) and is
    created with the mode ``open(target, "w")`` gives a new file (``0o666`` less the umask), which ``target``
    then has. If the block raises, the temporary file is removed and ``target`` is left as it was.

    A save killed before its rename leaves its temporary file behind: each save first removes those of the same
    ``target`` (that name pattern, in that folder, nothing else) that no running save holds. A save holds an
    exclusive ``flock`` on its temporary file until it ends, which the kernel drops when its process dies.

    An ``OSError`` of creating, syncing or renaming the temporary file, or one raised by the block that names
    it, is raised again naming ``target`` (same errno, so the same subclass: ``PermissionError``, ...), with the
    original as ``__cause__``.

    :param target: the final path (its folder is created if needed)
    :return: the temporary path to write to
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_temporaries(target)
    try:
        fd, tmp, final_mode = _create_temporary(target)
    except OSError as error:
        raise _about_target(error, target) from error
    if fcntl is None:
        os.close(fd)  # Windows: an open file cannot be replaced; nothing to hold without flock
        fd = -1
    try:
        try:
            yield tmp
        except OSError as error:
            if _names(error, tmp):
                raise _about_target(error, target) from error
            raise
        try:
            with open(tmp, "rb+") as file:  # the data on disk before the rename: a crash leaves old or new, not torn
                os.fsync(file.fileno())
            if stat.S_IMODE(os.stat(tmp).st_mode) != final_mode:
                os.chmod(tmp, final_mode)
            os.replace(tmp, target)
        except OSError as error:
            raise _about_target(error, target) from error
    finally:
        tmp.unlink(missing_ok=True)  # before the lock goes: no moment where another save could take it as stale
        if fd >= 0:
            os.close(fd)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (:func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically (:func:`atomic_path`)."""
    atomic_write_bytes(path, text.encode())


def zip_target(path: str | os.PathLike) -> Path:
    """The file SB3's ``save`` writes for ``path``: the path itself, with ``.zip`` added when it has no suffix."""
    path = Path(path)
    return path if path.suffix else Path(f"{path}.zip")


# ------------------------------------------------------------------------------- plain descriptions of objects
def _json(value: Any) -> bool:
    try:
        json.dumps(value)
    except (TypeError, ValueError, OverflowError):
        return False
    return True


def _activation_classes() -> dict[str, type]:
    from torch import nn

    return {
        name: obj
        for name, obj in vars(nn.modules.activation).items()
        if isinstance(obj, type) and issubclass(obj, nn.Module) and obj is not nn.Module
    }


def _optimizer_classes() -> dict[str, type]:
    import torch as th

    return {
        name: obj
        for name, obj in vars(th.optim).items()
        if isinstance(obj, type) and issubclass(obj, th.optim.Optimizer) and obj is not th.optim.Optimizer
    }


def describe(value: Any, policy_aliases: Mapping[str, type] | None = None) -> dict[str, Any] | None:
    """A plain-JSON description of ``value`` that :func:`rebuild` turns back into an equal object, or None.

    Described: JSON values, dicts with string keys, lists and tuples of described values, gymnasium ``Box``
    spaces, numpy arrays of numbers or booleans, deques of JSON values, numpy ``Generator`` s (PCG64, PCG64DXSM,
    SFC64), SB3's ``ConstantSchedule`` / ``LinearSchedule`` / ``FloatSchedule``, torch activation and optimiser
    classes, a policy class that is one of ``policy_aliases``, and our ``TrustRegionProjection`` and SVSL
    punishments. Anything else (a lambda, a user's class or callable) is not.

    :param value: the object
    :param policy_aliases: alias -> policy class of the algorithm
    :return: the description, or None when ``value`` (or a part of it) has none
    """
    from gymnasium import spaces
    from stable_baselines3.common.utils import ConstantSchedule, FloatSchedule, LinearSchedule

    from sb3_diskill.moe.projections import TrustRegionProjection
    from sb3_diskill.svsl.punishment import BallDistancePunishment, BoxDistancePunishment, NearestValidPunishment

    aliases = dict(policy_aliases or {})
    if value is None or isinstance(value, (bool, int, str)) or (isinstance(value, float) and _json(value)):
        return {"kind": "json", "value": value}
    if isinstance(value, dict) and all(isinstance(k, str) for k in value):
        items = {k: describe(v, aliases) for k, v in value.items()}
        return None if any(v is None for v in items.values()) else {"kind": "dict", "items": items}
    if isinstance(value, (list, tuple)):
        parts = [describe(v, aliases) for v in value]
        kind = "list" if isinstance(value, list) else "tuple"
        return None if any(p is None for p in parts) else {"kind": kind, "items": parts}
    if isinstance(value, np.ndarray):
        if value.dtype.name not in _ARRAY_DTYPES:
            return None
        return {"kind": "ndarray", "dtype": value.dtype.name, "shape": list(value.shape), "data": value.tolist()}
    if type(value) is spaces.Box:
        return {"kind": "Box", "dtype": value.dtype.name, "low": describe(value.low), "high": describe(value.high)}
    if isinstance(value, collections.deque):
        items = list(value)
        return {"kind": "deque", "items": items, "maxlen": value.maxlen} if _json(items) else None
    if isinstance(value, np.random.Generator):
        state = value.bit_generator.state
        if state.get("bit_generator") not in _BIT_GENERATORS or not _json(state):
            return None
        return {"kind": "Generator", "state": state}
    if type(value) is ConstantSchedule:
        return {"kind": "ConstantSchedule", "val": float(value.val)}
    if type(value) is LinearSchedule:
        return {"kind": "LinearSchedule", "start": value.start, "end": value.end, "end_fraction": value.end_fraction}
    if type(value) is FloatSchedule:
        inner = describe(value.value_schedule, aliases)
        return None if inner is None else {"kind": "FloatSchedule", "value_schedule": inner}
    if isinstance(value, type):
        for alias, policy_class in aliases.items():
            if value is policy_class:
                return {"kind": "policy_class", "alias": alias}
        for kind, table in (("activation", _activation_classes()), ("optimizer", _optimizer_classes())):
            if table.get(value.__name__) is value:
                return {"kind": kind, "name": value.__name__}
        return None
    if type(value) is TrustRegionProjection:
        return {
            "kind": "TrustRegionProjection",
            "proj_type": value.proj_type,
            "mean_bound": float(value.mean_bound),
            "cov_bound": float(value.cov_bound),
        }
    if type(value) is BoxDistancePunishment:
        return {
            "kind": "BoxDistancePunishment",
            "low": value.low.tolist(),
            "high": value.high.tolist(),
            "scale": value.scale,
        }
    if type(value) is BallDistancePunishment:
        center = None if value.center is None else value.center.tolist()
        return {"kind": "BallDistancePunishment", "radius": value.radius, "center": center, "scale": value.scale}
    if type(value) is NearestValidPunishment:
        return {
            "kind": "NearestValidPunishment",
            "reference_contexts": value.reference_contexts.tolist(),
            "scale": value.scale,
            "chunk_size": value.chunk_size,
        }
    return None


def describe_attributes(data: Mapping[str, Any], policy_aliases: Mapping[str, type]) -> dict[str, dict[str, Any]]:
    """Descriptions (:func:`describe`) of the entries of ``data`` that SB3 would cloudpickle (not JSON values).

    :param data: attribute name -> value, as SB3's ``save`` collects them
    :param policy_aliases: alias -> policy class of the algorithm
    :return: name -> description, for the entries that have one
    """
    specs = {}
    for key, value in data.items():
        if key == SPEC_KEY or _json(value):
            continue
        spec = describe(value, policy_aliases)
        if spec is not None:
            specs[key] = spec
    return specs


def _field(spec: Mapping[str, Any], name: str, types: type | tuple[type, ...], where: str) -> Any:
    value = spec.get(name)
    allowed = types if isinstance(types, tuple) else (types,)
    if not isinstance(value, allowed) or (isinstance(value, bool) and bool not in allowed):
        raise ValueError(f"{where}: field {name!r} must be {types}, got {value!r:.80}")
    return value


def _number(spec: Mapping[str, Any], name: str, where: str) -> float:
    value = _field(spec, name, (int, float), where)
    if isinstance(value, bool):
        raise ValueError(f"{where}: field {name!r} must be a number, got {value!r}")
    return float(value)


def rebuild(spec: Any, policy_aliases: Mapping[str, type], where: str) -> Any:
    """The object a description of :func:`describe` stands for, checked field by field (no code is run).

    :param spec: the description
    :param policy_aliases: alias -> policy class of the loading algorithm
    :param where: the key it belongs to (for error messages)
    :return: the object
    :raises ValueError: a malformed or unknown description
    """
    from gymnasium import spaces
    from stable_baselines3.common.utils import ConstantSchedule, FloatSchedule, LinearSchedule

    from sb3_diskill.moe.projections import TrustRegionProjection
    from sb3_diskill.svsl.punishment import BallDistancePunishment, BoxDistancePunishment, NearestValidPunishment

    if not isinstance(spec, dict) or not isinstance(spec.get("kind"), str):
        raise ValueError(f"{where}: malformed description {spec!r:.80}")
    kind = spec["kind"]
    if kind == "json":
        value = spec.get("value")
        if value is not None and not isinstance(value, (bool, int, float, str)):
            raise ValueError(f"{where}: a json description holds a plain value, got {value!r:.80}")
        return value
    if kind == "dict":
        items = _field(spec, "items", dict, where)
        return {str(k): rebuild(v, policy_aliases, f"{where}.{k}") for k, v in items.items()}
    if kind in ("list", "tuple"):
        parts = [rebuild(v, policy_aliases, f"{where}[{i}]") for i, v in enumerate(_field(spec, "items", list, where))]
        return parts if kind == "list" else tuple(parts)
    if kind == "ndarray":
        dtype = _field(spec, "dtype", str, where)
        if dtype not in _ARRAY_DTYPES:
            raise ValueError(f"{where}: array dtype must be one of {sorted(_ARRAY_DTYPES)}, got {dtype!r}")
        shape = tuple(int(d) for d in _field(spec, "shape", list, where))
        data = spec.get("data")
        if not isinstance(data, (list, int, float, bool)):
            raise ValueError(f"{where}: array data must be a (nested) list of numbers")
        array = np.asarray(data, dtype=dtype)
        if array.shape != shape:
            raise ValueError(f"{where}: array data of shape {array.shape}, expected {shape}")
        return array
    if kind == "Box":
        dtype = _field(spec, "dtype", str, where)
        if dtype not in _ARRAY_DTYPES:
            raise ValueError(f"{where}: Box dtype must be one of {sorted(_ARRAY_DTYPES)}, got {dtype!r}")
        low = rebuild(spec.get("low"), policy_aliases, f"{where}.low")
        high = rebuild(spec.get("high"), policy_aliases, f"{where}.high")
        if not (isinstance(low, np.ndarray) and isinstance(high, np.ndarray)):
            raise ValueError(f"{where}: Box bounds must be arrays")
        return spaces.Box(low=low, high=high, dtype=np.dtype(dtype))
    if kind == "deque":
        items = _field(spec, "items", list, where)
        maxlen = spec.get("maxlen")
        if maxlen is not None and (isinstance(maxlen, bool) or not isinstance(maxlen, int) or maxlen < 0):
            raise ValueError(f"{where}: deque maxlen must be None or an integer >= 0, got {maxlen!r}")
        for item in items:
            if not _plain(item):
                raise ValueError(f"{where}: deque items must be plain JSON values, got {item!r:.80}")
        return collections.deque(items, maxlen=maxlen)
    if kind == "Generator":
        state = _field(spec, "state", dict, where)
        name = state.get("bit_generator")
        if name not in _BIT_GENERATORS:
            raise ValueError(f"{where}: bit generator must be one of {_BIT_GENERATORS}, got {name!r}")
        bit_generator = getattr(np.random, name)()
        try:
            bit_generator.state = state
        except (TypeError, ValueError, KeyError) as error:
            raise ValueError(f"{where}: invalid {name} state ({error})") from error
        return np.random.Generator(bit_generator)
    if kind == "ConstantSchedule":
        return ConstantSchedule(_number(spec, "val", where))
    if kind == "LinearSchedule":
        return LinearSchedule(
            _number(spec, "start", where), _number(spec, "end", where), _number(spec, "end_fraction", where)
        )
    if kind == "FloatSchedule":
        inner = rebuild(spec.get("value_schedule"), policy_aliases, f"{where}.value_schedule")
        if not isinstance(inner, (ConstantSchedule, LinearSchedule)):
            raise ValueError(f"{where}: a FloatSchedule wraps a ConstantSchedule or LinearSchedule")
        return FloatSchedule(inner)
    if kind == "policy_class":
        alias = _field(spec, "alias", str, where)
        if alias not in policy_aliases:
            raise ValueError(f"{where}: policy alias must be one of {sorted(policy_aliases)}, got {alias!r}")
        return policy_aliases[alias]
    if kind in ("activation", "optimizer"):
        table = _activation_classes() if kind == "activation" else _optimizer_classes()
        name = _field(spec, "name", str, where)
        if name not in table:
            raise ValueError(f"{where}: unknown {kind} class {name!r}")
        return table[name]
    if kind == "TrustRegionProjection":
        proj_type = _field(spec, "proj_type", str, where)
        return TrustRegionProjection(proj_type, _number(spec, "mean_bound", where), _number(spec, "cov_bound", where))
    if kind == "BoxDistancePunishment":
        low, high = (np.asarray(_field(spec, k, list, where), dtype=np.float64) for k in ("low", "high"))
        return BoxDistancePunishment(low, high, _number(spec, "scale", where))
    if kind == "BallDistancePunishment":
        center = spec.get("center")
        center_array = None if center is None else np.asarray(_field(spec, "center", list, where), dtype=np.float64)
        return BallDistancePunishment(_number(spec, "radius", where), center_array, _number(spec, "scale", where))
    if kind == "NearestValidPunishment":
        reference = np.asarray(_field(spec, "reference_contexts", list, where), dtype=np.float64)
        chunk = _field(spec, "chunk_size", int, where)
        return NearestValidPunishment(reference, _number(spec, "scale", where), chunk)
    raise ValueError(f"{where}: unknown description kind {kind!r}")


def _plain(value: Any) -> bool:
    """Whether ``value`` is a JSON value built of dicts with string keys, lists and scalars only."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return True
    if isinstance(value, list):
        return all(_plain(v) for v in value)
    if isinstance(value, dict):
        return all(isinstance(k, str) and _plain(v) for k, v in value.items())
    return False


def read_model_data(path: str | os.PathLike | io.BufferedIOBase) -> dict[str, Any]:
    """The ``data`` JSON of an SB3 model zip, read without decoding anything in it (the stream is rewound)."""
    from stable_baselines3.common.save_util import open_path

    file = open_path(path, "r", verbose=0, suffix="zip")
    position = file.tell()
    try:
        with zipfile.ZipFile(file) as archive:
            if "data" not in archive.namelist():
                raise ValueError(f"{path} holds no 'data' entry: not a model file saved by SB3")
            data = json.loads(archive.read("data").decode())
    except zipfile.BadZipFile as error:
        raise ValueError(f"{path} is not a zip file") from error
    finally:
        if isinstance(path, io.BufferedIOBase):
            file.seek(position)
        else:
            file.close()
    if not isinstance(data, dict):
        raise ValueError(f"{path}: its 'data' entry must be a JSON object")
    return data


def safe_custom_objects(
    path: str | os.PathLike | io.BufferedIOBase,
    policy_aliases: Mapping[str, type],
    custom_objects: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """``custom_objects`` for SB3's ``load`` that replace every ``":serialized:"`` entry of the file.

    Each serialized entry is taken from ``custom_objects`` when the caller gives it, else rebuilt from the file's
    plain description (:data:`SPEC_KEY`, :func:`rebuild`), else, for :data:`REBUILT_ON_LOAD`, left to the model.
    SB3 then unpickles nothing: its ``json_to_data`` takes every key of ``custom_objects`` as it is.

    :param path: the model file (or an open binary stream, rewound afterwards)
    :param policy_aliases: alias -> policy class of the loading algorithm (the only policy classes accepted)
    :param custom_objects: the caller's replacements (trusted)
    :return: the caller's ``custom_objects`` plus one rebuilt object per other serialized entry
    :raises ValueError: naming the first serialized entry that has no valid description
    """
    data = read_model_data(path)
    objects = dict(custom_objects or {})
    specs = data.get(SPEC_KEY)
    specs = specs if isinstance(specs, dict) else {}
    for key, item in data.items():
        if key in objects or not (isinstance(item, dict) and ":serialized:" in item):
            continue
        if key not in specs and key in REBUILT_ON_LOAD:
            objects[key] = None  # the model's _setup_model rebuilds it from plain attributes
            continue
        if key not in specs:
            kind = item.get(":type:", "an object") if isinstance(item, dict) else "an object"
            raise ValueError(
                f"safe load of {path}: the entry {key!r} is a pickled {kind} that this package cannot rebuild from "
                f"plain data (unpickling it could run code). Pass it in custom_objects, or load with safe=False "
                f"only if you trust the file"
            )
        objects[key] = rebuild(specs[key], policy_aliases, f"safe load of {path}: entry {key!r}")
    return objects


# ------------------------------------------------------------------------------------------------ contained paths
def resolve_inside(root: str | os.PathLike, relative: str | os.PathLike, what: str = "path") -> Path:
    """``root / relative`` resolved, refused when it is absolute or leaves ``root`` (``..``, symlinks).

    :param root: the folder that must contain the result
    :param relative: a relative path
    :param what: what the path is, for the error message
    :return: the resolved path inside ``root``
    :raises ValueError: when the path is absolute or resolves outside ``root``
    """
    text = os.fspath(relative)
    if not text or os.path.isabs(text) or Path(text).is_absolute():
        raise ValueError(f"{what} must be a relative path inside {root}, got {text!r}")
    base = Path(root).resolve()
    path = (base / text).resolve()
    if path != base and base not in path.parents:
        raise ValueError(f"{what} {text!r} resolves to {path}, outside {base}")
    return path


# ------------------------------------------------------------------------------------------------ policy_kwargs
def _policy_names() -> dict[str, Any]:
    """Dotted names a ``policy_kwargs`` string may use: torch's activation and optimiser classes."""
    names: dict[str, Any] = {}
    for prefix in ("nn", "th.nn", "torch.nn"):
        names.update({f"{prefix}.{name}": obj for name, obj in _activation_classes().items()})
    for prefix in ("th.optim", "torch.optim"):
        names.update({f"{prefix}.{name}": obj for name, obj in _optimizer_classes().items()})
    return names


def _dotted(node: ast.expr) -> str | None:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        head = _dotted(node.value)
        return None if head is None else f"{head}.{node.attr}"
    return None


def _evaluate(node: ast.expr, names: Mapping[str, Any], text: str) -> Any:
    if isinstance(node, ast.Constant) and isinstance(node.value, (bool, int, float, str, type(None))):
        return node.value
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        operand = _evaluate(node.operand, names, text)
        if isinstance(operand, (int, float)) and not isinstance(operand, bool):
            return -operand if isinstance(node.op, ast.USub) else operand
    if isinstance(node, (ast.List, ast.Tuple)):
        items = [_evaluate(e, names, text) for e in node.elts]
        return items if isinstance(node, ast.List) else tuple(items)
    if isinstance(node, ast.Dict) and None not in node.keys:
        pairs = zip(node.keys, node.values, strict=True)
        return {_evaluate(k, names, text): _evaluate(v, names, text) for k, v in pairs}  # type: ignore[arg-type]
    if isinstance(node, (ast.Name, ast.Attribute)):
        dotted = _dotted(node)
        if dotted in names:
            return names[dotted]
        if dotted in ("True", "False", "None"):
            return {"True": True, "False": False, "None": None}[dotted]
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("dict", "list", "tuple"):
        args = [_evaluate(a, names, text) for a in node.args]
        kwargs = {}
        for keyword in node.keywords:
            if keyword.arg is None:
                raise ValueError(f"policy_kwargs {text!r}: ** unpacking is not allowed")
            kwargs[keyword.arg] = _evaluate(keyword.value, names, text)
        if node.func.id == "dict":
            if len(args) > 1 or (args and not isinstance(args[0], dict)):
                raise ValueError(f"policy_kwargs {text!r}: dict() takes keywords or one dict")
            return {**(args[0] if args else {}), **kwargs}
        if kwargs or len(args) > 1:
            raise ValueError(f"policy_kwargs {text!r}: {node.func.id}() takes one list or tuple")
        return list(*args) if node.func.id == "list" else tuple(*args)
    snippet = ast.get_source_segment(text, node) or type(node).__name__
    raise ValueError(
        f"policy_kwargs {text!r}: {snippet!r} is not allowed; policy_kwargs may hold literals, dict/list/tuple and "
        f"torch activation or optimiser classes (nn.Tanh, th.optim.Adam, ...)"
    )


def eval_policy_kwargs(text: str) -> dict[str, Any]:
    """rl-zoo3's ``policy_kwargs`` string as a dict, without ``eval``: literals, ``dict``/``list``/``tuple`` and
    torch's activation classes (``nn.Tanh``, ``th.nn.ReLU``, ``torch.nn.ELU``, ...) and optimiser classes
    (``th.optim.Adam``, ...) only.

    :param text: e.g. ``"dict(net_arch=dict(pi=[32, 32], vf=[32, 32]), activation_fn=nn.Tanh)"``
    :return: the keyword arguments
    :raises ValueError: anything else in the string (a call, a name, an attribute), naming it
    """
    if not isinstance(text, str):
        raise TypeError(f"policy_kwargs must be a string here, got {type(text).__name__}")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as error:
        raise ValueError(f"policy_kwargs {text!r} is not a Python expression: {error.msg}") from error
    value = _evaluate(tree.body, _policy_names(), text.strip())
    if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
        raise ValueError(f"policy_kwargs {text!r} must evaluate to a dict with string keys, got {type(value).__name__}")
    if any(isinstance(v, float) and not math.isfinite(v) for v in value.values()):
        raise ValueError(f"policy_kwargs {text!r} holds a non-finite number")
    return value


class SafeLoading:
    """An algorithm class whose ``load`` defaults to ``safe=True``; everything else is the class's own.

    ``python -m sb3_diskill.enjoy`` puts it in rl-zoo3's algorithm table for our algorithms, so that the files it
    is pointed at (which it did not write) are loaded without unpickling (``--unsafe-load`` turns it off).

    :param algorithm: the algorithm class (or a ``LazyAlgorithm`` standing for it)
    """

    def __init__(self, algorithm: Any) -> None:
        self.algorithm = algorithm

    def load(self, *args: Any, safe: bool = True, **kwargs: Any) -> Any:
        """The class's ``load`` with ``safe=True`` unless the caller says otherwise."""
        return self.algorithm.load(*args, safe=safe, **kwargs)

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        return self.algorithm(*args, **kwargs)

    def __getattr__(self, attribute: str) -> Any:
        if attribute.startswith("__"):
            raise AttributeError(attribute)
        return getattr(self.algorithm, attribute)
