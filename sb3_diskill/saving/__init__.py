"""Saving, the package's bottom layer (it imports no other part of ``sb3_diskill``).

- :mod:`sb3_diskill.saving.atomic`: atomic writes (a file is whole or absent, even when its process is killed).
- :mod:`sb3_diskill.saving.codec`: plain-JSON descriptions of saved objects, in which each saveable type registers
  itself (:func:`~sb3_diskill.saving.codec.register_kind`), so that a model file loads without unpickling.
"""

from sb3_diskill.saving.atomic import atomic_path, atomic_write_bytes, atomic_write_text, zip_target
from sb3_diskill.saving.codec import (
    SPEC_KEY,
    Spec,
    describe,
    describe_attributes,
    rebuild,
    register_kind,
    registered_kinds,
)

__all__ = [
    "SPEC_KEY",
    "Spec",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_text",
    "describe",
    "describe_attributes",
    "rebuild",
    "register_kind",
    "registered_kinds",
    "zip_target",
]
