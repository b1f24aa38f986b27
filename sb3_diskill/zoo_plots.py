"""``python -m sb3_diskill.zoo_plots <tool> ...``: rl-zoo3's plotting commands with our env ids, headless too.

rl-zoo3 names run folders after the env id with ``/`` replaced by ``-`` (``logs/diskill/diskill-Reacher5L-v0_1``),
and its plotting commands select runs by a substring of the folder name: ``-e diskill/Reacher5L-v0`` matches no
folder (``all_plots`` then reports ``0.0 +/- 0.0``, ``plot_train`` draws an empty figure). Given the dash form
(``-e diskill-Reacher5L-v0``) rl-zoo3's commands work as they are. This launcher runs the same commands

- ``all_plots`` (``rl_zoo3.plots.all_plots``: evaluation curves and table from ``evaluations.npz``),
- ``plot_train`` (``rl_zoo3.plots.plot_train``: training curves from the ``*.monitor.csv`` files),
- ``plot_from_file`` (``rl_zoo3.plots.plot_from_file``: plots of an ``all_plots -o`` file),

with the same flags, after writing env ids in the folder form (in ``-e/--env``, ``-skip/--skip-envs`` and
``--keep-envs``), and adds ``--save FILE``: the figures are written to ``FILE`` (several: ``FILE`` with
``-1``, ``-2``, ... before the suffix) instead of being shown, for machines without a display::

    python -m sb3_diskill.zoo_plots plot_train -a diskill -e diskill/Reacher5L-v0 -f logs -x episodes --save train.png

For our algorithms a monitor row is one episode and its length ``l`` is simulator steps (0 on the bandit, which
has no simulator): ``-x episodes`` is the x axis of their ``num_timesteps``.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Sequence
from pathlib import Path

import matplotlib

#: tool name -> rl-zoo3 module (each defines a function of the same name that parses ``sys.argv``)
TOOLS: dict[str, str] = {
    "all_plots": "rl_zoo3.plots.all_plots",
    "plot_train": "rl_zoo3.plots.plot_train",
    "plot_from_file": "rl_zoo3.plots.plot_from_file",
}
#: options whose values are env ids (rl-zoo3's spellings)
ENV_OPTIONS = frozenset({"-e", "--env", "-skip", "--skip-envs", "--keep-envs"})


def folder_env_ids(argv: Sequence[str]) -> list[str]:
    """The arguments with every env id given to :data:`ENV_OPTIONS` written as rl-zoo3's run folders name it.

    :param argv: a plotting command's arguments
    :return: the arguments, ``diskill/Reacher5L-v0`` -> ``diskill-Reacher5L-v0`` after an env option
    """
    result: list[str] = []
    in_env_values = False
    for item in argv:
        if item.startswith("-") and not _is_number(item):
            in_env_values = item.split("=")[0] in ENV_OPTIONS
            if in_env_values and "=" in item:
                option, value = item.split("=", 1)
                result.append(f"{option}={value.replace('/', '-')}")
                in_env_values = False
                continue
            result.append(item)
        else:
            result.append(item.replace("/", "-") if in_env_values else item)
    return result


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


class _FigureSaver:
    """A stand-in for ``plt.show``: writes the open figures (the first to ``path``, then ``path``-2, -3, ...).

    :param path: the file of the first figure
    """

    def __init__(self, path: Path) -> None:
        from matplotlib import pyplot as plt  # after main's matplotlib.use("Agg"), which must precede pyplot

        self._plt = plt
        self.path = path
        #: the files written so far
        self.written: list[Path] = []

    def __call__(self, *args: object, **kwargs: object) -> None:
        plt, path, written = self._plt, self.path, self.written
        path.parent.mkdir(parents=True, exist_ok=True)
        for number in plt.get_fignums():
            target = path if not written else path.with_stem(f"{path.stem}-{len(written) + 1}")
            plt.figure(number).savefig(target)
            written.append(target)
            print(f"Saved {target}")
        plt.close("all")


def main(argv: Sequence[str] | None = None) -> list[Path]:
    """Run one of rl-zoo3's plotting commands (see the module docstring).

    :param argv: ``[tool, *arguments]`` (default: the command line)
    :return: the files written with ``--save`` (empty without it)
    :raises ValueError: for an unknown tool or a ``--save`` without a file name
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in TOOLS:
        raise ValueError(f"the first argument must be one of {sorted(TOOLS)}, got {argv[:1]}")
    tool, arguments = argv[0], argv[1:]
    save: Path | None = None
    if "--save" in arguments:
        index = arguments.index("--save")
        if index + 1 >= len(arguments) or arguments[index + 1].startswith("-"):
            raise ValueError("--save needs a file name, e.g. --save curves.png")
        save = Path(arguments[index + 1])
        arguments = arguments[:index] + arguments[index + 2 :]
    if save is not None:
        matplotlib.use("Agg")  # before pyplot is imported by the tool: no window
    module = importlib.import_module(TOOLS[tool])
    program, saved_argv = sys.argv[0], sys.argv
    sys.argv = [f"{program} {tool}", *folder_env_ids(arguments)]
    show = module.plt.show
    saver = _FigureSaver(save) if save is not None else None
    if saver is not None:
        module.plt.show = saver  # the module's pyplot: matplotlib.pyplot itself, restored below
    try:
        getattr(module, tool)()
    finally:
        sys.argv = saved_argv
        module.plt.show = show
    return list(saver.written) if saver is not None else []


if __name__ == "__main__":
    main()
