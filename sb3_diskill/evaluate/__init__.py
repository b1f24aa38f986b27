"""``python -m sb3_diskill.evaluate``: N seeds x algorithms x tasks, evaluated with the paper's protocol and aggregated.

Every run trains one algorithm on one task with one seed for ``--budget`` episodes and evaluates it
every ``--eval-freq`` episodes with :class:`~sb3_diskill.analysis.evaluation.BlackBoxEvalCallback`
(contexts from p(c), expert sampled from the gating, the expert's mean executed). A run writes to
``<out>/<algo>/<env id>/seed_<k>/``: ``evaluations.npz`` (SB3's EvalCallback layout plus ``successes``),
``tb/`` (TensorBoard events and ``progress.csv``; hyperparameters in the HPARAMS tab, per-expert scalars
``experts/*``, the Figure 2 plots every ``--analysis-freq`` iterations and at the end; none in a run of fewer
iterations than that, which the log says), ``model.zip``, ``config.json``
(what was run) and ``summary.json`` (when it finished; a run with one is skipped unless ``--overwrite``).
Each run prints a line when it starts (budget, evaluation frequency and contexts), a progress line every 10% of
its budget with the training batch's return and success (``train batch``: the last training episodes, with
exploration; not an evaluation), a line when an evaluation is still running after 10 s, and a final line with its
last checkpoint's evaluation (``final evaluation at <episodes> episodes (<n> contexts)``), the episodes trained
(flagged where whole iterations end past the budget) and the seconds spent evaluating (``eval_s`` in
``summary.json``). ``--eval-freq`` is rounded to a multiple of the
algorithm's episodes per iteration (evaluations happen at iteration ends), so checkpoints are evenly spaced.
The contexts of an evaluation follow the budget unless given, so that evaluating stays under a tenth of a run at any
budget (:func:`~sb3_diskill.evaluate.specs.default_eval_contexts`): ``--n-eval-contexts`` ``min(500, max(10, budget
// 200))`` and ``--n-diversity-contexts`` a fifth of that, ``min(100, max(2, budget // 1000))``: 500 and 100 from
100,000 episodes on, 100 and 20 at 20,000, 10 and 2 at 2,000 (measured on Reacher5L-v0 in CPU time: diskill trains
at 9.4 ms an episode and evaluates at 5 ms a context plus 45 ms a diversity context, so the ~11 evaluations of the
default ``--eval-freq`` cost about 8% of training; BBRL about 4%). ``--resume`` and ``--extend`` keep a run's own
values from its ``config.json`` where the flags are not given (the log says so when they differ from the default).
``ppo`` (SB3's PPO, the paper's step-based baseline) runs on the task's step-based twin, counted and evaluated in
episodes (:mod:`sb3_diskill.evaluate.step_based`; no diversity metrics, no Figure 2 plots).

Runs are executed in parallel local processes (spawned, one torch thread and one simulation thread each; a
process runs runs one after another, so its start, the imports of torch and the envs, is paid once; every run
seeds itself, so the numbers are those of a fresh process; ``--runs-per-process 1``: a fresh process per run), or on
a Ray cluster with ``--ray-address`` (``auto``, ``ray://host:port`` or
``local`` to start one here; Ray is the optional extra ``sb3-diskill[ray]``; the package must be
importable on the cluster's nodes, and the run folders come back to this machine, so no shared file
system is needed; ``auto`` needs a running cluster, ``ray start --head``). ``--workers 0`` runs everything in
this process, one after another.

A campaign of several command lines (other tasks, budgets or results folders) runs in one pool of workers with
``--queue FILE``: one command line per line of the file, every line's runs in the file's order, each line with its
own folder, log and aggregation (:mod:`sb3_diskill.evaluate.campaign_file`); the pool's flags (``--workers``,
``--time-limit``, ``--runs-per-process``, ``--ray-address``) go beside ``--queue``. ``--status`` (with or without
``--queue``) prints where each run stands and runs nothing (:mod:`sb3_diskill.evaluate.status`).

Hyperparameters: the entry of the env id in ``sb3_diskill/hyperparams/<algo>.yml`` (rl-zoo3 format;
the ``default`` entry otherwise; ``lindiskill`` falls back to ``diskill.yml`` with ``LinearMPPolicy``),
then ``--budget`` (replaces ``n_timesteps``) and ``--hyperparams-overrides key=value`` (or rl-zoo3's
``key:value``; ``algo.key=value`` for one algorithm only). Without a YAML the algorithm's constructor
defaults are used, and the log says so.

Resume and extend: ``--resume`` continues unfinished runs from their ``checkpoint.zip``
(:mod:`sb3_diskill.evaluate.checkpoints`). A finished run keeps, beside ``model.zip``, a lean ``final_state.json``
(the checkpoint's state at the end less what the run folder holds already: the random states and the evaluation
callback's generator; networks, optimiser states and return window are in ``model.zip``, the evaluation history in
``evaluations.npz``). ``--extend`` with a larger ``--budget``
continues finished runs of a smaller budget from there (unfinished runs resume as with ``--resume``; new runs
start): "N, then extended to 2N" gives the evaluations of "2N in one go" where N is a multiple of ``--eval-freq``
and no hyperparameter follows the budget's progress (``lin_`` schedules). The other settings, ``--eval-freq``
included, must be the run's. The evaluations go on in the same ``evaluations.npz``; the old ``summary.json`` is
kept as ``summary_<old budget>.json``; ``attempts.jsonl`` gets an ``"extend"`` entry (from, to budget); until
the new budget is reached the run is unfinished (``--finished-only`` leaves it out). A run that finished before
``final_state.json`` existed continues with its random states reseeded from the first word of
``SeedSequence([seed, old budget, 0])`` and a fresh evaluation generator seeded with that of ``SeedSequence([seed,
old budget, 1])`` (:func:`~sb3_diskill.evaluate.checkpoints.continuation_seed`), its evaluation history rebuilt
from ``evaluations.npz``: deterministic, but not the draws of one run in one go. Step-based runs (``ppo``) extend
only with a ``final_state.json`` (written where the run ended at an episode start). Example (HJ to the full budget)::

    python -m sb3_diskill.evaluate --algos diskill bbrl --envs diskill/HopperJump-v0 --seeds 3 \\
        --budget 336000 --eval-freq 8400 --out results/hj --extend

Aggregation (also alone with ``--aggregate-only``): IQM over seeds with 95% stratified bootstrap
confidence intervals (rliable) per (algorithm, task, checkpoint), written to ``<out>/results.md``
(final checkpoint, then every checkpoint), ``<out>/results.csv`` and ``<out>/learning_curves.png``. Beside the final
checkpoint's table, results.md gives one-sided permutation tests of "A > B" for every ordered pair of algorithms on
a task (:func:`~sb3_diskill.evaluate.aggregate.permutation_test` of the seeds' final values, exact for few seeds).
Every value in results.md is of the evaluation protocol. Where the algorithms of a task have their final checkpoints
at different episode counts, or past the budget (BBRL's iterations of 240 episodes end at 2160 of 2000), a note
gives each one's count (:func:`~sb3_diskill.evaluate.aggregate.budget_notes`); where an (algorithm, task) has 3
seeds or fewer, one sentence says that its interval is the seeds' range
(:func:`~sb3_diskill.evaluate.aggregate.few_seeds_sentence`). The same, with each final IQM, is printed at the end.

Example::

    python -m sb3_diskill.evaluate --algos diskill bbrl --envs diskill/Reacher5L-v0 --seeds 3 \\
        --budget 200000 --eval-freq 10000 --out results/reacher
"""

from sb3_diskill.evaluate.aggregate import aggregate, collect_runs, permutation_test
from sb3_diskill.evaluate.cli import RunLog, main, parse_args, run_queue
from sb3_diskill.evaluate.launch import run_experiments, run_one_collect
from sb3_diskill.evaluate.runs import RunProgress, make_env, run_one
from sb3_diskill.evaluate.specs import (
    ALGOS,
    DEFAULT_HYPERPARAMS_DIR,
    HYPERPARAM_FILES,
    RunSpec,
    apply_variant,
    build_specs,
    check_env_id,
    constructor_keys,
    episodes_per_iteration,
    load_algo_class,
    parse_overrides,
    parse_value,
    read_hyperparams,
    run_dir_of,
)

__all__ = [
    "ALGOS",
    "DEFAULT_HYPERPARAMS_DIR",
    "HYPERPARAM_FILES",
    "RunLog",
    "RunProgress",
    "RunSpec",
    "aggregate",
    "apply_variant",
    "build_specs",
    "check_env_id",
    "collect_runs",
    "constructor_keys",
    "episodes_per_iteration",
    "load_algo_class",
    "main",
    "make_env",
    "parse_args",
    "parse_overrides",
    "parse_value",
    "permutation_test",
    "read_hyperparams",
    "run_dir_of",
    "run_experiments",
    "run_one",
    "run_one_collect",
    "run_queue",
]
