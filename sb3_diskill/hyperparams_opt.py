"""Optuna hyperparameter search for our algorithms in rl-zoo3 (``python -m sb3_diskill.train ... -optimize``).

rl-zoo3's search (``ExperimentManager.hyperparameters_optimization``) looks the sampler of ``--algo`` up in
``rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER`` and, to train with a stored trial (``--storage``,
``--study-name``, ``--trial-id``), the converter of its parameters in ``HYPERPARAMS_CONVERTER``.
:func:`register_samplers` adds ours to both dicts (the objects ``rl_zoo3.exp_manager`` imported), as
:func:`sb3_diskill.zoo.register_algorithms` adds the algorithms to ``ALGOS``; it calls this function.

The search spaces cover what the paper's hyperparameter tables vary between tasks, each range containing every
value of the tables and of our YAML files (``sb3_diskill/hyperparams/<algo>.yml``, bandit entries included);
:data:`SEARCH_SPACES` lists them. What every table keeps fixed (100 epochs, tanh, KL projection, the trust-region
coefficient, advantage normalisation, SVSL's punishment) comes from the YAML entry, like rl-zoo3's own samplers
leave unsampled keys to it. Not covered: beta = 2000 of the TT ablations V2/V3, which go with
``curriculum: False`` (``sb3_diskill.zoo.ABLATIONS``), not with Di-SkilL's curriculum.

Pruning: rl-zoo3 evaluates every ``n_timesteps // n_evaluations`` steps with its ``TrialEvalCallback``, which
counts ``on_step`` calls. Our algorithms call ``on_step`` once per episode of a batch, while the policy only
changes between iterations, so that callback would evaluate the same policy several times per iteration (and
the policy from before the last update at the end). :class:`BlackBoxTrialEvalCallback` evaluates once, after the
update of each iteration in which the episode count reached the next multiple of the evaluation frequency, and
reports that evaluation to the trial (one ``trial.report`` per evaluation, step = evaluation index). A pruned
trial stops at the first ``on_step`` of the next iteration (SB3's callbacks cannot stop ``learn`` between
iterations). :func:`register_samplers` installs it as rl-zoo3's ``TrialEvalCallback``; for other algorithms
(e.g. ``ppo``) it is rl-zoo3's callback unchanged.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import optuna
import rl_zoo3.exp_manager
import rl_zoo3.hyperparams_opt
from rl_zoo3.callbacks import TrialEvalCallback

from sb3_diskill.common.black_box_algorithm import BlackBoxAlgorithm

__all__ = [
    "HIDDEN_SIZES",
    "SEARCH_SPACES",
    "BlackBoxTrialEvalCallback",
    "convert_params",
    "SAMPLERS",
    "make_sampler",
    "register_samplers",
]

#: Names of the network sizes a trial may pick -> hidden layer sizes (optuna's categorical values are scalars).
HIDDEN_SIZES: dict[str, list[int]] = {
    "8x8": [8, 8],
    "16x16": [16, 16],
    "32": [32],
    "64": [64],
    "128": [128],
    "32x32": [32, 32],
    "64x64": [64, 64],
    "128x128": [128, 128],
}

# One search space per algorithm: name -> ("float", low, high) log-uniform, ("int", low, high, log) or
# ("categorical", choices). The table values each range must contain are in the comments
# (tables tab:hyperparams_ablation_bbrl_ours, tab:Reacher_bbrl_ours, tab:hyperparams_extended_TT_bbrl_ours,
# tab:hyperparams_hopper_jump, tab:BoxP_bbrl_ours, tab:minigolf_bbrl_ours, tab:hypparams_svsl; test_zoo_tools checks
# that every YAML value lies inside).
_LEARNING_RATE = ("float", 1e-5, 3e-3)  # 3e-4 and 1e-4 in every table
_DISKILL: dict[str, tuple[Any, ...]] = {
    "alpha": ("float", 1e-5, 1e-1),  # 1e-4 (MG, BPO lin), 1e-3 (TT, TT-H, bandit), 1e-2 (5LR, HJ, BPO)
    "beta": ("float", 0.1, 128.0),  # 0.5 (TT-H, bandit), 1 (MG), 4 (TT), 8 (5LR, HJ), 64 (BPO)
    "num_experts": ("int", 2, 16, False),  # 3 (HJ), 4 (bandit), 5 (TT), 10
    "samples_per_expert": ("int", 10, 300, True),  # 25 (5LR, bandit), 50, 80 (HJ); 100 (released HJ), 260 (TT V3)
    "context_batch_size": ("categorical", [500, 1000, 2000, 5000]),  # 500 (bandit), 1000 (HJ), 5000
    "mean_bound": ("float", 5e-3, 0.5),  # 0.01 (MG lin), 0.05
    "cov_bound": ("float", 1e-4, 0.1),  # 5e-4 (5LR lin), 1e-3, 5e-3
    "learning_rate": _LEARNING_RATE,
    "critic_learning_rate": _LEARNING_RATE,
    "context_learning_rate": _LEARNING_RATE,
    "expert_hidden_sizes": ("categorical", ["32", "64", "128", "32x32", "64x64", "128x128"]),  # [32] bandit
    "critic_hidden_sizes": ("categorical", ["8x8", "16x16", "32x32", "64x64"]),  # [8, 8], [32, 32], [64, 64]
    "context_hidden_sizes": ("categorical", ["8x8", "16x16", "32x32"]),  # [16, 16] in every table
}
#: Search space of each algorithm (see the module docstring); LinDi-SkilL has linear experts (no expert network).
SEARCH_SPACES: dict[str, dict[str, tuple[Any, ...]]] = {
    "diskill": _DISKILL,
    "lindiskill": {key: value for key, value in _DISKILL.items() if key != "expert_hidden_sizes"},
    "bbrl": {
        "samples_per_iteration": ("int", 50, 1000, True),  # 100 (bandit), 200 (HJ), 209 (TT), 240 (5LR), 500 (BPO)
        "mean_bound": ("float", 5e-3, 0.5),  # 0.05, 0.1 (HJ)
        "cov_bound": ("float", 1e-4, 0.1),  # 5e-4 (TT-H, BPO), 1e-3, 5e-3 (5LR), 0.05 (HJ)
        "learning_rate": _LEARNING_RATE,
        "critic_learning_rate": _LEARNING_RATE,
        "expert_hidden_sizes": _DISKILL["expert_hidden_sizes"],  # [32] (TT, bandit), [32, 32], [64, 64], [128, 128]
        "critic_hidden_sizes": _DISKILL["critic_hidden_sizes"],  # [32, 32], [64, 64] (HJ)
    },
    "svsl": {
        "alpha": ("float", 1e-5, 1e-1),  # 1e-4
        "beta": ("float", 0.1, 128.0),  # 0.5
        "expert_kl_bound": ("float", 1e-3, 0.1),  # 0.01
        "context_kl_bound": ("float", 1e-3, 0.1),  # 0.01
        "samples_per_component": ("int", 20, 500, True),  # 50 (bandit), 200
        "max_components": ("int", 2, 30, False),  # 4 (bandit), 20
        "add_component_every": ("int", 10, 2000, True),  # 20 (bandit), 1000
        "fine_tune_every": ("int", 2, 200, True),  # 5 (bandit), 50
    },
}


def _suggest(trial: optuna.Trial, name: str, space: tuple[Any, ...]) -> Any:
    kind = space[0]
    if kind == "float":
        return trial.suggest_float(name, space[1], space[2], log=True)
    if kind == "int":
        return trial.suggest_int(name, space[1], space[2], log=space[3])
    if kind == "categorical":
        return trial.suggest_categorical(name, space[1])
    raise ValueError(f"unknown search-space kind {kind!r} of {name!r}; expected 'float', 'int' or 'categorical'")


def convert_params(params: dict[str, Any]) -> dict[str, Any]:
    """Constructor arguments from a trial's parameters (``trial.params``): network size names become lists.

    It is our entry of rl-zoo3's ``HYPERPARAMS_CONVERTER`` (used by ``--storage/--study-name/--trial-id``).

    :param params: parameter name -> sampled value
    :return: keyword arguments of the algorithm
    :raises ValueError: for a network size name not in :data:`HIDDEN_SIZES`
    """
    converted = dict(params)
    for key, value in params.items():
        if key.endswith("_hidden_sizes") and isinstance(value, str):
            if value not in HIDDEN_SIZES:
                raise ValueError(f"params[{key!r}] must be one of {sorted(HIDDEN_SIZES)}, got {value!r}")
            converted[key] = list(HIDDEN_SIZES[value])
    return converted


def _sample(algo: str, trial: optuna.Trial) -> dict[str, Any]:
    return convert_params({name: _suggest(trial, name, space) for name, space in SEARCH_SPACES[algo].items()})


def make_sampler(algo: str) -> Callable[[optuna.Trial, int, int, dict[str, Any]], dict[str, Any]]:
    """rl-zoo3's sampler for ``algo``: ``sampler(trial, n_actions, n_envs, additional_args)`` draws the
    constructor arguments of :data:`SEARCH_SPACES` ``[algo]`` (the other three arguments are unused: the
    algorithms batch their episodes themselves and the parameter space needs no sizing).

    :param algo: a key of :data:`SEARCH_SPACES`
    :return: the sampler
    """
    if algo not in SEARCH_SPACES:
        raise ValueError(f"algo must be one of {sorted(SEARCH_SPACES)}, got {algo!r}")

    def sampler(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict[str, Any]) -> dict[str, Any]:
        return _sample(algo, trial)

    sampler.__name__ = sampler.__qualname__ = f"sample_{algo}_params"
    sampler.__doc__ = f"Sample {algo} hyperparameters (``SEARCH_SPACES[{algo!r}]``); rl-zoo3's sampler signature."
    return sampler


#: rl-zoo3 name -> sampler (registered into rl-zoo3's ``HYPERPARAMS_SAMPLER`` by :func:`register_samplers`)
SAMPLERS = {algo: make_sampler(algo) for algo in ("diskill", "lindiskill", "bbrl", "svsl")}


class BlackBoxTrialEvalCallback(TrialEvalCallback):
    """rl-zoo3's ``TrialEvalCallback``, evaluating black-box algorithms once per iteration (module docstring).

    For a :class:`~sb3_diskill.common.black_box_algorithm.BlackBoxAlgorithm` an evaluation falls due when the
    episode count reaches a multiple of ``eval_freq`` and runs at the end of that iteration (after the policy
    update); for any other model the callback is rl-zoo3's. Same arguments as ``TrialEvalCallback``.
    """

    def _init_callback(self) -> None:
        super()._init_callback()
        self._black_box = isinstance(self.model, BlackBoxAlgorithm)
        self._due = False

    def _on_step(self) -> bool:
        if not self._black_box:
            return super()._on_step()
        if self.is_pruned:  # decided at the end of the previous iteration
            return False
        if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
            self._due = True
        return True

    def _on_rollout_end(self) -> None:
        if not (self._black_box and self._due):
            return
        self._due = False
        eval_freq = self.eval_freq
        self.eval_freq = 1  # EvalCallback._on_step evaluates when n_calls % eval_freq == 0
        try:
            super(TrialEvalCallback, self)._on_step()  # EvalCallback's evaluation, logging and best model
        finally:
            self.eval_freq = eval_freq
        self.eval_idx += 1
        self.trial.report(self.last_mean_reward, self.eval_idx)
        if self.trial.should_prune():
            self.is_pruned = True


def register_samplers() -> None:
    """Add our samplers and converters to rl-zoo3's tables and install :class:`BlackBoxTrialEvalCallback`.

    Idempotent. ``rl_zoo3.exp_manager`` reads ``HYPERPARAMS_SAMPLER``/``HYPERPARAMS_CONVERTER`` (the dicts of
    ``rl_zoo3.hyperparams_opt``) and its module-level ``TrialEvalCallback`` when ``-optimize`` runs.
    """
    # rl-zoo3's dicts, typed (inferred) with the signatures of its own samplers and converters
    samplers: dict[str, Any] = rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER
    converters: dict[str, Any] = rl_zoo3.hyperparams_opt.HYPERPARAMS_CONVERTER
    for algo, sampler in SAMPLERS.items():
        samplers[algo] = sampler
        converters[algo] = convert_params
    rl_zoo3.exp_manager.TrialEvalCallback = BlackBoxTrialEvalCallback  # type: ignore[misc]  # replaces rl-zoo3's class
