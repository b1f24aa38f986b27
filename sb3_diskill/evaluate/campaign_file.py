"""A campaign file: several ``evaluate`` command lines whose runs share one pool of workers.

``python -m sb3_diskill.evaluate --queue campaign.txt --workers 2 --time-limit 9000`` reads one command line per
line of the file (the arguments of ``python -m sb3_diskill.evaluate``, shell-quoted; ``#`` starts a comment; blank
lines are skipped) and runs every line's runs in one pool, in the file's order. A worker that finishes a run takes the
next one, whichever line it belongs to, so no core idles while any line has a run left, and one command continues a
campaign of several results folders in every sitting. Each line keeps its own results folder, log
(``<out>/evaluate.log``) and aggregation, as if it ran alone.

The pool's settings are the command's, given once beside ``--queue``: :data:`POOL_FLAGS`. A line names everything
else (``--resume`` and ``--extend`` included) and none of the pool's flags.
"""

from __future__ import annotations

import argparse
import shlex
from collections.abc import Callable, Sequence
from pathlib import Path

#: the flags of the pool, given beside ``--queue`` and in no line (argparse destinations)
POOL_FLAGS = ("workers", "ray_address", "runs_per_process", "time_limit")
#: flags that make no sense in a line: a line trains its runs
LINE_REFUSED = ("queue", "aggregate_only", "status", *POOL_FLAGS)


def _flag(dest: str) -> str:
    return "--" + dest.replace("_", "-")


def read_queue(
    path: Path, parser: argparse.ArgumentParser, check: Callable[[argparse.Namespace], None]
) -> list[tuple[int, argparse.Namespace]]:
    """The command lines of a campaign file, parsed and checked.

    :param path: the campaign file
    :param parser: the command line's parser, raising ``ValueError`` with argparse's message on a bad line (where a
        line's value differs from its default, the line gave the flag)
    :param check: checks one line's values, raising ``ValueError`` as the parser does
    :return: (line number, parsed arguments) per command line, in the file's order
    :raises ValueError: an unreadable file, a line that does not parse or names a flag of the pool, or a file with
        no command line; the message names the file and the line
    """
    try:
        text = Path(path).read_text()
    except OSError as error:
        raise ValueError(f"--queue {path}: cannot read it ({error.strerror})") from error
    lines = []
    for number, raw in enumerate(text.splitlines(), start=1):
        where = f"--queue {path} line {number}"
        try:
            tokens = shlex.split(raw, comments=True)
        except ValueError as error:  # an unclosed quote
            raise ValueError(f"{where}: {error}") from error
        if not tokens:
            continue
        if tokens[:3] == ["python", "-m", "sb3_diskill.evaluate"]:  # a line copied from a shell
            tokens = tokens[3:]
        try:
            args = parser.parse_args(tokens)
            given = [dest for dest in LINE_REFUSED if getattr(args, dest) != parser.get_default(dest)]
            if given:
                pool = ", ".join(_flag(dest) for dest in POOL_FLAGS)
                raise ValueError(
                    f"{', '.join(_flag(dest) for dest in given)} belong to the whole queue (give {pool} beside "
                    "--queue; a line trains its runs)"
                )
            check(args)
        except ValueError as error:
            raise ValueError(f"{where}: {error}") from error
        lines.append((number, args))
    if not lines:
        raise ValueError(f"--queue {path}: no command line in it")
    return lines


def refuse_shared_runs(planned: Sequence[tuple[int, Sequence[str]]], path: Path) -> None:
    """Refuse a queue in which two lines would run the same run folder (two workers would write it at once).

    :param planned: (line number, the run folders that line will run) per line
    :param path: the campaign file (for the message)
    :raises ValueError: naming the folder and both lines
    """
    first: dict[Path, int] = {}
    for number, run_dirs in planned:
        for run_dir in run_dirs:
            key = Path(run_dir).resolve()
            if key in first:
                raise ValueError(
                    f"--queue {path}: lines {first[key]} and {number} both run {run_dir}; give each run to one line"
                )
            first[key] = number
