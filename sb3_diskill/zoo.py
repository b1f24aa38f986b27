"""Our algorithms inside the RL Baselines3 Zoo (rl-zoo3): registration, hyperparameter files, CLI defaults.

rl-zoo3 looks algorithms up by name in one dict, ``rl_zoo3.ALGOS`` (the same object as
``rl_zoo3.utils.ALGOS``, imported by its ``train``, ``enjoy`` and ``exp_manager`` modules); its docs
(guide "Stable Baselines Jax (SBX)") add algorithms by writing into that dict before calling
``rl_zoo3.train.train()``. :func:`register_algorithms` does that for

- ``diskill``: :class:`~sb3_diskill.diskill.DiSkilL` (policy ``"MPPolicy"``),
- ``lindiskill``: the same class; its YAML entries select ``policy: LinearMPPolicy`` (LinDi-SkilL),
- ``bbrl``: :class:`~sb3_diskill.bbrl.BBRL`,
- ``svsl``: ``sb3_diskill.svsl.svsl.SVSL``, by import path: when it cannot be imported the name is
  still registered (the launcher keeps working for the others) and using it raises an ``ImportError``
  that says what is missing.

The hyperparameters (one YAML per algorithm, keys = env ids, values from the paper's tables) ship
inside the package, in :data:`HYPERPARAMS_DIR` (``sb3_diskill/hyperparams/``), so that they are found
the same way from an editable install and from a wheel; reading them (:func:`load_hyperparams`,
:func:`paper_hyperparams`, ...) is :mod:`sb3_diskill.common.paper_settings`, re-exported here.
:func:`zoo_argv` adds our defaults to a command line (``--conf-file`` = our YAML, ``--gym-packages
sb3_diskill_envs``, ...) without touching anything the user wrote; ``python -m sb3_diskill.train`` and
``python -m sb3_diskill.enjoy`` are then rl-zoo3's own ``train()`` and ``enjoy()``.

The Optuna search (``-optimize``) has samplers for our algorithms (:mod:`sb3_diskill.hyperparams_opt`), which
:func:`register_algorithms` adds to rl-zoo3's ``HYPERPARAMS_SAMPLER`` the same way.

Without ``-f/--folder``, ``enjoy`` and ``record_video`` load the latest run in rl-zoo3's ``logs`` as usual and,
when ``logs`` has no run of that algorithm on that task, the shipped model in the repository's ``trained/``
(:func:`model_folder`, :func:`shipped_models_dirs`).

The black-box algorithms count *episodes*: ``n_timesteps``, ``-n``, ``--eval-freq`` and
``--save-freq`` are numbers of episodes for them (one black-box ``step`` is one episode).
"""

from __future__ import annotations

import argparse
import functools
import importlib
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym

from sb3_diskill.common.paper_settings import (
    HYPERPARAMS_DIR,
    PaperSettingsWarning,
    chosen_settings,
    hyperparams_path,
    load_hyperparams,
    paper_entry,
    paper_hyperparams,
)

__all__ = [
    "ABLATIONS",
    "REPLANNING",
    "SAMPLE_REUSE",
    "VARIANTS",
    "ALGORITHMS",
    "BLACK_BOX_ALGORITHMS",
    "ENV_PACKAGE",
    "HYPERPARAMS_DIR",
    "LazyAlgorithm",
    "ModelNotFoundError",
    "PaperSettingsWarning",
    "folder_given",
    "hyperparams_path",
    "is_shipped",
    "load_hyperparams",
    "model_folder",
    "paper_entry",
    "paper_hyperparams",
    "register_algorithms",
    "run_folder",
    "shipped_model_path",
    "shipped_models_dirs",
    "zoo_argv",
]

#: rl-zoo3 name -> ``module:Class`` of our algorithms.
ALGORITHMS: dict[str, str] = {
    "diskill": "sb3_diskill.diskill:DiSkilL",
    "lindiskill": "sb3_diskill.diskill:DiSkilL",  # LinDi-SkilL = DiSkilL with policy "LinearMPPolicy" (its YAML)
    "bbrl": "sb3_diskill.bbrl:BBRL",
    "svsl": "sb3_diskill.svsl.svsl:SVSL",
}
#: Our algorithms: black-box (contextual episodic) learners whose time unit is the episode.
BLACK_BOX_ALGORITHMS = frozenset(ALGORITHMS)

#: The package that registers the ``diskill/`` env ids on import (rl-zoo3's ``--gym-packages``).
ENV_PACKAGE = "sb3_diskill_envs"
#: The env-id namespace of our tasks.
ENV_NAMESPACE = "diskill/"

#: The paper's ACL ablations on TT (section "ACL Benefits"): rl-zoo3 overrides (``-params``) of the
#: ``diskill/TableTennis-v0`` entry of ``diskill.yml``. Di-SkilL itself keeps the curriculum and beta = 4.
ABLATIONS: dict[str, dict[str, Any]] = {
    # log pi~(o|c) = 0 in Eq. 8 and beta = 2000; 50 samples per expert, like Di-SkilL
    "diskill_v2": {"curriculum": False, "beta": 2000},
    # the same with 260 samples per expert and iteration
    "diskill_v3": {"curriculum": False, "beta": 2000, "samples_per_expert": 260},
}

#: Sample reuse (issue 37; ``sb3_diskill/moe/sample_reuse.py``): the algorithm's own entry with these settings on
#: top. M = 2 kept iterations, fixed before the evidence runs: with the trust regions bounding each iteration's KL
#: step, samples of the last two iterations come from policies at most two steps from pi_old, so their truncated
#: weights stay informative, while older ones would mostly be truncated. c_max = 1: a kept sample never weighs
#: more than a fresh one (V-trace's rho-bar = 1).
SAMPLE_REUSE: dict[str, dict[str, Any]] = {
    "diskill_reuse": {"reuse_iterations": 2, "reuse_weight_clip": 1.0},
    "bbrl_reuse": {"reuse_iterations": 2, "reuse_weight_clip": 1.0},
}
#: Replanning (issue 38; ``sb3_diskill/moe/replanning.py``, docs/REPLANNING.md): the algorithm's own entry on the
#: task with a replan schedule, ``env_kwargs`` merged into the entry's (its other env keyword arguments kept). Four
#: plans evenly spaced over the task's horizon (``ReplanSchedule.evenly``): every 50 control steps on the 5LR's 200,
#: every 25 on BPO's 100, so the first replanning point is each goal-switch task's switch (5LR-GS step 50, BPO-GS
#: step 25) and a plan sees the switched goal as soon as it is in effect.
REPLANNING: dict[str, dict[str, Any]] = {
    "diskill_replan": {"env_kwargs": {"replan": {"plans": 4}}},
    "bbrl_replan": {"env_kwargs": {"replan": {"plans": 4}}},
}
#: Every named variant of an algorithm's YAML entry: the TT ablations, the sample-reuse and the replanning variants.
VARIANTS: dict[str, dict[str, Any]] = {**ABLATIONS, **SAMPLE_REUSE, **REPLANNING}


class LazyAlgorithm:
    """An algorithm class given by import path, imported when first used.

    It stands in for the class in ``rl_zoo3.ALGOS``: calling it constructs the algorithm, and every
    attribute (``load``, ``__name__``, ...) is the class's.

    :param name: the rl-zoo3 name (for error messages)
    :param path: ``"module:Class"``
    """

    def __init__(self, name: str, path: str) -> None:
        self.name = name
        self.path = path

    def resolve(self) -> type:
        """Import the class.

        :return: the algorithm class
        :raises ImportError: when the module or the class is missing
        """
        module_name, _, class_name = self.path.partition(":")
        try:
            return getattr(importlib.import_module(module_name), class_name)
        except (ImportError, AttributeError) as error:
            raise ImportError(
                f"--algo {self.name} needs {module_name}.{class_name}, which cannot be imported: {error}"
            ) from error

    @property
    def __name__(self) -> str:  # rl-zoo3's push_to_hub reads ALGOS[algo].__name__
        return self.resolve().__name__

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        return self.resolve()(*args, **kwargs)

    def __getattr__(self, attribute: str) -> Any:
        if attribute.startswith("__"):
            raise AttributeError(attribute)
        return getattr(self.resolve(), attribute)

    def __repr__(self) -> str:
        return f"LazyAlgorithm({self.name!r}, {self.path!r})"


def register_algorithms() -> dict[str, Any]:
    """Add our algorithms to rl-zoo3's algorithm table (``rl_zoo3.ALGOS``) and register our env ids.

    Idempotent. Importable algorithms are registered as their classes, the others (e.g. ``svsl`` while
    ``sb3_diskill.svsl`` cannot be imported) as a :class:`LazyAlgorithm`. Their Optuna samplers (``-optimize``)
    are registered as well (:func:`sb3_diskill.hyperparams_opt.register_samplers`), and rl-zoo3's
    ``ExperimentManager`` builds our models with :func:`~sb3_diskill.common.paper_settings.chosen_settings` (its
    settings are chosen on purpose: no :class:`PaperSettingsWarning`).

    :return: rl-zoo3's (updated) algorithm table
    """
    import rl_zoo3.utils  # rl_zoo3 patches gymnasium's TimeLimit on import; the evaluate CLI imports this module

    from sb3_diskill.hyperparams_opt import register_samplers  # imports optuna and rl_zoo3 (see above)

    importlib.import_module(ENV_PACKAGE)
    # the one dict that train, enjoy and exp_manager read (typed with classes: it gets LazyAlgorithm stand-ins too)
    algos: dict[str, Any] = rl_zoo3.utils.ALGOS
    for name, path in ALGORITHMS.items():
        lazy = LazyAlgorithm(name, path)
        try:
            algos[name] = lazy.resolve()
        except ImportError:
            algos[name] = lazy
    register_samplers()
    _build_with_chosen_settings()
    return algos


#: the methods of rl-zoo3's ``ExperimentManager`` that construct a model from its settings (train, ``-optimize``)
_CONSTRUCTING_METHODS = ("setup_experiment", "objective")


def _build_with_chosen_settings() -> None:
    """Make rl-zoo3's ``ExperimentManager`` construct models inside
    :func:`~sb3_diskill.common.paper_settings.chosen_settings`: its YAML, ``-params`` and Optuna samplers choose the
    settings on purpose, so our models warn of no difference to the paper's entry (:class:`PaperSettingsWarning`).

    Idempotent: each method is wrapped once (marked by ``_sb3_diskill_chosen_settings``).
    """
    from rl_zoo3.exp_manager import ExperimentManager  # rl_zoo3 patches gymnasium's TimeLimit on import

    for name in _CONSTRUCTING_METHODS:
        method = getattr(ExperimentManager, name)
        if getattr(method, "_sb3_diskill_chosen_settings", False):
            continue

        @functools.wraps(method)
        def constructing(self: Any, *args: Any, _method: Callable[..., Any] = method, **kwargs: Any) -> Any:
            with chosen_settings():
                return _method(self, *args, **kwargs)

        constructing._sb3_diskill_chosen_settings = True  # type: ignore[attr-defined]
        setattr(ExperimentManager, name, constructing)


def _uses_our_config(algo: str, env_id: str) -> bool:
    path = hyperparams_path(algo)
    if not path.is_file():
        return False
    if algo in BLACK_BOX_ALGORITHMS or env_id.startswith(ENV_NAMESPACE):
        return True
    return env_id in load_hyperparams(algo)


def warn_missing_entry(algo: str, env_id: str) -> bool:
    """Print a loud warning when our YAML of ``algo`` has no entry for ``env_id`` (rl-zoo3 then uses ``default``).

    :param algo: rl-zoo3 algorithm name
    :param env_id: env id
    :return: True when the warning was printed
    """
    table = load_hyperparams(algo) if hyperparams_path(algo).is_file() else {}
    if env_id in table:
        return False
    tasks = ", ".join(key for key in table if key != "default")
    fallback = "its 'default' entry (not the paper's settings for this task)" if "default" in table else "nothing"
    print(
        f"\n{'!' * 100}\nWARNING: {hyperparams_path(algo)} has no entry for {env_id}: rl-zoo3 uses {fallback}.\n"
        f"Entries for --algo {algo}: {tasks}. Give your own settings with -params or --conf-file.\n"
        f"{'!' * 100}\n",
        file=sys.stderr,
        flush=True,
    )
    return True


def _env_class(env_id: str) -> Any:
    """The class (or creator) a registered id makes, None for an unknown id (rl-zoo3 reports those itself)."""
    importlib.import_module(ENV_PACKAGE)
    if env_id not in gym.registry:
        return None
    entry_point = gym.registry[env_id].entry_point
    return gym.envs.registration.load_env_creator(entry_point) if isinstance(entry_point, str) else entry_point


def _renders_for_humans(env_id: str) -> bool:
    """Whether a registered env offers ``render_mode="human"`` (rl-zoo3's enjoy renders with it by default)."""
    env_class = _env_class(env_id)
    if env_class is None:
        return True  # not ours to decide
    return "human" in getattr(env_class, "metadata", {}).get("render_modes", [])


def batches_envs(argv: Sequence[str]) -> bool:
    """Whether ``sb3_diskill.train`` steps the training envs with :class:`BatchedStepVecEnv`.

    It does for a step-based task (an env class with ``step_batch``: ``diskill/Reacher5LStep-v0``,
    ``diskill/BoxPushingObstacleStep-v0``) unless ``--vec-env`` is given: ``--vec-env dummy`` keeps rl-zoo3's
    ``DummyVecEnv`` (the same numbers, bit for bit, about 1.5-1.8 times slower), ``subproc`` its
    ``SubprocVecEnv``.

    :param argv: rl-zoo3 train's arguments
    """
    parser = argparse.ArgumentParser(add_help=False, exit_on_error=False)
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("--vec-env", default=None)
    try:
        known, _ = parser.parse_known_args(list(argv))
    except (argparse.ArgumentError, SystemExit):
        return False  # malformed: rl-zoo3's own parser reports it
    return known.vec_env is None and hasattr(_env_class(known.env), "step_batch")


def shipped_models_dirs() -> list[Path]:
    """Where the shipped trained models (rl-zoo3's layout: ``<algo>/<env name>_1/<env name>.zip``) may be, in order.

    The repository's ``trained/`` beside the package (a clone, an editable install), then ``trained/`` under the
    working directory (a clone whose package was installed from a wheel). A wheel alone ships no models.

    :return: the candidate folders (absolute, existing or not, without duplicates)
    """
    return list(dict.fromkeys((Path(__file__).resolve().parents[1] / "trained", Path("trained").resolve())))


class ModelNotFoundError(FileNotFoundError):
    """No trained model of an (algorithm, task) in ``logs`` nor among the shipped models."""


def _display(path: str | Path) -> str:
    """``path`` relative to the working directory when it is below it, else absolute (for messages)."""
    path = Path(path).resolve()
    return str(path.relative_to(Path.cwd())) if path.is_relative_to(Path.cwd()) else str(path)


def run_folder(folder: str | Path, algo: str, env_name: str, exp_id: int = 0) -> Path | None:
    """The run of ``folder`` that rl-zoo3's ``get_model_path`` would load (its paths, without its checks or prints).

    :param folder: rl-zoo3's ``-f/--folder``
    :param algo: rl-zoo3 algorithm name
    :param env_name: rl-zoo3's env name (``/`` replaced by ``-``: ``huggingface_sb3.EnvironmentName``)
    :param exp_id: ``--exp-id``: 0 the latest ``<env name>_<n>`` run, -1 the model directly in ``<folder>/<algo>``
    :return: ``<folder>/<algo>/<env name>_<n>`` when it exists, or ``<folder>/<algo>`` when it holds
        ``<env name>.zip`` and no numbered run (rl-zoo3's ``--exp-id -1`` layout); None otherwise
    """
    from rl_zoo3.utils import get_latest_run_id  # rl_zoo3 patches gymnasium's TimeLimit on import

    if exp_id == 0:
        exp_id = get_latest_run_id(os.path.join(folder, algo), env_name)
    if exp_id > 0:
        run = Path(folder, algo, f"{env_name}_{exp_id}")
        return run if run.is_dir() else None
    return Path(folder, algo) if Path(folder, algo, f"{env_name}.zip").is_file() else None


def is_shipped(folder: str | Path) -> bool:
    """Whether ``folder`` is (or is inside) one of :func:`shipped_models_dirs`: nothing must be written there.

    :param folder: a path
    """
    folder = Path(folder).resolve()
    return any(folder.is_relative_to(shipped) for shipped in shipped_models_dirs())


def model_folder(algo: str, env_id: str, exp_id: int = 0, default: str = "logs", script: str = "enjoy") -> str:
    """rl-zoo3's ``-f/--folder`` for a command that gave none: ``default`` when it has a run of ``algo`` on
    ``env_id``, else the first of :func:`shipped_models_dirs` that has one (with a one-line notice on stderr).

    :param algo: rl-zoo3 algorithm name
    :param env_id: env id (``diskill/TableTennis-v0``) or rl-zoo3's ``EnvironmentName`` of it
    :param exp_id: ``--exp-id`` (0: the latest run)
    :param default: the folder rl-zoo3 would use (ours: ``logs``)
    :param script: the command's name, for the messages
    :return: the folder to give rl-zoo3
    :raises ModelNotFoundError: when no folder has a run, naming the folders searched
    """
    from huggingface_sb3 import EnvironmentName  # heavy (~0.25 s): the evaluate CLI imports this module

    env_name = env_id if isinstance(env_id, EnvironmentName) else EnvironmentName(env_id)
    if run_folder(default, algo, env_name, exp_id) is not None:
        return default
    shipped_dirs = shipped_models_dirs()
    for folder in shipped_dirs:
        run = run_folder(folder, algo, env_name, exp_id)
        if run is not None:
            print(
                f"{script}: no run of {algo} on {env_name.gym_id} in {default}/{algo}/: using the shipped model "
                f"{_display(run)}/ (-f sets the folder)",
                file=sys.stderr,
                flush=True,
            )
            return str(folder)
    run_name = f"{env_name}_<n>" if exp_id == 0 else f"{env_name}_{exp_id}" if exp_id > 0 else f"{env_name}.zip"
    searched = []
    for index, folder in enumerate(shipped_dirs):
        if folder.is_dir():
            searched.append(f"{folder / algo}/")
        else:  # the first candidate is the repository's: missing when the package was installed without it
            why = ": sb3_diskill is installed without its repository" if index == 0 else ""
            searched.append(f"{folder / algo}/ (no {folder}/{why})")
    shipped = sorted({p.name for d in shipped_dirs if (d / algo).is_dir() for p in (d / algo).iterdir()})
    raise ModelNotFoundError(
        f"{script}: no trained model of {algo} on {env_name.gym_id} (run folder {run_name}); looked in "
        f"{_display(default)}/{algo}/ (rl-zoo3's -f {default}) and the shipped models in {' and '.join(searched)}. "
        f"Shipped runs of {algo}: {', '.join(shipped) or 'none'}. Train one (python -m sb3_diskill.train --algo "
        f"{algo} --env {env_name.gym_id}) or give -f FOLDER [--exp-id N]."
    )


def shipped_model_path(get_model_path: Callable[..., tuple[str, str, str]], script: str = "enjoy") -> Callable:
    """rl-zoo3's ``get_model_path`` with its ``folder`` chosen by :func:`model_folder` (for a command without ``-f``).

    :param get_model_path: ``rl_zoo3.utils.get_model_path``
    :param script: the command's name, for the messages
    :return: a function with ``get_model_path``'s signature and results
    """

    def find(exp_id: int, folder: str, algo: str, env_name: Any, *args: Any, **kwargs: Any) -> tuple[str, str, str]:
        folder = model_folder(algo, env_name, exp_id, folder, script)
        return get_model_path(exp_id, folder, algo, env_name, *args, **kwargs)

    return find


def folder_given(argv: Sequence[str]) -> bool:
    """Whether an enjoy/record_video command line sets ``-f/--folder`` (then it is used as it is).

    :param argv: the arguments (without the program name)
    :return: True when it does, or when it cannot be parsed (rl-zoo3's own parser then reports it)
    """
    parser = argparse.ArgumentParser(add_help=False, exit_on_error=False)
    parser.add_argument("-f", "--folder", default=None)
    try:
        known, _ = parser.parse_known_args(list(argv))
    except (argparse.ArgumentError, SystemExit):
        return True
    return known.folder is not None


def zoo_argv(argv: Sequence[str], script: str = "train") -> list[str]:
    """rl-zoo3 command-line arguments with our defaults added where the user gave none.

    - ``train``: ``--conf-file <HYPERPARAMS_DIR>/<algo>.yml`` for our algorithms, and for rl-zoo3's
      (e.g. ``ppo``) on ``diskill/`` envs or on env ids that our YAML lists (elsewhere rl-zoo3's own
      files stay in charge: ``--algo ppo --env CartPole-v1`` is untouched);
      ``--gym-packages sb3_diskill_envs``; ``--device cpu`` for our algorithms (small float64
      networks: the CPU is the fast place; ``--device cuda`` still works).
    - ``enjoy``: ``--gym-packages sb3_diskill_envs``; ``--folder logs`` (rl-zoo3's default,
      ``rl-trained-agents``, would try to download our agents from the Hugging Face hub);
      ``--no-render`` for envs without a ``"human"`` render mode (ours render ``rgb_array`` only:
      rl-zoo3's ``record_video`` uses that); ``--device cpu`` for our algorithms.

    :param argv: the arguments (without the program name)
    :param script: ``"train"`` or ``"enjoy"``
    :return: the arguments with the defaults appended
    """
    if script not in ("train", "enjoy"):
        raise ValueError(f"script must be 'train' or 'enjoy', got {script!r}")
    argv = list(argv)
    if "-h" in argv or "--help" in argv:
        return argv
    # The options rl-zoo3 defines that we look at (same spellings, so abbreviations match the same way).
    parser = argparse.ArgumentParser(add_help=False, exit_on_error=False)
    parser.add_argument("--algo", default="ppo")
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("--gym-packages", nargs="+", default=None)
    parser.add_argument("--device", default=None)
    if script == "train":
        parser.add_argument("-conf", "--conf-file", default=None)
    else:
        parser.add_argument("-f", "--folder", default=None)
    try:
        known, _ = parser.parse_known_args(argv)
    except (argparse.ArgumentError, SystemExit):
        return argv  # malformed: rl-zoo3's own parser reports it
    ours = known.algo in BLACK_BOX_ALGORITHMS
    extra: list[str] = []
    if script == "train" and known.conf_file is None and _uses_our_config(known.algo, known.env):
        extra += ["--conf-file", str(hyperparams_path(known.algo))]
        warn_missing_entry(known.algo, known.env)
    if script == "enjoy" and known.folder is None:
        extra += ["--folder", "logs"]
    if script == "enjoy" and "--no-render" not in argv and not _renders_for_humans(known.env):
        extra += ["--no-render"]
    if known.gym_packages is None:
        extra += ["--gym-packages", ENV_PACKAGE]
    if ours and known.device is None:
        extra += ["--device", "cpu"]
    return argv + extra
