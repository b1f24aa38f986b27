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
"""

from __future__ import annotations

import os
import sys
import types
from collections.abc import Sequence

from sb3_diskill.common.loading import SafeLoading
from sb3_diskill.zoo import (
    BLACK_BOX_ALGORITHMS,
    ModelNotFoundError,
    folder_given,
    register_algorithms,
    shipped_model_path,
    zoo_argv,
)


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


#: ``MUJOCO_GL`` values that select an offscreen OpenGL context: MuJoCo cannot open a window with them
OFFSCREEN_GL = ("egl", "osmesa")


def display_available(environ: dict[str, str] | None = None, platform: str | None = None) -> bool:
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


def headless_argv(argv: Sequence[str], environ: dict[str, str] | None = None, platform: str | None = None) -> list[str]:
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
    if not unsafe:  # enjoy loads files it did not write: no unpickling (BlackBoxAlgorithm.load(safe=True))
        algos.update({name: SafeLoading(algorithm) for name, algorithm in originals.items()})
    find_model = rl_zoo3.enjoy.get_model_path
    if not folder_given(args):  # rl-zoo3 resolves the run with its own parsed arguments; we only pick the folder
        rl_zoo3.enjoy.get_model_path = shipped_model_path(find_model, "enjoy")
    program, saved = sys.argv[0], sys.argv
    sys.argv = [program, *headless_argv(zoo_argv(args, "enjoy"))]
    try:
        rl_zoo3.enjoy.enjoy()
    finally:
        sys.argv = saved
        algos.update(originals)
        rl_zoo3.enjoy.get_model_path = find_model


if __name__ == "__main__":
    try:
        main()
    except ModelNotFoundError as error:  # a message, not a traceback: nothing went wrong in the code
        sys.exit(str(error))
