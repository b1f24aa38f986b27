"""Loading model files without unpickling: the ``custom_objects`` that replace every pickled entry of a file.

``BlackBoxAlgorithm.load(..., safe=True)`` reads the file's ``data`` (:func:`read_model_data`), rebuilds every
``":serialized:"`` entry from the plain description our ``save`` wrote next to it (:func:`safe_custom_objects`,
:mod:`sb3_diskill.saving.codec`) and hands them to SB3 as ``custom_objects``, so that SB3 decodes no blob at all;
a file with a blob that cannot be rebuilt is refused, naming the key. :class:`SafeLoading` makes ``safe=True`` the
default of an algorithm class (``python -m sb3_diskill.enjoy`` puts it in rl-zoo3's algorithm table).
"""

from __future__ import annotations

import importlib
import io
import json
import pathlib
import zipfile
from collections.abc import Mapping
from typing import Any

from stable_baselines3.common.save_util import open_path

from sb3_diskill.saving.codec import SPEC_KEY, rebuild

__all__ = ["REBUILT_ON_LOAD", "SafeLoading", "read_model_data", "safe_custom_objects", "saved_class"]

#: pickled entries that SB3's ``load`` rebuilds itself (``_setup_model``): ``lr_schedule`` from ``learning_rate``
REBUILT_ON_LOAD = frozenset({"lr_schedule"})


def read_model_data(path: str | pathlib.Path | io.BufferedIOBase) -> dict[str, Any]:
    """The ``data`` JSON of an SB3 model zip, read without decoding anything in it (the stream is rewound)."""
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


def saved_class(name: Any) -> type | None:
    """The class that a file's ``_algorithm_class`` (``"module:qualname"``) names, when it is one of ours.

    Only modules of ``sb3_diskill`` are imported (nothing else a file names). Importing the algorithm's module
    also registers the description kinds of the modules it imports (e.g. SVSL's punishments).

    :param name: the ``_algorithm_class`` entry of a file's ``data``
    :return: the class, or None when ``name`` names no importable class of ``sb3_diskill``
    """
    if not isinstance(name, str):
        return None
    module_name, _, qualname = name.partition(":")
    if not module_name.startswith("sb3_diskill."):
        return None
    try:
        found = getattr(importlib.import_module(module_name), qualname)
    except (ImportError, AttributeError):
        return None
    return found if isinstance(found, type) else None


def safe_custom_objects(
    path: str | pathlib.Path | io.BufferedIOBase,
    policy_aliases: Mapping[str, type],
    custom_objects: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """``custom_objects`` for SB3's ``load`` that replace every ``":serialized:"`` entry of the file.

    Each serialized entry is taken from ``custom_objects`` when the caller gives it, else rebuilt from the file's
    plain description (:data:`~sb3_diskill.saving.codec.SPEC_KEY`, :func:`~sb3_diskill.saving.codec.rebuild`),
    else, for :data:`REBUILT_ON_LOAD`, left to the model. SB3 then unpickles nothing: its ``json_to_data`` takes
    every key of ``custom_objects`` as it is. The algorithm module the file names is imported first
    (:func:`saved_class`), so that the description kinds it registers are known.

    :param path: the model file (or an open binary stream, rewound afterwards)
    :param policy_aliases: alias -> policy class of the loading algorithm (the only policy classes accepted)
    :param custom_objects: the caller's replacements (trusted)
    :return: the caller's ``custom_objects`` plus one rebuilt object per other serialized entry
    :raises ValueError: naming the first serialized entry that has no valid description
    """
    data = read_model_data(path)
    saved_class(data.get("_algorithm_class"))  # registers its kinds; which class may load it is load's check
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
