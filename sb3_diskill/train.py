"""``python -m sb3_diskill.train``: rl-zoo3's training command with our algorithms and hyperparameters.

It is ``rl_zoo3.train.train()`` itself (same options, same outputs), after
:func:`sb3_diskill.zoo.register_algorithms` has added ``diskill``, ``lindiskill``, ``bbrl`` and
``svsl`` to rl-zoo3's algorithm table and :func:`sb3_diskill.zoo.zoo_argv` has added our defaults
(``--conf-file`` = ``sb3_diskill/hyperparams/<algo>.yml``, ``--gym-packages sb3_diskill_envs``,
``--device cpu`` for our algorithms), so that::

    python -m sb3_diskill.train --algo diskill --env diskill/TableTennis-v0
    python -m sb3_diskill.train --algo ppo --env diskill/Reacher5LStep-v0 --tensorboard-log runs

train with the paper's settings. On the step-based tasks (PPO's ``diskill/...Step-v0``) the training and evaluation
envs are a :class:`~sb3_diskill.common.batched_vec_env.BatchedStepVecEnv`, which steps all envs with one call and
writes the same monitor files and numbers as rl-zoo3's ``DummyVecEnv``, bit for bit, 1.5-1.8 times faster
(``benchmarks/ppo_cost.py``); ``--vec-env dummy`` keeps rl-zoo3's ``DummyVecEnv``.

Outputs land where rl-zoo3 puts them: ``logs/<algo>/<env>_<n>/``
(``<env>`` = the id with ``/`` replaced by ``-``, e.g. ``diskill-TableTennis-v0``) holds the final
model ``<env>.zip``, ``evaluations.npz`` and ``best_model.zip`` (``--eval-freq``), checkpoints
(``--save-freq``) and ``<env>/`` with ``config.yml``, ``args.yml``, ``command.txt``; TensorBoard runs
go to ``<tensorboard-log>/<env>/``; ``<rank>.monitor.csv`` (one per env) holds one row per episode. For our
algorithms ``-n``, ``--eval-freq``, ``--save-freq`` and ``--n-evaluations`` count episodes.

``-optimize`` runs rl-zoo3's Optuna search with our samplers (:mod:`sb3_diskill.hyperparams_opt`)::

    python -m sb3_diskill.train --algo diskill --env diskill/Reacher5L-v0 -optimize --n-trials 50 -n 100000

and writes the study to ``logs/<algo>/report_<env>_<n>-trials-<n_timesteps>-<sampler>-<pruner>_<time>.{csv,pkl}``.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from sb3_diskill.common.batched_vec_env import batched_or_dummy_vec_env
from sb3_diskill.zoo import batches_envs, register_algorithms, zoo_argv


def main(argv: Sequence[str] | None = None) -> None:
    """Run rl-zoo3's ``train()`` on ``argv`` (default: the command line) with our algorithms added.

    :param argv: command-line arguments without the program name
    """
    register_algorithms()
    import rl_zoo3.train  # rl_zoo3 patches gymnasium's TimeLimit on import: only when the command runs
    from rl_zoo3.exp_manager import ExperimentManager  # rl_zoo3 patches gymnasium's TimeLimit on import

    args = sys.argv[1:] if argv is None else argv
    program, saved, saved_cls = sys.argv[0], sys.argv, ExperimentManager.__dict__["default_vec_env_cls"]
    sys.argv = [program, *zoo_argv(args, "train")]
    if batches_envs(args):
        # rl-zoo3's own hook for the VecEnv class (a class attribute: a function needs staticmethod); it falls back
        # to DummyVecEnv where a hyperparameter wraps the envs
        # (typed as a VecEnv class; rl-zoo3 only calls it with the env functions, as it calls a class)
        ExperimentManager.default_vec_env_cls = staticmethod(batched_or_dummy_vec_env)  # type: ignore[assignment]
    try:
        rl_zoo3.train.train()
    finally:
        sys.argv, ExperimentManager.default_vec_env_cls = saved, saved_cls


if __name__ == "__main__":
    main()
