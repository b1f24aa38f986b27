"""The task models as they were before their contact cuts, to prove that the cuts change no trajectory.

Some MJCF models skip contacts that cannot happen: ``<exclude name="nocontact_...">`` entries (MG and BPO: the
world's geoms and the Panda's links 1 and 2, out of each other's reach) and a disabled collision pass (5LR, where no
geom collides). Each XML argues why. :func:`models_without_contact_cuts` makes envs built inside it simulate the
models without those cuts (``mujoco.MjSpec`` deletes the exclusions and clears the flag; the result compiles to the
model of the files before the cuts), so that ``tests/test_contact_exclusions.py`` can require bit-identical episodes
and ``benchmarks/episodes.py --exclusions`` can time both.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from importlib import resources

import mujoco

import sb3_diskill_envs.mp.mujoco_black_box as mujoco_black_box

__all__ = [
    "CUT_PREFIX",
    "asset_path",
    "load_without_contact_cuts",
    "models_without_contact_cuts",
    "without_contact_cuts",
]

#: name prefix of the exclusions that are contact cuts
CUT_PREFIX = "nocontact_"


def without_contact_cuts(spec: mujoco.MjSpec) -> mujoco.MjSpec:
    """The model as before its contact cuts: the ``nocontact_`` exclusions deleted, the collision pass enabled.

    :param spec: a task's model (edited in place)
    :return: the same spec
    """
    for exclude in list(spec.excludes):
        if exclude.name.startswith(CUT_PREFIX):
            spec.delete(exclude)
    spec.option.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    return spec


def asset_path(file_name: str) -> str:
    """Path of a shipped MJCF file, e.g. ``"mini_golf.xml"``."""
    return str(resources.files("sb3_diskill_envs") / "assets" / file_name)


def load_without_contact_cuts(file_name: str) -> mujoco.MjModel:
    """A shipped model compiled without its contact cuts (the signature of ``mujoco_black_box.load_asset``)."""
    return without_contact_cuts(mujoco.MjSpec.from_file(asset_path(file_name))).compile()


@contextlib.contextmanager
def models_without_contact_cuts() -> Iterator[None]:
    """Envs made inside this context simulate their models without the contact cuts."""
    original = mujoco_black_box.load_asset
    mujoco_black_box.load_asset = load_without_contact_cuts
    try:
        yield
    finally:
        mujoco_black_box.load_asset = original
