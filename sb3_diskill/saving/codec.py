"""Plain-JSON descriptions of the objects a model saves, so that a file can be loaded without unpickling it.

SB3 stores every attribute that JSON cannot hold (spaces, schedules, the policy class, numpy generators, deques,
...) as a cloudpickle blob under ``":serialized:"``, and unpickling a blob runs whatever code it names. Our
``save`` also writes a plain-JSON description of each of these attributes (:func:`describe_attributes`, under
:data:`SPEC_KEY`); a safe load rebuilds them from it (:func:`rebuild`, checked field by field, no code named by
the file is run) and hands them to SB3 as ``custom_objects`` (:mod:`sb3_diskill.common.loading`).

A description is a JSON object ``{"kind": <name>, <fields>...}``. Each kind is registered once
(:func:`register_kind`) with the type it describes and two functions::

    register_kind(
        "TrustRegionProjection",
        TrustRegionProjection,
        describe=lambda projection, describe: {"proj_type": projection.proj_type, ...},
        rebuild=lambda spec: TrustRegionProjection(spec.string("proj_type"), ...),
    )

``describe(value, describe)`` gives the fields (plain JSON; its second argument describes a part, e.g. an array)
or None when this value has none; ``rebuild(spec)`` builds the object from a :class:`Spec`, whose accessors check
each field's type. The kind names are written into model files: a kind is never renamed, or older files stop
loading safely.

Built in here (third-party types): JSON values, dicts with string keys, lists, tuples, numpy arrays of numbers or
booleans, deques of JSON values, numpy ``Generator`` s (PCG64, PCG64DXSM, SFC64), gymnasium ``Box`` spaces, SB3's
``ConstantSchedule`` / ``LinearSchedule`` / ``FloatSchedule``, torch activation and optimiser classes, and a
policy class given by its algorithm's alias. Our own types register themselves in their modules
(:class:`~sb3_diskill.moe.projections.TrustRegionProjection` in :mod:`sb3_diskill.moe.projections`, SVSL's
punishments in :mod:`sb3_diskill.svsl.punishment`), which the algorithms' modules import. Anything else (a lambda,
a user's class or callable) has no description, and a safe load refuses it.
"""

from __future__ import annotations

import collections
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.utils import ConstantSchedule, FloatSchedule, LinearSchedule
from torch import nn

__all__ = [
    "SPEC_KEY",
    "Spec",
    "activation_classes",
    "describe",
    "describe_attributes",
    "optimizer_classes",
    "rebuild",
    "register_kind",
    "registered_kinds",
]

#: key of the plain-JSON descriptions in a saved model's ``data`` (written by ``BlackBoxAlgorithm.save``)
SPEC_KEY = "_safe_load_spec"

_ARRAY_DTYPES = frozenset(
    ("bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64", "float16", "float32", "float64")
)
_BIT_GENERATORS = ("PCG64", "PCG64DXSM", "SFC64")  # their states are plain ints (MT19937 and Philox hold arrays)

#: ``describe(value, describe_part)``: the fields of ``value``'s description (without ``"kind"``), or None
DescribeFn = Callable[[Any, Callable[[Any], "dict[str, Any] | None"]], "Mapping[str, Any] | None"]
#: ``rebuild(spec)``: the object a description stands for
RebuildFn = Callable[["Spec"], Any]


@dataclass(frozen=True)
class _Kind:
    name: str
    cls: type | None  # None: a kind that the codec itself chooses (JSON values, classes)
    describe: DescribeFn | None
    rebuild: RebuildFn
    subclasses: bool  # whether instances of subclasses of cls are described as cls


_KINDS: dict[str, _Kind] = {}  # kind name -> kind
_BY_TYPE: dict[type, _Kind] = {}  # described type -> kind


def _add(name: str, cls: type | None, describe: DescribeFn | None, rebuild: RebuildFn, subclasses: bool) -> None:
    old = _KINDS.get(name)
    if old is not None:
        reloaded = (
            old.cls is not None
            and cls is not None
            and (old.cls.__module__, old.cls.__qualname__) == (cls.__module__, cls.__qualname__)
            and old.cls is not cls
        )
        if not reloaded:  # importlib.reload of the registering module makes a new class of the same name
            raise ValueError(f"the description kind {name!r} is already registered (for {old.cls!r})")
        del _BY_TYPE[old.cls]  # type: ignore[arg-type]
    if cls is not None and cls in _BY_TYPE:
        raise ValueError(f"{cls.__qualname__} is already registered, as the description kind {_BY_TYPE[cls].name!r}")
    kind = _Kind(name, cls, describe, rebuild, subclasses)
    _KINDS[name] = kind
    if cls is not None:
        _BY_TYPE[cls] = kind


def register_kind(name: str, cls: type, describe: DescribeFn, rebuild: RebuildFn, *, subclasses: bool = False) -> None:
    """Register a saveable type: its values are described (on save) and rebuilt (on a safe load) as ``name``.

    :param name: the kind written into the files (``{"kind": name, ...}``); never rename it once files exist
    :param cls: the type described; by default only its exact instances (a subclass may hold more state)
    :param describe: ``describe(value, describe_part)``: the fields of the description as plain JSON (without
        ``"kind"``), or None when this value has none; ``describe_part`` describes a part (None when it has none)
    :param rebuild: ``rebuild(spec)``: the object, built from the checked fields of a :class:`Spec`; raise
        ``ValueError`` for a malformed description (the :class:`Spec` accessors do)
    :param subclasses: describe instances of subclasses of ``cls`` too (rebuilt as ``cls``)
    :raises ValueError: when ``name`` or ``cls`` is registered already
    """
    if not isinstance(name, str) or not name:
        raise TypeError(f"a description kind is a non-empty string, got {name!r}")
    if not isinstance(cls, type):
        raise TypeError(f"register_kind takes a class, got {cls!r}")
    if not (callable(describe) and callable(rebuild)):
        raise TypeError("register_kind takes a describe and a rebuild function")
    _add(name, cls, describe, rebuild, subclasses)


def registered_kinds() -> dict[str, type | None]:
    """Every registered kind: name -> the type it describes (None for JSON values and classes)."""
    return {name: kind.cls for name, kind in _KINDS.items()}


def _kind_of(cls: type) -> _Kind | None:
    kind = _BY_TYPE.get(cls)
    if kind is not None:
        return kind
    for base in cls.__mro__[1:]:
        kind = _BY_TYPE.get(base)
        if kind is not None and kind.subclasses:
            return kind
    return None


class Spec:
    """The fields of one description, read with checks (a ``rebuild`` function's argument).

    :param fields: the description (a JSON object read from the file)
    :param policy_aliases: alias -> policy class of the loading algorithm (the only policy classes accepted)
    :param where: where the description is (the model file and its entry), for error messages
    """

    def __init__(self, fields: Mapping[str, Any], policy_aliases: Mapping[str, type], where: str) -> None:
        self.fields = fields
        self.policy_aliases = policy_aliases
        self.where = where

    def get(self, name: str) -> Any:
        """The field ``name`` as it is (None when missing)."""
        return self.fields.get(name)

    def field(self, name: str, types: type | tuple[type, ...]) -> Any:
        """The field ``name``, which must be of ``types`` (a bool only where ``types`` names bool)."""
        value = self.fields.get(name)
        allowed = types if isinstance(types, tuple) else (types,)
        if not isinstance(value, allowed) or (isinstance(value, bool) and bool not in allowed):
            raise ValueError(f"{self.where}: field {name!r} must be {types}, got {value!r:.80}")
        return value

    def string(self, name: str) -> str:
        """The field ``name``, a string."""
        return self.field(name, str)

    def integer(self, name: str) -> int:
        """The field ``name``, an integer (not a bool)."""
        return self.field(name, int)

    def number(self, name: str) -> float:
        """The field ``name``, a number (not a bool), as a float."""
        value = self.field(name, (int, float))
        if isinstance(value, bool):
            raise ValueError(f"{self.where}: field {name!r} must be a number, got {value!r}")
        return float(value)

    def float_array(self, name: str) -> np.ndarray:
        """The field ``name``, a (nested) list, as a float64 array."""
        return np.asarray(self.field(name, list), dtype=np.float64)

    def part(self, spec: Any, suffix: str) -> Any:
        """The object a nested description stands for (:func:`rebuild`), located at ``where + suffix``."""
        return rebuild(spec, self.policy_aliases, f"{self.where}{suffix}")

    def nested(self, name: str) -> Any:
        """The object the nested description in field ``name`` stands for."""
        return self.part(self.fields.get(name), f".{name}")


def _json(value: Any) -> bool:
    try:
        json.dumps(value)
    except (TypeError, ValueError, OverflowError):
        return False
    return True


def _plain(value: Any) -> bool:
    """Whether ``value`` is a JSON value built of dicts with string keys, lists and scalars only."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return True
    if isinstance(value, list):
        return all(_plain(v) for v in value)
    if isinstance(value, dict):
        return all(isinstance(k, str) and _plain(v) for k, v in value.items())
    return False


def activation_classes() -> dict[str, type]:
    """torch's activation classes by name (``"Tanh"`` -> ``nn.Tanh``)."""
    return {
        name: obj
        for name, obj in vars(nn.modules.activation).items()
        if isinstance(obj, type) and issubclass(obj, nn.Module) and obj is not nn.Module
    }


def optimizer_classes() -> dict[str, type]:
    """torch's optimiser classes by name (``"Adam"`` -> ``th.optim.Adam``)."""
    return {
        name: obj
        for name, obj in vars(th.optim).items()
        if isinstance(obj, type) and issubclass(obj, th.optim.Optimizer) and obj is not th.optim.Optimizer
    }


class _Describer:
    """:func:`describe` with the policy aliases of one algorithm (passed on to the parts)."""

    def __init__(self, policy_aliases: Mapping[str, type] | None) -> None:
        self.policy_aliases = dict(policy_aliases or {})

    def __call__(self, value: Any) -> dict[str, Any] | None:
        if value is None or isinstance(value, (bool, int, str)) or (isinstance(value, float) and _json(value)):
            return {"kind": "json", "value": value}
        if isinstance(value, type):
            return self._describe_class(value)
        kind = _kind_of(type(value))
        if kind is None or kind.describe is None:
            return None
        fields = kind.describe(value, self)
        return None if fields is None else {"kind": kind.name, **fields}

    def _describe_class(self, value: type) -> dict[str, Any] | None:
        for alias, policy_class in self.policy_aliases.items():
            if value is policy_class:
                return {"kind": "policy_class", "alias": alias}
        for kind, table in (("activation", activation_classes()), ("optimizer", optimizer_classes())):
            if table.get(value.__name__) is value:
                return {"kind": kind, "name": value.__name__}
        return None


def describe(value: Any, policy_aliases: Mapping[str, type] | None = None) -> dict[str, Any] | None:
    """A plain-JSON description of ``value`` that :func:`rebuild` turns back into an equal object, or None.

    :param value: the object
    :param policy_aliases: alias -> policy class of the algorithm
    :return: the description, or None when ``value`` (or a part of it) has none
    """
    return _Describer(policy_aliases)(value)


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


def rebuild(spec: Any, policy_aliases: Mapping[str, type], where: str) -> Any:
    """The object a description of :func:`describe` stands for, checked field by field (no code is run).

    :param spec: the description
    :param policy_aliases: alias -> policy class of the loading algorithm
    :param where: the key it belongs to (for error messages)
    :return: the object
    :raises ValueError: a malformed description, or one of a kind that no module registered
    """
    if not isinstance(spec, dict) or not isinstance(spec.get("kind"), str):
        raise ValueError(f"{where}: malformed description {spec!r:.80}")
    kind = _KINDS.get(spec["kind"])
    if kind is None:
        raise ValueError(
            f"{where}: unknown description kind {spec['kind']!r}: no type registered it (known kinds: "
            f"{', '.join(sorted(_KINDS))}). A kind of an algorithm is registered when its module is imported"
        )
    return kind.rebuild(Spec(spec, policy_aliases, where))


# ------------------------------------------------------------------------------------------------ built-in kinds
def _rebuild_json(spec: Spec) -> Any:
    value = spec.get("value")
    if value is not None and not isinstance(value, (bool, int, float, str)):
        raise ValueError(f"{spec.where}: a json description holds a plain value, got {value!r:.80}")
    return value


def _describe_dict(value: dict, describe_part: Callable[[Any], dict | None]) -> dict[str, Any] | None:
    if not all(isinstance(k, str) for k in value):
        return None
    items = {k: describe_part(v) for k, v in value.items()}
    return None if any(v is None for v in items.values()) else {"items": items}


def _rebuild_dict(spec: Spec) -> dict[str, Any]:
    return {str(k): spec.part(v, f".{k}") for k, v in spec.field("items", dict).items()}


def _describe_sequence(value: list | tuple, describe_part: Callable[[Any], dict | None]) -> dict[str, Any] | None:
    parts = [describe_part(v) for v in value]
    return None if any(p is None for p in parts) else {"items": parts}


def _rebuild_parts(spec: Spec) -> list[Any]:
    return [spec.part(v, f"[{i}]") for i, v in enumerate(spec.field("items", list))]


def _dtype(spec: Spec, what: str) -> str:
    dtype = spec.string("dtype")
    if dtype not in _ARRAY_DTYPES:
        raise ValueError(f"{spec.where}: {what} dtype must be one of {sorted(_ARRAY_DTYPES)}, got {dtype!r}")
    return dtype


def _describe_ndarray(value: np.ndarray, _: Any) -> dict[str, Any] | None:
    if value.dtype.name not in _ARRAY_DTYPES:
        return None
    return {"dtype": value.dtype.name, "shape": list(value.shape), "data": value.tolist()}


def _rebuild_ndarray(spec: Spec) -> np.ndarray:
    dtype = _dtype(spec, "array")
    shape = tuple(int(d) for d in spec.field("shape", list))
    data = spec.get("data")
    if not isinstance(data, (list, int, float, bool)):
        raise ValueError(f"{spec.where}: array data must be a (nested) list of numbers")
    array = np.asarray(data, dtype=dtype)
    if array.shape != shape:
        raise ValueError(f"{spec.where}: array data of shape {array.shape}, expected {shape}")
    return array


def _describe_box(value: spaces.Box, describe_part: Callable[[Any], dict | None]) -> dict[str, Any]:
    return {"dtype": value.dtype.name, "low": describe_part(value.low), "high": describe_part(value.high)}


def _rebuild_box(spec: Spec) -> spaces.Box:
    dtype = _dtype(spec, "Box")
    low, high = spec.nested("low"), spec.nested("high")
    if not (isinstance(low, np.ndarray) and isinstance(high, np.ndarray)):
        raise ValueError(f"{spec.where}: Box bounds must be arrays")
    return spaces.Box(low=low, high=high, dtype=np.dtype(dtype))


def _describe_deque(value: collections.deque, _: Any) -> dict[str, Any] | None:
    items = list(value)
    return {"items": items, "maxlen": value.maxlen} if _json(items) else None


def _rebuild_deque(spec: Spec) -> collections.deque:
    items = spec.field("items", list)
    maxlen = spec.get("maxlen")
    if maxlen is not None and (isinstance(maxlen, bool) or not isinstance(maxlen, int) or maxlen < 0):
        raise ValueError(f"{spec.where}: deque maxlen must be None or an integer >= 0, got {maxlen!r}")
    for item in items:
        if not _plain(item):
            raise ValueError(f"{spec.where}: deque items must be plain JSON values, got {item!r:.80}")
    return collections.deque(items, maxlen=maxlen)


def _describe_generator(value: np.random.Generator, _: Any) -> dict[str, Any] | None:
    state = value.bit_generator.state
    if state.get("bit_generator") not in _BIT_GENERATORS or not _json(state):
        return None
    return {"state": state}


def _rebuild_generator(spec: Spec) -> np.random.Generator:
    state = spec.field("state", dict)
    name = state.get("bit_generator")
    if name not in _BIT_GENERATORS:
        raise ValueError(f"{spec.where}: bit generator must be one of {_BIT_GENERATORS}, got {name!r}")
    bit_generator = getattr(np.random, name)()
    try:
        bit_generator.state = state
    except (TypeError, ValueError, KeyError) as error:
        raise ValueError(f"{spec.where}: invalid {name} state ({error})") from error
    return np.random.Generator(bit_generator)


def _describe_float_schedule(value: FloatSchedule, describe_part: Callable[[Any], dict | None]) -> dict | None:
    inner = describe_part(value.value_schedule)
    return None if inner is None else {"value_schedule": inner}


def _rebuild_float_schedule(spec: Spec) -> FloatSchedule:
    inner = spec.nested("value_schedule")
    if not isinstance(inner, (ConstantSchedule, LinearSchedule)):
        raise ValueError(f"{spec.where}: a FloatSchedule wraps a ConstantSchedule or LinearSchedule")
    return FloatSchedule(inner)


def _rebuild_policy_class(spec: Spec) -> type:
    alias = spec.string("alias")
    if alias not in spec.policy_aliases:
        raise ValueError(f"{spec.where}: policy alias must be one of {sorted(spec.policy_aliases)}, got {alias!r}")
    return spec.policy_aliases[alias]


def _class_rebuilder(kind: str, table: Callable[[], dict[str, type]]) -> RebuildFn:
    def rebuild_class(spec: Spec) -> type:
        classes = table()
        name = spec.string("name")
        if name not in classes:
            raise ValueError(f"{spec.where}: unknown {kind} class {name!r}")
        return classes[name]

    return rebuild_class


# chosen by the codec itself (a JSON value, a class): no type to look up
_add("json", None, None, _rebuild_json, subclasses=False)
_add("policy_class", None, None, _rebuild_policy_class, subclasses=False)
_add("activation", None, None, _class_rebuilder("activation", activation_classes), subclasses=False)
_add("optimizer", None, None, _class_rebuilder("optimizer", optimizer_classes), subclasses=False)
# containers and numpy types: their subclasses too (an OrderedDict is saved as a dict, a namedtuple as a tuple)
register_kind("dict", dict, _describe_dict, _rebuild_dict, subclasses=True)
register_kind("list", list, _describe_sequence, _rebuild_parts, subclasses=True)
register_kind("tuple", tuple, _describe_sequence, lambda spec: tuple(_rebuild_parts(spec)), subclasses=True)
register_kind("ndarray", np.ndarray, _describe_ndarray, _rebuild_ndarray, subclasses=True)
register_kind("deque", collections.deque, _describe_deque, _rebuild_deque, subclasses=True)
register_kind("Generator", np.random.Generator, _describe_generator, _rebuild_generator, subclasses=True)
# exact types: a subclass may hold state that these fields do not
register_kind("Box", spaces.Box, _describe_box, _rebuild_box)
register_kind(
    "ConstantSchedule",
    ConstantSchedule,
    lambda schedule, _: {"val": float(schedule.val)},
    lambda spec: ConstantSchedule(spec.number("val")),
)
register_kind(
    "LinearSchedule",
    LinearSchedule,
    lambda schedule, _: {"start": schedule.start, "end": schedule.end, "end_fraction": schedule.end_fraction},
    lambda spec: LinearSchedule(spec.number("start"), spec.number("end"), spec.number("end_fraction")),
)
register_kind("FloatSchedule", FloatSchedule, _describe_float_schedule, _rebuild_float_schedule)
