"""The paper's settings: our rl-zoo3 hyperparameter files (``sb3_diskill/hyperparams/<algo>.yml``), read from Python.

Each YAML (one per algorithm, keys = env ids, values from the paper's tables) ships inside the package, in
:data:`HYPERPARAMS_DIR`, so that it is found the same way from an editable install and from a wheel.
``BlackBoxAlgorithm.from_paper`` builds a model from a task's entry (:func:`paper_hyperparams`), and a model built
directly on a task of the YAML warns (:class:`PaperSettingsWarning`) where its class defaults differ from the entry,
unless its settings were chosen on purpose (:func:`chosen_settings`: ``from_paper``, rl-zoo3's YAML). The rl-zoo3
side (registration, command lines) is :mod:`sb3_diskill.zoo`, which re-exports these names.
"""

from __future__ import annotations

import copy
import functools
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path
from typing import Any

import yaml

__all__ = [
    "HYPERPARAMS_DIR",
    "PaperSettingsWarning",
    "chosen_settings",
    "hyperparams_path",
    "load_hyperparams",
    "paper_entry",
    "paper_hyperparams",
    "settings_chosen",
]

#: Folder of the YAML hyperparameter files, one per algorithm (``<algo>.yml``).
HYPERPARAMS_DIR = Path(__file__).resolve().parents[1] / "hyperparams"

#: rl-zoo3 keys that its ``train`` consumes itself (envs, wrappers, callbacks): none in our black-box YAMLs
_ZOO_ONLY_KEYS = frozenset(
    ("n_envs", "normalize", "normalize_kwargs", "env_wrapper", "vec_env_wrapper", "frame_stack", "callback")
    + ("monitor_kwargs", "env_kwargs")
)
#: the keys rl-zoo3 turns into schedules (``ExperimentManager._preprocess_schedules``)
_SCHEDULE_KEYS = frozenset(("learning_rate", "clip_range", "clip_range_vf", "delta_std"))

#: set while a model's settings are chosen on purpose (:func:`chosen_settings`)
_CHOSEN: ContextVar[bool] = ContextVar("sb3_diskill_chosen_settings", default=False)


class PaperSettingsWarning(UserWarning):
    """A model built directly on a task of our YAML runs class defaults that differ from that task's entry."""


@contextmanager
def chosen_settings() -> Iterator[None]:
    """Models constructed inside this block have their settings chosen on purpose: no :class:`PaperSettingsWarning`.

    ``from_paper`` constructs inside it (the entry's settings by design), and so does rl-zoo3's
    ``ExperimentManager`` once :func:`sb3_diskill.zoo.register_algorithms` ran (its YAML, ``-params`` and Optuna
    samplers choose the settings). The flag is a context variable: other threads and tasks are not affected.
    """
    token = _CHOSEN.set(True)
    try:
        yield
    finally:
        _CHOSEN.reset(token)


def settings_chosen() -> bool:
    """Whether the caller is inside :func:`chosen_settings`."""
    return _CHOSEN.get()


def hyperparams_path(algo: str) -> Path:
    """Our YAML file of an algorithm (it may not exist, e.g. for rl-zoo3's ``sac``).

    :param algo: rl-zoo3 algorithm name
    :return: ``HYPERPARAMS_DIR / f"{algo}.yml"``
    """
    return HYPERPARAMS_DIR / f"{algo}.yml"


def load_hyperparams(algo: str) -> dict[str, dict[str, Any]]:
    """Read our YAML file of an algorithm (:func:`hyperparams_path`), as rl-zoo3's ``train`` reads it.

    Each entry holds the constructor arguments of the task (values from the paper's tables; the comment above
    the entry names its table), ``policy`` and rl-zoo3's ``n_timesteps`` (episodes, for our algorithms). To
    build a model with an entry's settings, use the algorithm's ``from_paper`` (e.g.
    ``DiSkilL.from_paper("diskill/TableTennis-v0")``, :func:`paper_hyperparams`).

    :param algo: rl-zoo3 algorithm name (``"diskill"``, ``"lindiskill"``, ``"bbrl"``, ``"svsl"``, ``"ppo"``)
    :return: env id (or ``"default"``) -> hyperparameters (a fresh dict: the caller may change it)
    :raises FileNotFoundError: when the package has no YAML for ``algo``
    """
    with open(hyperparams_path(algo)) as file:
        return yaml.safe_load(file)


@functools.cache
def _cached_hyperparams(path: Path) -> dict[str, dict[str, Any]]:
    """:func:`load_hyperparams` read once per file (the construction-time check runs on every model); do not
    change the result."""
    with open(path) as file:
        return yaml.safe_load(file)


def paper_entry(algo: str, env_id: str) -> dict[str, Any] | None:
    """The YAML entry of ``env_id`` for ``algo`` (read once; do not change it), None when there is none.

    :param algo: rl-zoo3 algorithm name
    :param env_id: env id (``"default"`` is no task: None)
    """
    path = hyperparams_path(algo)
    if env_id == "default" or not path.is_file():
        return None
    return _cached_hyperparams(path).get(env_id)


def paper_hyperparams(algo: str, env_id: str) -> tuple[dict[str, Any], int | None]:
    """The constructor arguments of ``env_id``'s entry in our YAML of ``algo``, preprocessed as rl-zoo3's
    ``train`` does (``policy`` included; schedule strings such as ``"lin_3e-4"`` and ``policy_kwargs``
    strings converted by rl-zoo3's own code), and its ``n_timesteps``.

    :param algo: rl-zoo3 algorithm name
    :param env_id: a task id with an entry (not ``"default"``, which is no paper setting)
    :return: (keyword arguments of the algorithm's constructor, ``n_timesteps`` or None when the entry has none)
    :raises ValueError: when the YAML has no entry for ``env_id`` (naming the ids that have one), or the entry
        holds rl-zoo3 keys that are no constructor arguments of a black-box algorithm
    """
    entry = paper_entry(algo, env_id)
    if entry is None:
        tasks = [
            key
            for key in (_cached_hyperparams(hyperparams_path(algo)) if hyperparams_path(algo).is_file() else {})
            if key != "default"
        ]
        raise ValueError(
            f"{hyperparams_path(algo).name} has no entry for {env_id!r}: the paper's settings for --algo {algo} are "
            f"known for {', '.join(tasks) or 'no task'}"
        )
    kwargs = copy.deepcopy(entry)
    n_timesteps = kwargs.pop("n_timesteps", None)
    unsupported = sorted(set(kwargs) & _ZOO_ONLY_KEYS)
    if unsupported:
        raise ValueError(
            f"{algo} on {env_id}: the entry's {unsupported} are rl-zoo3 settings, no constructor arguments"
        )
    schedules = {key: value for key, value in kwargs.items() if isinstance(value, str) and key in _SCHEDULE_KEYS}
    if schedules or isinstance(kwargs.get("policy_kwargs"), str):
        import rl_zoo3.exp_manager  # heavy (~1.4 s: optuna, scipy), patches gymnasium's TimeLimit: only if needed

        kwargs.update(rl_zoo3.exp_manager.ExperimentManager._preprocess_schedules(schedules))
        if isinstance(kwargs.get("policy_kwargs"), str):  # rl-zoo3 evaluates it in its module (nn, th, ...)
            kwargs["policy_kwargs"] = eval(kwargs["policy_kwargs"], vars(rl_zoo3.exp_manager))  # noqa: S307
    return kwargs, None if n_timesteps is None else int(n_timesteps)
