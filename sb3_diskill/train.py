"""``python -m sb3_diskill.train``: rl-zoo3's training command with our algorithms and hyperparameters.

It is ``rl_zoo3.train.train()`` itself (same options, same outputs), after
:func:`sb3_diskill.zoo.register_algorithms` has added ``diskill``, ``lindiskill``, ``bbrl`` and
``svsl`` to rl-zoo3's algorithm table and :func:`sb3_diskill.zoo.zoo_argv` has added our defaults
(``--conf-file`` = ``sb3_diskill/hyperparams/<algo>.yml``, ``--gym-packages sb3_diskill_envs``,
``--device cpu`` for our algorithms), so that::

    python -m sb3_diskill.train --algo diskill --env diskill/TableTennis-v0
    python -m sb3_diskill.train --algo ppo --env diskill/Reacher5LStep-v0 --tensorboard-log runs

train with the paper's settings. Outputs land where rl-zoo3 puts them: ``logs/<algo>/<env>_<n>/``
(``<env>`` = the id with ``/`` replaced by ``-``, e.g. ``diskill-TableTennis-v0``) holds the final
model ``<env>.zip``, ``evaluations.npz`` and ``best_model.zip`` (``--eval-freq``), checkpoints
(``--save-freq``) and ``<env>/`` with ``config.yml``, ``args.yml``, ``command.txt``; TensorBoard runs
go to ``<tensorboard-log>/<env>/``; ``0.monitor.csv`` holds one row per episode. For our algorithms ``-n``,
``--eval-freq``, ``--save-freq`` and ``--n-evaluations`` count episodes.

``-optimize`` runs rl-zoo3's Optuna search with our samplers (:mod:`sb3_diskill.hyperparams_opt`)::

    python -m sb3_diskill.train --algo diskill --env diskill/Reacher5L-v0 -optimize --n-trials 50 -n 100000

and writes the study to ``logs/<algo>/report_<env>_<n>-trials-<n_timesteps>-<sampler>-<pruner>_<time>.{csv,pkl}``.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from sb3_diskill.zoo import register_algorithms, zoo_argv


def main(argv: Sequence[str] | None = None) -> None:
    """Run rl-zoo3's ``train()`` on ``argv`` (default: the command line) with our algorithms added.

    :param argv: command-line arguments without the program name
    """
    register_algorithms()
    import rl_zoo3.train

    program, saved = sys.argv[0], sys.argv
    sys.argv = [program, *zoo_argv(sys.argv[1:] if argv is None else argv, "train")]
    try:
        rl_zoo3.train.train()
    finally:
        sys.argv = saved


if __name__ == "__main__":
    main()
