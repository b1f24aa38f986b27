"""What to run: the algorithms, their rl-zoo3 hyperparameters and one :class:`RunSpec` per (algorithm, task, seed)."""

from __future__ import annotations

import argparse
import ast
import copy
import importlib
import inspect
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import yaml
from stable_baselines3.common.base_class import BaseAlgorithm

import sb3_diskill_envs  # noqa: F401  (registers the diskill/ envs)
from sb3_diskill.evaluate.paths import resolve_inside
from sb3_diskill.evaluate.step_based import STEP_BASED_ALGOS, VEC_ENV_KEYS, horizon_of, step_twin
from sb3_diskill.zoo import VARIANTS

#: algorithm name -> (class "module:Name", policy; None: the YAML's or the class's first alias)
ALGOS: dict[str, tuple[str, str | None]] = {
    "diskill": ("sb3_diskill.diskill.diskill:DiSkilL", "MPPolicy"),
    "lindiskill": ("sb3_diskill.diskill.diskill:DiSkilL", "LinearMPPolicy"),
    "bbrl": ("sb3_diskill.bbrl.bbrl:BBRL", "MPPolicy"),
    "svsl": ("sb3_diskill.svsl:SVSL", None),
    # the TT ablations of the paper's "ACL Benefits" (sb3_diskill.zoo.ABLATIONS): Di-SkilL's YAML entry, then these
    "diskill_v2": ("sb3_diskill.diskill.diskill:DiSkilL", "MPPolicy"),
    "diskill_v3": ("sb3_diskill.diskill.diskill:DiSkilL", "MPPolicy"),
    # sample reuse (issue 37, sb3_diskill.zoo.SAMPLE_REUSE): the algorithm's YAML entry, then these
    "diskill_reuse": ("sb3_diskill.diskill.diskill:DiSkilL", "MPPolicy"),
    "bbrl_reuse": ("sb3_diskill.bbrl.bbrl:BBRL", "MPPolicy"),
    # replanning (issue 38, sb3_diskill.zoo.REPLANNING): the algorithm's YAML entry on the task with a replan schedule
    "diskill_replan": ("sb3_diskill.diskill.diskill:DiSkilL", "MPPolicy"),
    "bbrl_replan": ("sb3_diskill.bbrl.bbrl:BBRL", "MPPolicy"),
    # step-based, on the task's step-based twin (sb3_diskill.evaluate.step_based): hyperparams/ppo.yml's entry of it
    **STEP_BASED_ALGOS,
}
#: YAML files tried per algorithm, in order (hyperparams/<name>.yml)
HYPERPARAM_FILES: dict[str, tuple[str, ...]] = {
    "lindiskill": ("lindiskill", "diskill"),
    "diskill_v2": ("diskill",),
    "diskill_v3": ("diskill",),
    "diskill_reuse": ("diskill",),
    "bbrl_reuse": ("bbrl",),
    "diskill_replan": ("diskill",),
    "bbrl_replan": ("bbrl",),
}
#: rl-zoo3 keys that are not constructor arguments (a black-box algorithm runs on one env, unwrapped)
ZOO_ONLY_KEYS = frozenset(
    ("n_envs", "normalize", "normalize_kwargs", "env_wrapper", "vec_env_wrapper", "frame_stack", "callback")
    + ("monitor_kwargs",)
)
#: keys handled here rather than passed to the constructor
SPECIAL_KEYS = frozenset({"n_timesteps", "policy", "env_kwargs"})
#: constructor arguments this script sets itself
RESERVED_KEYS = frozenset({"env", "seed", "tensorboard_log", "verbose", "_init_setup_model"})
#: the package's rl-zoo3 YAMLs (a repo-level ``hyperparams/`` folder where the package has none)
DEFAULT_HYPERPARAMS_DIR = next(
    (d for d in (Path(__file__).parents[1] / "hyperparams", Path(__file__).parents[2] / "hyperparams") if d.is_dir()),
    Path(__file__).parents[1] / "hyperparams",
)


# ------------------------------------------------------------------------------ hyperparameters
def load_algo_class(algo: str) -> type[BaseAlgorithm]:
    """The algorithm class of a name in :data:`ALGOS` (imported lazily: SVSL may not exist yet)."""
    if algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; expected one of {sorted(ALGOS)}")
    module_name, class_name = ALGOS[algo][0].split(":")
    try:
        return getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError) as error:
        raise ValueError(f"algorithm {algo!r} is not available: {module_name}.{class_name} ({error})") from error


def read_hyperparams(algo: str, env_id: str, directory: Path) -> tuple[dict[str, Any], str]:
    """The YAML entry of ``env_id`` (else ``default``) in ``<directory>/<algo>.yml``.

    :return: a copy of the entry ({} if there is none) and where it came from (for the log)
    """
    for name in HYPERPARAM_FILES.get(algo, (algo,)):
        path = directory / f"{name}.yml"
        if not path.is_file():
            continue
        with open(path) as f:
            content = yaml.safe_load(f) or {}
        if not isinstance(content, dict):
            raise ValueError(f"{path} must map env ids to hyperparameter dicts, got {type(content).__name__}")
        for key in (env_id, "default"):
            if key in content:
                return dict(content[key] or {}), f"{path} [{key}]"
        return {}, f"{path} has neither {env_id!r} nor 'default': constructor defaults"
    files = ", ".join(f"{directory / n}.yml" for n in HYPERPARAM_FILES.get(algo, (algo,)))
    return {}, f"{files} not found: constructor defaults"


def apply_variant(hyperparams: dict[str, Any], variant: dict[str, Any]) -> dict[str, Any]:
    """An entry's hyperparameters with a variant's settings on top (:data:`sb3_diskill.zoo.VARIANTS`): its values
    replace the entry's, except ``env_kwargs``, which is merged into the entry's (a replanning variant adds
    ``replan`` to the task's keyword arguments and keeps the others).

    :param hyperparams: the YAML entry (not changed)
    :param variant: the variant's settings
    :return: the variant's hyperparameters
    """
    variant = copy.deepcopy(variant)  # the runs' settings share nothing with the zoo's constants
    merged = {**hyperparams, **variant}
    if "env_kwargs" in variant:
        merged["env_kwargs"] = {**(hyperparams.get("env_kwargs") or {}), **variant["env_kwargs"]}
    return merged


def parse_value(text: str) -> Any:
    """A Python literal if it parses as one, else the string itself."""
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def parse_overrides(items: Sequence[str]) -> dict[str | None, dict[str, Any]]:
    """``key=value`` / ``key:value`` / ``algo.key=value`` -> {algo or None: {key: value}}."""
    overrides: dict[str | None, dict[str, Any]] = {}
    for item in items:
        sep = "=" if "=" in item else ":"
        key, _, value = item.partition(sep)
        if not key or not _:
            raise ValueError(f"--hyperparams-overrides entries must be key=value (or key:value), got {item!r}")
        scope, _, name = key.rpartition(".")
        if scope and scope not in ALGOS:
            raise ValueError(f"override {item!r}: unknown algorithm {scope!r}; expected one of {sorted(ALGOS)}")
        overrides.setdefault(scope or None, {})[name] = parse_value(value)
    return overrides


def constructor_keys(cls: type[BaseAlgorithm]) -> set[str]:
    return set(inspect.signature(cls.__init__).parameters) - {"self", "policy"} - RESERVED_KEYS


@dataclass
class RunSpec:
    """Everything one run needs (picklable: sent to a worker process or a Ray task)."""

    algo: str
    env_id: str
    seed: int
    budget: int
    eval_freq: int
    n_eval_contexts: int
    run_dir: str
    policy: str
    hyperparams: dict[str, Any] = field(default_factory=dict)
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    hyperparams_source: str = ""
    tensorboard: bool = True
    analysis_freq: int = 100
    threads: int = 1
    verbose: int = 0
    #: contexts of each evaluation whose diversity is measured (0: none; BlackBoxEvalCallback)
    n_diversity_contexts: int = 100
    #: continue from the run folder's checkpoint.zip where there is one
    resume: bool = False
    #: continue a finished run (summary.json, model.zip) of a smaller budget from its final model and
    #: final_state.json to ``budget`` (``evaluate --extend``; implies ``resume``)
    extend: bool = False
    #: at most this many seconds of wall time between two checkpoints
    checkpoint_interval: float = 600.0
    #: ``time.time()`` at which the run checkpoints and pauses (None: no limit)
    deadline: float | None = None
    #: pause once this many episodes are done (None: never; simulator steps for a step-based run)
    pause_at: int | None = None
    #: a step-based run's training envs (rl-zoo3's ``n_envs``, ``normalize``, ``normalize_kwargs``); {}: black-box
    vec_env: dict[str, Any] = field(default_factory=dict)


def run_dir_of(out: Path, algo: str, env_id: str, seed: int) -> Path:
    """``<out>/<algo>/<env id>/seed_<k>``; a ValueError if that resolves outside ``out`` (``..``, an absolute id).

    :param out: the output folder
    :param algo: the algorithm's name
    :param env_id: the env id (``:`` becomes ``_``)
    :param seed: the seed
    :return: the run folder
    """
    relative = Path(algo) / env_id.replace(":", "_") / f"seed_{seed}"
    resolve_inside(out, relative, f"the run folder of {algo} on {env_id!r}")
    return out / relative


def check_env_id(env_id: str) -> None:
    """Raise a ValueError unless ``env_id`` is a registered gymnasium id (after importing our envs).

    :param env_id: env id given on the command line
    """
    try:
        gym.spec(env_id)
    except gym.error.Error as error:
        ours = ", ".join(sorted(key for key in gym.registry if key.startswith("diskill/")))
        raise ValueError(f"--envs {env_id}: {error}; the package's ids: {ours}") from error


def episodes_per_iteration(cls: type[BaseAlgorithm], hyperparams: dict[str, Any]) -> int | None:
    """Episodes of one iteration of ``cls`` with ``hyperparams`` (constructor defaults otherwise).

    :param cls: the algorithm class
    :param hyperparams: its constructor arguments from the YAML and the overrides
    :return: K x n for DiSkilL, ``samples_per_iteration`` for BBRL; None where it varies (SVSL)
    """
    defaults = {
        name: parameter.default
        for name, parameter in inspect.signature(cls.__init__).parameters.items()
        if parameter.default is not inspect.Parameter.empty
    }
    values = {**defaults, **hyperparams}
    if "num_experts" in values and "samples_per_expert" in values:
        return int(values["num_experts"]) * int(values["samples_per_expert"])
    if "samples_per_iteration" in values:
        return int(values["samples_per_iteration"])
    return None


#: the evaluation defaults of large budgets (the paper's protocol): contexts per evaluation, of them for diversity
EVAL_CONTEXTS, DIVERSITY_CONTEXTS = 500, 100
#: budget episodes per default evaluation context: below 200 x 500 = 100,000 episodes the defaults shrink with the
#: budget. Measured (CPU time, Reacher5L-v0, diskill at the YAML's settings): training 9.4 ms an episode, an
#: evaluation 5 ms a context plus 45 ms a diversity context, i.e. 14 ms a context at one diversity context in five;
#: with the ~11 evaluations of the default --eval-freq (budget / 10) that is 11 x 14 / 200 = 0.8 ms a budget
#: episode, about 8% of training (BBRL: 4 ms a context, diversity nearly free, 5.4 ms an episode of training: 4%)
EPISODES_PER_EVAL_CONTEXT = 200
#: the fewest default contexts per evaluation (tiny budgets: a final value of fewer would say little)
MIN_EVAL_CONTEXTS = 10


def default_eval_contexts(budget: int) -> tuple[int, int]:
    """The default ``--n-eval-contexts`` and ``--n-diversity-contexts`` of a run of ``budget`` episodes.

    ``min(500, max(10, budget // 200))`` contexts per evaluation, diversity on a fifth of them (``min(100, max(2,
    budget // 1000))``): 500 and 100 from 100,000 episodes on (the campaigns' settings, unchanged), 100 and 20 at
    20,000, 10 and 2 at 2,000, so that evaluating stays under a tenth of a run (:data:`EPISODES_PER_EVAL_CONTEXT`).

    :param budget: the run's episode budget
    :return: (contexts per evaluation, contexts of them measured for diversity)
    """
    contexts = min(EVAL_CONTEXTS, max(MIN_EVAL_CONTEXTS, int(budget) // EPISODES_PER_EVAL_CONTEXT))
    return contexts, contexts * DIVERSITY_CONTEXTS // EVAL_CONTEXTS


def analysis_plot_freq(budget: int, analysis_freq: int, per_iteration: int | None) -> int:
    """The ``plot_freq`` of a run's :class:`~sb3_diskill.callbacks.tensorboard.TensorBoardAnalysisCallback`:
    ``analysis_freq``, or 0 (no Figure 2 plots) where the run has fewer iterations than that.

    Such a run would draw its plots only once, when ``learn`` ends, and they cost a short run much of its time
    (Di-SkilL on Reacher5L-v0: about 5 s CPU for the four plots, a quarter of the training of 2000 episodes); a
    campaign's runs (hundreds of iterations) keep every plot. Where the episodes per iteration vary (None: SVSL),
    ``analysis_freq`` stays.

    :param budget: the run's episodes
    :param analysis_freq: ``--analysis-freq`` (iterations between two plots; <= 0: none)
    :param per_iteration: the algorithm's episodes per iteration (:func:`episodes_per_iteration`)
    :return: iterations between two plots (0: none)
    """
    if per_iteration and analysis_freq > 0 and -(-int(budget) // int(per_iteration)) < analysis_freq:
        return 0
    return int(analysis_freq)


def _evaluation_settings(
    algo: str,
    env_id: str,
    cls: type,
    hyperparams: dict[str, Any],
    budget: int,
    args: argparse.Namespace,
    log: Callable[[str], None],
) -> tuple[int, int, int]:
    """A run's evaluation frequency (a multiple of its iteration) and contexts (the budget's defaults where not given);
    logs what follows the budget, and where a run is too short for the ``--analysis-freq`` plots
    (:func:`analysis_plot_freq`).

    :return: ``eval_freq``, ``n_eval_contexts``, ``n_diversity_contexts``
    """
    step_based = algo in STEP_BASED_ALGOS
    eval_freq = args.eval_freq if args.eval_freq is not None else max(int(budget) // 10, 1)
    per_iteration = episodes_per_iteration(cls, hyperparams)
    if per_iteration is not None and eval_freq > per_iteration and eval_freq % per_iteration:
        # evaluations run at iteration ends: a multiple of the iteration keeps the checkpoints evenly spaced
        # (at most one iteration apart, every iteration is evaluated anyway)
        aligned = round(eval_freq / per_iteration) * per_iteration
        log(f"{algo} on {env_id}: eval_freq {eval_freq} -> {aligned} (a multiple of {per_iteration} episodes)")
        eval_freq = aligned
    # None: not given; the budget's default (a resumed or extended run keeps its own: cli.main)
    n_eval, n_diversity = default_eval_contexts(int(budget))
    given_eval = getattr(args, "n_eval_contexts", None)
    given_diversity = getattr(args, "n_diversity_contexts", None)
    if given_eval is None or given_diversity is None:
        log(
            f"{algo} on {env_id}: {n_eval if given_eval is None else given_eval} contexts per evaluation, "
            f"diversity on {n_diversity if given_diversity is None else given_diversity} "
            f"(the defaults of a budget of {int(budget)} episodes where not given)"
        )
    if not args.no_tensorboard and not step_based and args.analysis_freq > 0 and per_iteration:
        iterations = -(-int(budget) // per_iteration)
        if not analysis_plot_freq(int(budget), args.analysis_freq, per_iteration):
            log(
                f"{algo} on {env_id}: {iterations} iterations, fewer than --analysis-freq {args.analysis_freq}"
                f": no Figure 2 plots in TensorBoard (--analysis-freq {iterations} draws them at the end)"
            )
    n_eval = n_eval if given_eval is None else int(given_eval)
    n_diversity = n_diversity if given_diversity is None else int(given_diversity)
    return int(eval_freq), n_eval, n_diversity


def build_specs(args: argparse.Namespace, log: Callable[[str], None]) -> list[RunSpec]:
    """Resolve hyperparameters and check them against the constructors, before anything starts."""
    overrides = parse_overrides(args.hyperparams_overrides or [])
    for env_id in args.envs:
        check_env_id(env_id)
    classes = {algo: load_algo_class(algo) for algo in args.algos}
    unscoped = dict(overrides.get(None, {}))
    unused = set(unscoped)
    specs = []
    for algo in args.algos:
        cls = classes[algo]
        valid = constructor_keys(cls)
        for key in list(unscoped):
            if key in valid or key in SPECIAL_KEYS or key == "policy_kwargs":
                unused.discard(key)
        for env_id in args.envs:
            step_based = algo in STEP_BASED_ALGOS
            yaml_id = step_twin(env_id) if step_based else env_id  # PPO's entry is its twin's
            hyperparams, source = read_hyperparams(algo, yaml_id, Path(args.hyperparams_dir))
            log(f"{algo} on {env_id}: hyperparameters from {source}" + (f" (runs on {yaml_id})" if step_based else ""))
            dropped = sorted((ZOO_ONLY_KEYS - (VEC_ENV_KEYS if step_based else frozenset())) & set(hyperparams))
            if dropped:
                log(f"{algo} on {env_id}: ignoring rl-zoo3-only keys {dropped}")
            for key in dropped:
                hyperparams.pop(key)
            if algo in VARIANTS:
                log(f"{algo} on {env_id}: the variant's settings {VARIANTS[algo]} (same episode budget)")
                hyperparams = apply_variant(hyperparams, VARIANTS[algo])
            hyperparams.update({k: v for k, v in unscoped.items() if k in valid or k in SPECIAL_KEYS})
            hyperparams.update(overrides.get(algo, {}))
            vec_env = {key: hyperparams.pop(key) for key in sorted(VEC_ENV_KEYS & set(hyperparams)) if step_based}
            n_timesteps = hyperparams.pop("n_timesteps", None)
            if step_based and n_timesteps is not None:
                n_timesteps = int(n_timesteps) // horizon_of(yaml_id)  # the YAML counts steps, budgets count episodes
            budget = args.budget if args.budget is not None else n_timesteps
            if budget is None:
                raise ValueError(f"{algo} on {env_id}: give --budget (the YAML has no n_timesteps)")
            policy = hyperparams.pop("policy", None) or ALGOS[algo][1]
            if ALGOS[algo][1] is not None and algo == "lindiskill":
                policy = ALGOS[algo][1]  # LinDi-SkilL is DiSkilL with linear experts, whatever diskill.yml says
            if policy is None:
                policy = next(iter(getattr(cls, "policy_aliases", {}) or {"MlpPolicy": None}))
            env_kwargs = dict(hyperparams.pop("env_kwargs", None) or {})
            unknown = sorted(set(hyperparams) - valid - {"policy_kwargs"})
            if unknown:
                raise ValueError(
                    f"{algo} on {env_id}: unknown hyperparameters {unknown} ({source}); "
                    f"{cls.__name__} accepts {sorted(valid)}"
                )
            eval_freq, n_eval, n_diversity = _evaluation_settings(
                algo, env_id, cls, hyperparams, int(budget), args, log
            )
            for seed in range(args.seed_offset, args.seed_offset + args.seeds):
                specs.append(
                    RunSpec(
                        algo=algo,
                        env_id=env_id,
                        seed=seed,
                        budget=int(budget),
                        eval_freq=int(eval_freq),
                        n_eval_contexts=n_eval,
                        run_dir=str(run_dir_of(Path(args.out), algo, env_id, seed)),
                        policy=policy,
                        hyperparams=hyperparams,
                        env_kwargs=env_kwargs,
                        hyperparams_source=source,
                        tensorboard=not args.no_tensorboard,
                        analysis_freq=args.analysis_freq,
                        threads=args.threads,
                        verbose=args.verbose,
                        n_diversity_contexts=n_diversity,
                        resume=bool(getattr(args, "resume", False) or getattr(args, "extend", False)),
                        extend=bool(getattr(args, "extend", False)),
                        checkpoint_interval=float(getattr(args, "checkpoint_interval", 600.0)),
                        vec_env=vec_env,
                    )
                )
    if unused:
        raise ValueError(f"overrides {sorted(unused)} are accepted by none of {list(args.algos)}")
    return specs
