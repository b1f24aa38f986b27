"""``python -m sb3_diskill.enjoy``: rl-zoo3's ``enjoy`` (run a trained agent) with our algorithms added.

It is ``rl_zoo3.enjoy.enjoy()`` itself, after :func:`sb3_diskill.zoo.register_algorithms` and with
our defaults (:func:`sb3_diskill.zoo.zoo_argv`: ``--folder logs``, ``--gym-packages
sb3_diskill_envs``, ``--device cpu`` for our algorithms)::

    python -m sb3_diskill.enjoy --algo diskill --env diskill/TableTennis-v0 --no-render -n 100

loads the latest ``logs/diskill/diskill-TableTennis-v0_<n>/diskill-TableTennis-v0.zip`` (``--exp-id``,
``--load-best``, ``--load-checkpoint`` as in rl-zoo3) and runs it; for our black-box algorithms one
step is one episode, so ``-n`` is the number of episodes. Without ``-f`` and without such a run in ``logs``, it
loads the shipped model, ``trained/diskill/diskill-TableTennis-v0_1/`` of the repository, and says so in one line
(:func:`sb3_diskill.zoo.model_folder`); with no model in either, the error names the folders searched. ``-f``
(e.g. ``-f trained --exp-id 1``) is used as it is, as in rl-zoo3.

Without a display (Linux without ``DISPLAY``/``WAYLAND_DISPLAY``, or ``MUJOCO_GL`` set to the offscreen
``egl``/``osmesa``) no window is opened: ``--no-render`` is added with a one-line notice, because MuJoCo's
window (GLFW) aborts the whole process there. ``python -m sb3_diskill.record_video`` renders offscreen instead.

The env is made with the run's env keyword arguments, found where rl-zoo3 looks (``<env name>/config.yml``, then
``<env name>/args.yml``, then ``--env-kwargs``) and, for a model exported by ``python -m sb3_diskill.evaluate
--export-trained`` (rl-zoo3's layout without those files), in its ``card.json`` (:func:`exported_env_kwargs`). So a
replanning run (its env kwargs hold ``replan``, docs/REPLANNING.md) runs on the replanning env it was trained on;
one step is then one *plan* (``-n`` counts plans, an episode is ``m`` steps with a reward at its end), and rl-zoo3's
loop passes ``predict`` the state and ``episode_start`` that keep each episode's expert. evaluate's variants
(:data:`sb3_diskill.zoo.VARIANTS`, e.g. ``diskill_replan``) are exported under their own names, and ``--algo`` takes
those names too::

    python -m sb3_diskill.enjoy --algo diskill_replan --env diskill/Reacher5LGoalSwitch-v0 -f trained --exp-id 1 -n 40
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import types
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from sb3_diskill.common.black_box_algorithm import BlackBoxAlgorithm
from sb3_diskill.common.loading import SafeLoading
from sb3_diskill.zoo import (
    BLACK_BOX_ALGORITHMS,
    VARIANTS,
    ModelNotFoundError,
    folder_given,
    register_algorithms,
    shipped_model_path,
    zoo_argv,
)

#: The file that ``python -m sb3_diskill.evaluate --export-trained`` writes beside an exported model: which run it is,
#: its ``env_kwargs`` included (:mod:`sb3_diskill.evaluate.export`)
CARD_FILE = "card.json"


def _guard_hub_download() -> None:
    """Let ``rl_zoo3.enjoy`` import when its Hugging Face download helper cannot.

    rl-zoo3 2.9's ``load_from_hub`` imports ``requests``, which it does not declare and which
    huggingface_hub >= 1.0 no longer installs. ``enjoy`` needs that helper only to download agents
    that are not found locally; without ``requests`` it is replaced by one that raises a clear error.
    """
    try:
        import rl_zoo3.load_from_hub  # noqa: F401  (may fail: it needs requests, which rl-zoo3 does not declare)
    except ModuleNotFoundError as error:
        missing = error.name

        def download_from_hub(*args: object, **kwargs: object) -> None:
            raise ImportError(f"downloading agents from the Hugging Face hub needs {missing!r}: pip install {missing}")

        stub = types.ModuleType("rl_zoo3.load_from_hub")
        stub.download_from_hub = download_from_hub  # type: ignore[attr-defined]
        sys.modules["rl_zoo3.load_from_hub"] = stub


def variant_algorithms() -> dict[str, type[BlackBoxAlgorithm]]:
    """The names of evaluate's variants (:data:`sb3_diskill.zoo.VARIANTS`: the TT ablations, sample reuse,
    replanning) -> the class that loads their models.

    ``--export-trained`` writes a variant's model under the variant's name (``trained/diskill_replan/<env
    name>_1/``); the file names its own class (DiSkilL or BBRL), and :class:`BlackBoxAlgorithm`'s ``load`` (an
    abstract class) loads it with that class.

    :return: variant name -> :class:`~sb3_diskill.common.black_box_algorithm.BlackBoxAlgorithm`
    """
    return dict.fromkeys(VARIANTS, BlackBoxAlgorithm)


def exported_env_kwargs(log_path: str | os.PathLike) -> dict[str, Any]:
    """The env keyword arguments of an exported model: the ``env_kwargs`` of the :data:`CARD_FILE` in its run folder.

    ``--export-trained`` writes rl-zoo3's layout without ``args.yml`` or ``config.yml`` for the black-box models;
    their card records the run's env keyword arguments (e.g. the ``replan`` schedule of a ``*_replan`` variant).

    :param log_path: the run folder (rl-zoo3's ``log_path``)
    :return: the card's ``env_kwargs`` ({} without a card, or where it has none)
    """
    path = Path(log_path) / CARD_FILE
    if not path.is_file():
        return {}
    return dict(json.loads(path.read_text()).get("env_kwargs") or {})


def saved_env_kwargs(log_path: str | os.PathLike, env_name: str | os.PathLike) -> dict[str, Any]:
    """The env keyword arguments a run was trained with, looked up as rl-zoo3's ``enjoy`` does, after the card's.

    :func:`exported_env_kwargs` (an exported model's card), updated by the ``env_kwargs`` of ``<env
    name>/config.yml`` (the YAML entry's); both replaced by those of ``<env name>/args.yml`` where it has some (the
    training command line's ``--env-kwargs``, which rl-zoo3's ``enjoy`` puts in their place too). rl-zoo3 writes
    both YAML files with Python tags (an ``OrderedDict``), so they are read with its loader, ``yaml.UnsafeLoader``
    (as rl-zoo3's ``enjoy`` and ``record_video`` read them).

    :param log_path: the run folder (rl-zoo3's ``log_path``)
    :param env_name: rl-zoo3's env name (``diskill-Reacher5L-v0``)
    :return: the keyword arguments (a new dict)
    """
    env_kwargs = exported_env_kwargs(log_path)
    folder = Path(log_path) / str(env_name)
    config_path, args_path = folder / "config.yml", folder / "args.yml"
    if config_path.is_file():
        with open(config_path) as file:
            env_kwargs.update((yaml.load(file, Loader=yaml.UnsafeLoader) or {}).get("env_kwargs") or {})
    if args_path.is_file():
        with open(args_path) as file:
            loaded = yaml.load(file, Loader=yaml.UnsafeLoader) or {}
        if loaded.get("env_kwargs") is not None:
            env_kwargs = dict(loaded["env_kwargs"])
    return env_kwargs


def with_exported_env_kwargs(get_saved_hyperparams: Callable[..., tuple[dict, Any]]) -> Callable[..., tuple[dict, Any]]:
    """rl-zoo3's ``get_saved_hyperparams`` with an exported model's env keyword arguments as the config's.

    rl-zoo3's ``enjoy`` takes ``env_kwargs`` from the saved config (``<run>/<env name>/config.yml``), then from
    ``args.yml`` and ``--env-kwargs``; an exported black-box model has neither file, so its card's
    (:func:`exported_env_kwargs`) stand in for the config's, with the same precedence.

    :param get_saved_hyperparams: ``rl_zoo3.utils.get_saved_hyperparams``
    :return: a function with its signature and results
    """

    def read(stats_path: str, *args: Any, **kwargs: Any) -> tuple[dict, Any]:
        hyperparams, found = get_saved_hyperparams(stats_path, *args, **kwargs)
        exported = exported_env_kwargs(Path(stats_path).parent)  # stats_path is <run folder>/<env name>
        if exported and "env_kwargs" not in hyperparams:
            hyperparams["env_kwargs"] = exported
        return hyperparams, found

    return read


def _variant_device(argv: Sequence[str]) -> list[str]:
    """``--device cpu`` for a variant's ``--algo`` without ``--device`` (what :func:`~sb3_diskill.zoo.zoo_argv` adds
    for our algorithms), else nothing."""
    parser = argparse.ArgumentParser(add_help=False, exit_on_error=False)
    parser.add_argument("--algo", default="ppo")
    parser.add_argument("--device", default=None)
    try:
        known, _ = parser.parse_known_args(list(argv))
    except (argparse.ArgumentError, SystemExit):
        return []  # malformed: rl-zoo3's own parser reports it
    return ["--device", "cpu"] if known.algo in VARIANTS and known.device is None else []


#: ``MUJOCO_GL`` values that select an offscreen OpenGL context: MuJoCo cannot open a window with them
OFFSCREEN_GL = ("egl", "osmesa")


def display_available(environ: Mapping[str, str] | None = None, platform: str | None = None) -> bool:
    """Whether a window can be opened: not with an offscreen ``MUJOCO_GL``, and on Linux only with a display server.

    :param environ: environment variables (default: ``os.environ``)
    :param platform: ``sys.platform`` value (default: this one); macOS and Windows always have a window system
    :return: True when rendering with ``render_mode="human"`` can work
    """
    environ = os.environ if environ is None else environ
    platform = sys.platform if platform is None else platform
    if environ.get("MUJOCO_GL", "").lower() in OFFSCREEN_GL:
        return False
    if platform.startswith(("darwin", "win")):
        return True
    return bool(environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY"))


def headless_argv(
    argv: Sequence[str], environ: Mapping[str, str] | None = None, platform: str | None = None
) -> list[str]:
    """``argv`` with ``--no-render`` added when no window can be opened (see :func:`display_available`).

    :param argv: enjoy's arguments
    :param environ: environment variables (default: ``os.environ``)
    :param platform: ``sys.platform`` value (default: this one)
    :return: the arguments, with ``--no-render`` appended if it was needed and missing
    """
    argv = list(argv)
    if "--no-render" in argv or "-h" in argv or "--help" in argv or display_available(environ, platform):
        return argv
    environ = os.environ if environ is None else environ
    why = f"MUJOCO_GL={environ['MUJOCO_GL']}" if environ.get("MUJOCO_GL") else "no DISPLAY or WAYLAND_DISPLAY"
    print(
        f"enjoy: no display ({why}): running without a window (--no-render); "
        "for a video use python -m sb3_diskill.record_video",
        file=sys.stderr,
    )
    return [*argv, "--no-render"]


def main(argv: Sequence[str] | None = None) -> None:
    """Run rl-zoo3's ``enjoy()`` on ``argv`` (default: the command line) with our algorithms added.

    :param argv: command-line arguments without the program name; ``--unsafe-load`` (ours) loads the model with
        SB3's unpickling instead of ``load(safe=True)`` (only for files you trust: docs/RELIABILITY.md)
    :raises ModelNotFoundError: without ``-f``, when neither ``logs`` nor the shipped models have the run
    """
    algos = register_algorithms()
    _guard_hub_download()
    import rl_zoo3.enjoy  # after _guard_hub_download (it imports load_from_hub); patches gymnasium on import

    args = list(sys.argv[1:] if argv is None else argv)
    unsafe = "--unsafe-load" in args
    args = [a for a in args if a != "--unsafe-load"]
    originals = {name: algos[name] for name in BLACK_BOX_ALGORITHMS}
    # evaluate's variants, for this command only: their exported models live under their own names
    variants = {name: algorithm for name, algorithm in variant_algorithms().items() if name not in algos}
    loaders = {**originals, **variants}
    if not unsafe:  # enjoy loads files it did not write: no unpickling (BlackBoxAlgorithm.load(safe=True))
        loaders = {name: SafeLoading(algorithm) for name, algorithm in loaders.items()}
    algos.update(loaders)
    find_model, read_config = rl_zoo3.enjoy.get_model_path, rl_zoo3.enjoy.get_saved_hyperparams
    if not folder_given(args):  # rl-zoo3 resolves the run with its own parsed arguments; we only pick the folder
        rl_zoo3.enjoy.get_model_path = shipped_model_path(find_model, "enjoy")
    rl_zoo3.enjoy.get_saved_hyperparams = with_exported_env_kwargs(read_config)
    program, saved = sys.argv[0], sys.argv
    sys.argv = [program, *headless_argv(zoo_argv(args, "enjoy") + _variant_device(args))]
    try:
        rl_zoo3.enjoy.enjoy()
    finally:
        sys.argv = saved
        algos.update(originals)
        for name in variants:
            del algos[name]
        rl_zoo3.enjoy.get_model_path, rl_zoo3.enjoy.get_saved_hyperparams = find_model, read_config


if __name__ == "__main__":
    try:
        main()
    except ModelNotFoundError as error:  # a message, not a traceback: nothing went wrong in the code
        sys.exit(str(error))
