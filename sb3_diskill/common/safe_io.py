"""The old home of the file-safety helpers, kept as an alias: each name is re-exported from where it went.

- atomic writes (:func:`atomic_path`, :func:`atomic_write_bytes`, :func:`atomic_write_text`, :func:`zip_target`):
  :mod:`sb3_diskill.saving.atomic`;
- the plain-JSON codec of safe loading (:data:`SPEC_KEY`, :func:`describe`, :func:`describe_attributes`,
  :func:`rebuild`), now a registry in which each saveable type registers itself: :mod:`sb3_diskill.saving.codec`;
- the loading wrapper (:func:`read_model_data`, :func:`safe_custom_objects`, :class:`SafeLoading`,
  :data:`REBUILT_ON_LOAD`): :mod:`sb3_diskill.common.loading`;
- rl-zoo3 ``policy_kwargs`` parsing (:func:`eval_policy_kwargs`): :mod:`sb3_diskill.evaluate.policy_kwargs`;
- contained paths (:func:`resolve_inside`): :mod:`sb3_diskill.evaluate.paths`.

Import from those modules; nothing inside the package imports this one. The two names of ``sb3_diskill.evaluate``
(a higher layer than ``common``) are imported when first asked for, so that importing this alias does not import
the evaluation tools.
"""

from __future__ import annotations

import importlib
from typing import Any

from sb3_diskill.common.loading import REBUILT_ON_LOAD, SafeLoading, read_model_data, safe_custom_objects
from sb3_diskill.saving.atomic import atomic_path, atomic_write_bytes, atomic_write_text, zip_target
from sb3_diskill.saving.codec import SPEC_KEY, describe, describe_attributes, rebuild

__all__ = [
    "REBUILT_ON_LOAD",
    "SPEC_KEY",
    "SafeLoading",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_text",
    "describe",
    "describe_attributes",
    "eval_policy_kwargs",  # noqa: F822  (given by __getattr__)
    "read_model_data",
    "rebuild",
    "resolve_inside",  # noqa: F822  (given by __getattr__)
    "safe_custom_objects",
    "zip_target",
]

#: names of a higher layer: name -> the module that holds it (imported on first use, PEP 562)
_MOVED_UP = {
    "eval_policy_kwargs": "sb3_diskill.evaluate.policy_kwargs",
    "resolve_inside": "sb3_diskill.evaluate.paths",
}


def __getattr__(name: str) -> Any:
    if name in _MOVED_UP:
        return getattr(importlib.import_module(_MOVED_UP[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_MOVED_UP))
