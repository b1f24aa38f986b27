"""The old home of the file-safety helpers, kept as an alias: each name is re-exported from where it went.

- atomic writes (:func:`atomic_path`, :func:`atomic_write_bytes`, :func:`atomic_write_text`, :func:`zip_target`):
  :mod:`sb3_diskill.saving.atomic`;
- the plain-JSON codec of safe loading (:data:`SPEC_KEY`, :func:`describe`, :func:`describe_attributes`,
  :func:`rebuild`), now a registry in which each saveable type registers itself: :mod:`sb3_diskill.saving.codec`;
- the loading wrapper (:func:`read_model_data`, :func:`safe_custom_objects`, :class:`SafeLoading`,
  :data:`REBUILT_ON_LOAD`): :mod:`sb3_diskill.common.loading`;
- rl-zoo3 ``policy_kwargs`` parsing (:func:`eval_policy_kwargs`): :mod:`sb3_diskill.evaluate.policy_kwargs`;
- contained paths (:func:`resolve_inside`): :mod:`sb3_diskill.evaluate.paths`.

Import from those modules; nothing inside the package imports this one. The two names that went to
``sb3_diskill.evaluate`` (a higher layer than ``common``) are not re-exported, so that this alias imports nothing above
it: asking for them raises an AttributeError that names their new module.
"""

from __future__ import annotations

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
    "read_model_data",
    "rebuild",
    "safe_custom_objects",
    "zip_target",
]

#: names that moved to a higher layer: name -> the module that holds it now
_MOVED_UP = {
    "eval_policy_kwargs": "sb3_diskill.evaluate.policy_kwargs",
    "resolve_inside": "sb3_diskill.evaluate.paths",
}


def __getattr__(name: str) -> Any:
    if name in _MOVED_UP:
        raise AttributeError(f"{name} moved to {_MOVED_UP[name]}: import it from there")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
