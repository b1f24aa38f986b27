"""``python -m sb3_diskill.evaluate``: N seeds x algorithms x tasks, evaluated with the paper's protocol and aggregated.

Every run trains one algorithm on one task with one seed for ``--budget`` episodes and evaluates it
every ``--eval-freq`` episodes with :class:`~sb3_diskill.common.evaluation.BlackBoxEvalCallback`
(contexts from p(c), expert sampled from the gating, the expert's mean executed). A run writes to
``<out>/<algo>/<env id>/seed_<k>/``: ``evaluations.npz`` (SB3's EvalCallback layout plus ``successes``),
``tb/`` (TensorBoard events and ``progress.csv``; hyperparameters in the HPARAMS tab, per-expert scalars
``experts/*``, the Figure 2 plots every ``--analysis-freq`` iterations), ``model.zip``, ``config.json``
(what was run) and ``summary.json`` (when it finished; a run with one is skipped unless ``--overwrite``).
Each run prints a progress line every 10% of its budget. ``--eval-freq`` is rounded to a multiple of the
algorithm's episodes per iteration (evaluations happen at iteration ends), so checkpoints are evenly spaced.

Runs are executed in parallel local processes (spawned, one run per process, one torch thread and one
simulation thread each), or on a Ray cluster with ``--ray-address`` (``auto``, ``ray://host:port`` or
``local`` to start one here; Ray is the optional extra ``sb3-diskill[ray]``; the package must be
importable on the cluster's nodes, and the run folders come back to this machine, so no shared file
system is needed; ``auto`` needs a running cluster, ``ray start --head``). ``--workers 0`` runs everything in
this process, one after another.

Hyperparameters: the entry of the env id in ``sb3_diskill/hyperparams/<algo>.yml`` (rl-zoo3 format;
the ``default`` entry otherwise; ``lindiskill`` falls back to ``diskill.yml`` with ``LinearMPPolicy``),
then ``--budget`` (replaces ``n_timesteps``) and ``--hyperparams-overrides key=value`` (or rl-zoo3's
``key:value``; ``algo.key=value`` for one algorithm only). Without a YAML the algorithm's constructor
defaults are used, and the log says so.

Aggregation (also alone with ``--aggregate-only``): IQM over seeds with 95% stratified bootstrap
confidence intervals (rliable) per (algorithm, task, checkpoint), written to ``<out>/results.md``
(final checkpoint, then every checkpoint), ``<out>/results.csv`` and ``<out>/learning_curves.png``.

Example::

    python -m sb3_diskill.evaluate --algos diskill bbrl --envs diskill/Reacher5L-v0 --seeds 3 \\
        --budget 200000 --eval-freq 10000 --out results/reacher
"""

from __future__ import annotations

import argparse
import ast
import csv
import importlib
import inspect
import json
import multiprocessing as mp
import os
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from stable_baselines3.common.callbacks import BaseCallback

from sb3_diskill.common.safe_io import atomic_write_bytes, atomic_write_text, resolve_inside

#: algorithm name -> (class "module:Name", policy; None: the YAML's or the class's first alias)
ALGOS: dict[str, tuple[str, str | None]] = {
    "diskill": ("sb3_diskill.diskill.diskill:DiSkilL", "MPPolicy"),
    "lindiskill": ("sb3_diskill.diskill.diskill:DiSkilL", "LinearMPPolicy"),
    "bbrl": ("sb3_diskill.bbrl.bbrl:BBRL", "MPPolicy"),
    "svsl": ("sb3_diskill.svsl:SVSL", None),
}
#: YAML files tried per algorithm, in order (hyperparams/<name>.yml)
HYPERPARAM_FILES: dict[str, tuple[str, ...]] = {"lindiskill": ("lindiskill", "diskill")}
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
    (d for d in (Path(__file__).parent / "hyperparams", Path(__file__).parents[1] / "hyperparams") if d.is_dir()),
    Path(__file__).parent / "hyperparams",
)


# ------------------------------------------------------------------------------------ logging
class RunLog:
    """Print and append to ``<out>/evaluate.log``."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)

    def __call__(self, message: str) -> None:
        line = f"[{time.strftime('%H:%M:%S')}] {message}"
        print(line, flush=True)
        if self.path is not None:
            with open(self.path, "a") as f:
                f.write(line + "\n")


# ------------------------------------------------------------------------------ hyperparameters
def load_algo_class(algo: str) -> type:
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


def constructor_keys(cls: type) -> set[str]:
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
    import gymnasium as gym

    import sb3_diskill_envs  # noqa: F401  (registers the diskill/ envs)

    try:
        gym.spec(env_id)
    except gym.error.Error as error:
        ours = ", ".join(sorted(key for key in gym.registry if key.startswith("diskill/")))
        raise ValueError(f"--envs {env_id}: {error}; the package's ids: {ours}") from error


def episodes_per_iteration(cls: type, hyperparams: dict[str, Any]) -> int | None:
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
            hyperparams, source = read_hyperparams(algo, env_id, Path(args.hyperparams_dir))
            log(f"{algo} on {env_id}: hyperparameters from {source}")
            dropped = sorted(ZOO_ONLY_KEYS & set(hyperparams))
            if dropped:
                log(f"{algo} on {env_id}: ignoring rl-zoo3-only keys {dropped}")
            for key in dropped:
                hyperparams.pop(key)
            hyperparams.update({k: v for k, v in unscoped.items() if k in valid or k in SPECIAL_KEYS})
            hyperparams.update(overrides.get(algo, {}))
            n_timesteps = hyperparams.pop("n_timesteps", None)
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
            eval_freq = args.eval_freq if args.eval_freq is not None else max(int(budget) // 10, 1)
            per_iteration = episodes_per_iteration(cls, hyperparams)
            if per_iteration is not None and eval_freq > per_iteration and eval_freq % per_iteration:
                # evaluations run at iteration ends: a multiple of the iteration keeps the checkpoints evenly spaced
                # (at most one iteration apart, every iteration is evaluated anyway)
                aligned = round(eval_freq / per_iteration) * per_iteration
                log(f"{algo} on {env_id}: eval_freq {eval_freq} -> {aligned} (a multiple of {per_iteration} episodes)")
                eval_freq = aligned
            for seed in range(args.seed_offset, args.seed_offset + args.seeds):
                specs.append(
                    RunSpec(
                        algo=algo,
                        env_id=env_id,
                        seed=seed,
                        budget=int(budget),
                        eval_freq=int(eval_freq),
                        n_eval_contexts=args.n_eval_contexts,
                        run_dir=str(run_dir_of(Path(args.out), algo, env_id, seed)),
                        policy=policy,
                        hyperparams=hyperparams,
                        env_kwargs=env_kwargs,
                        hyperparams_source=source,
                        tensorboard=not args.no_tensorboard,
                        analysis_freq=args.analysis_freq,
                        threads=args.threads,
                        verbose=args.verbose,
                    )
                )
    if unused:
        raise ValueError(f"overrides {sorted(unused)} are accepted by none of {list(args.algos)}")
    return specs


# ------------------------------------------------------------------------------------ one run
def _limit_threads(threads: int) -> None:
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, str(threads))


def _materialize(hyperparams: dict[str, Any]) -> dict[str, Any]:
    """rl-zoo3 conventions: ``policy_kwargs`` given as a string is read as a Python expression, but not ``eval``'d:
    only literals, ``dict``/``list``/``tuple`` and torch's activation and optimiser classes are allowed
    (:func:`~sb3_diskill.common.safe_io.eval_policy_kwargs`); ``"lin_<x>"`` is a linear schedule from x to 0 (SB3's
    ``LinearSchedule``, which a saved model describes in plain data for ``load(safe=True)``)."""
    from stable_baselines3.common.utils import LinearSchedule

    from sb3_diskill.common.safe_io import eval_policy_kwargs

    kwargs = dict(hyperparams)
    if isinstance(kwargs.get("policy_kwargs"), str):
        kwargs["policy_kwargs"] = eval_policy_kwargs(kwargs["policy_kwargs"])
    for key, value in kwargs.items():
        if isinstance(value, str) and value.startswith("lin_"):
            kwargs[key] = LinearSchedule(float(value[len("lin_") :]), 0.0, 1.0)  # progress_remaining * x
    return kwargs


def make_env(env_id: str, env_kwargs: dict[str, Any], threads: int) -> Any:
    """``gym.make`` with ``num_threads=threads`` where the env takes it (MuJoCo batch execution)."""
    import gymnasium as gym

    import sb3_diskill_envs  # noqa: F401  (registers the diskill/ envs)

    kwargs = dict(env_kwargs)
    try:
        creator = gym.envs.registration.load_env_creator(gym.spec(env_id).entry_point)
        if "num_threads" in inspect.signature(creator).parameters:
            kwargs.setdefault("num_threads", threads)
    except Exception:  # noqa: BLE001  (an id gym.spec cannot resolve: leave the kwargs as they are)
        pass
    return gym.make(env_id, **kwargs)


class RunProgress(BaseCallback):
    """Print one line per ``every`` share of a run's budget (at iteration ends): episodes, return, time left.

    :param label: the run's name in the lines (algorithm, task, seed)
    :param budget: the run's episodes
    :param every: share of the budget between two lines
    """

    def __init__(self, label: str, budget: int, every: float = 0.1) -> None:
        super().__init__()
        self.label = label
        self.budget = int(budget)
        self.step = max(int(self.budget * every), 1)
        self._next = self.step
        self._start = 0.0

    def _on_training_start(self) -> None:
        self._start = time.perf_counter()
        self._next = self.model.num_timesteps + self.step

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        done = self.model.num_timesteps
        if done < self._next:
            return
        self._next = (done // self.step + 1) * self.step
        elapsed = time.perf_counter() - self._start
        left = elapsed * max(self.budget - done, 0) / max(done, 1)
        returns = [info["r"] for info in self.model.ep_info_buffer]
        success = self.model.ep_success_buffer
        print(
            f"[{time.strftime('%H:%M:%S')}] {self.label}: {min(done / self.budget, 1):4.0%} ({done}/{self.budget} "
            f"episodes), return {np.mean(returns) if returns else float('nan'):.4g}, success "
            f"{np.mean(success) if success else float('nan'):.2f}, {elapsed:.0f} s, ~{left:.0f} s left",
            flush=True,
        )


def run_one(spec: dict[str, Any]) -> dict[str, Any]:
    """Train and evaluate one (algorithm, task, seed); returns the summary (also written to summary.json)."""
    _limit_threads(spec["threads"])
    import torch as th

    th.set_num_threads(spec["threads"])
    from stable_baselines3.common.callbacks import CallbackList
    from stable_baselines3.common.logger import configure

    from sb3_diskill.common.evaluation import BlackBoxEvalCallback
    from sb3_diskill.common.tb_callbacks import TensorBoardAnalysisCallback

    run_dir = Path(spec["run_dir"])
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / "config.json", json.dumps(spec, indent=2, default=str))
    (run_dir / "error.txt").unlink(missing_ok=True)
    summary: dict[str, Any] = {k: spec[k] for k in ("algo", "env_id", "seed", "budget", "policy")}
    start = time.perf_counter()
    try:
        cls = load_algo_class(spec["algo"])
        env = make_env(spec["env_id"], spec["env_kwargs"], spec["threads"])
        eval_env = make_env(spec["env_id"], spec["env_kwargs"], spec["threads"])
        kwargs = _materialize(spec["hyperparams"])
        if "torch_threads" in constructor_keys(cls):
            kwargs.setdefault("torch_threads", spec["threads"])  # --threads, unless the YAML or an override says
        model = cls(spec["policy"], env, seed=spec["seed"], verbose=spec["verbose"], **kwargs)
        formats = ["csv"] + (["tensorboard"] if spec["tensorboard"] else []) + (["stdout"] if spec["verbose"] else [])
        model.set_logger(configure(str(run_dir / "tb"), formats))
        eval_callback = BlackBoxEvalCallback(
            eval_env,
            n_eval_contexts=spec["n_eval_contexts"],
            eval_freq=spec["eval_freq"],
            log_path=run_dir,
            seed=spec["seed"] + 1_000_003,
            verbose=spec["verbose"],
        )
        label = f"{spec['algo']} on {spec['env_id']} seed {spec['seed']}"
        callbacks = [eval_callback, RunProgress(label, spec["budget"])]
        if spec["tensorboard"]:
            hparams = {"seed": spec["seed"], "budget": spec["budget"], "hyperparams_source": spec["hyperparams_source"]}
            callbacks.append(
                TensorBoardAnalysisCallback(plot_freq=spec["analysis_freq"], hparams=hparams, env=eval_env)
            )
        model.learn(spec["budget"], callback=CallbackList(callbacks))
        model.save(run_dir / "model")
        result = eval_callback.last_result
        summary.update(
            status="ok",
            num_timesteps=int(model.num_timesteps),
            checkpoints=len(eval_callback.evaluations_timesteps),
            final_mean_reward=result.mean_reward if result else None,
            final_success_rate=result.success_rate if result else None,
        )
    except Exception as error:  # noqa: BLE001  (one failed run must not take the others down)
        (run_dir / "error.txt").write_text(traceback.format_exc())
        summary.update(status="error", error=f"{type(error).__name__}: {error}")
    summary["wall_s"] = round(time.perf_counter() - start, 2)
    if summary["status"] == "ok":
        atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2))  # the "done" mark: whole or none
    return summary


def run_one_collect(spec: dict[str, Any]) -> dict[str, Any]:
    """:func:`run_one` in a temporary folder; the run folder's files come back in the result (for Ray)."""
    with tempfile.TemporaryDirectory(prefix="sb3_diskill_run_") as tmp:
        summary = run_one({**spec, "run_dir": tmp})
        summary["files"] = {
            str(path.relative_to(tmp)): path.read_bytes() for path in Path(tmp).rglob("*") if path.is_file()
        }
    return summary


def _write_files(run_dir: Path, files: dict[str, bytes]) -> None:
    """Write a Ray worker's files into ``run_dir``; every name must stay inside it (checked before any write).

    :param run_dir: the run folder here
    :param files: relative name -> content, from :func:`run_one_collect`
    :raises ValueError: a name that is absolute or resolves outside ``run_dir``
    """
    paths = {rel: resolve_inside(run_dir, rel, "a file name sent back by a worker") for rel in files}
    for rel, content in files.items():
        atomic_write_bytes(paths[rel], content)
    config = run_dir / "config.json"
    if config.is_file():  # the worker's temporary folder -> the run folder here
        data = json.loads(config.read_text())
        data["run_dir"] = str(run_dir)
        atomic_write_text(config, json.dumps(data, indent=2, default=str))


def _init_worker(threads: int) -> None:
    _limit_threads(threads)
    import torch as th

    th.set_num_threads(threads)


def _describe(summary: dict[str, Any]) -> str:
    head = f"{summary['algo']} on {summary['env_id']} seed {summary['seed']}"
    if summary.get("status") != "ok":
        return f"{head}: FAILED after {summary.get('wall_s', 0):.1f} s: {summary.get('error')}"
    return (
        f"{head}: {summary['num_timesteps']} episodes, {summary['checkpoints']} checkpoints, final return "
        f"{summary['final_mean_reward']:.4g}, success {summary['final_success_rate']:.3f} ({summary['wall_s']:.1f} s)"
    )


def run_experiments(
    specs: Sequence[RunSpec],
    workers: int | None = None,
    ray_address: str | None = None,
    log: Callable[[str], None] = print,
    runs_per_process: int = 1,
) -> list[dict[str, Any]]:
    """Run every spec: in local spawned processes, in this process (``workers=0``) or on Ray.

    :param specs: the runs
    :param workers: parallel processes (None: one per CPU core; 0: in this process, sequentially);
        with Ray and ``ray_address="local"``, the CPUs of the local Ray
    :param ray_address: Ray address (``auto``, ``ray://host:port``, ``local``); None: local processes.
        If Ray is already initialised, that Ray is used as it is.
    :param log: where progress goes
    :param runs_per_process: runs a local worker process executes (one after another) before it is
        replaced by a fresh one; 1 (default): every run in a fresh process, nothing carried over. Larger
        values save the process start (imports: seconds) for short runs. Python 3.10 always reuses.
    :return: one summary per run, in completion order
    """
    specs = [asdict(spec) for spec in specs]
    summaries: list[dict[str, Any]] = []
    if not specs:
        return summaries
    if ray_address is not None:
        return _run_ray(specs, workers, ray_address, log)
    if workers == 0:
        for spec in specs:
            summaries.append(run_one(spec))
            log(_describe(summaries[-1]))
        return summaries
    workers = min(len(specs), workers or os.cpu_count() or 1)
    threads = max(spec["threads"] for spec in specs)
    kwargs: dict[str, Any] = dict(max_workers=workers, mp_context=mp.get_context("spawn"))
    if sys.version_info >= (3, 11):
        kwargs["max_tasks_per_child"] = int(runs_per_process)
    log(f"running {len(specs)} runs in {workers} local processes")
    # By module path, not through __main__ (``python -m sb3_diskill.evaluate``), for the spawned workers.
    worker = importlib.import_module("sb3_diskill.evaluate").run_one
    with ProcessPoolExecutor(initializer=_init_worker, initargs=(threads,), **kwargs) as pool:
        futures = {pool.submit(worker, spec): spec for spec in specs}
        for future in as_completed(futures):
            spec = futures[future]
            try:
                summary = future.result()
            except Exception as error:  # noqa: BLE001  (the worker process itself died)
                summary = {**{k: spec[k] for k in ("algo", "env_id", "seed")}, "status": "error", "error": repr(error)}
            summaries.append(summary)
            log(_describe(summary))
    return summaries


def _run_ray(specs: list[dict[str, Any]], workers: int | None, address: str, log: Callable[[str], None]) -> list:
    try:
        import ray
    except ImportError as error:
        raise SystemExit(
            f"--ray-address needs Ray, an optional extra: pip install 'sb3-diskill[ray]' ({error})"
        ) from error
    if not ray.is_initialized():
        if address == "local":
            ray.init(num_cpus=workers or None)
        else:
            try:
                ray.init(address=address)
            except ConnectionError as error:
                raise SystemExit(
                    f"--ray-address {address}: no Ray cluster there ({error}). Start one with `ray start --head` "
                    "(then --ray-address auto), or use --ray-address local to start one inside this command"
                ) from error
    log(f"running {len(specs)} runs on Ray ({ray.cluster_resources().get('CPU', 0):g} CPUs)")
    task = ray.remote(num_cpus=1)(importlib.import_module("sb3_diskill.evaluate").run_one_collect)
    pending = {task.remote(spec): spec for spec in specs}
    summaries = []
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        spec = pending.pop(done[0])
        try:
            summary = ray.get(done[0])
        except Exception as error:  # noqa: BLE001  (a task or its node died)
            summary = {**{k: spec[k] for k in ("algo", "env_id", "seed")}, "status": "error", "error": repr(error)}
        _write_files(Path(spec["run_dir"]), summary.pop("files", {}))
        summaries.append(summary)
        log(_describe(summary))
    return summaries


# ---------------------------------------------------------------------------------- aggregation
def collect_runs(out: Path) -> dict[tuple[str, str], list[tuple[int, dict[str, np.ndarray]]]]:
    """Every run's evaluations under ``out``: (algo, env id) -> [(seed, load_evaluations(...))] by seed."""
    from sb3_diskill.common.evaluation import load_evaluations

    runs: dict[tuple[str, str], list[tuple[int, dict[str, np.ndarray]]]] = {}
    for npz in sorted(out.rglob("evaluations.npz")):
        run_dir = npz.parent
        config = run_dir / "config.json"
        if config.is_file():
            data = json.loads(config.read_text())
            algo, env_id, seed = data["algo"], data["env_id"], int(data["seed"])
        else:  # <out>/<algo>/<env id...>/seed_<k>/evaluations.npz
            parts = run_dir.relative_to(out).parts
            if len(parts) < 3 or not parts[-1].startswith("seed_"):
                continue
            algo, env_id, seed = parts[0], "/".join(parts[1:-1]), int(parts[-1][len("seed_") :])
        runs.setdefault((algo, env_id), []).append((seed, load_evaluations(npz)))
    for value in runs.values():
        value.sort(key=lambda item: item[0])
    return runs


def aggregate(
    out: Path,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
    algos: Sequence[str] | None = None,
    envs: Sequence[str] | None = None,
    log: Callable[[str], None] = print,
    backend: str = "auto",
) -> list[dict[str, Any]]:
    """IQM and bootstrap CIs over seeds per (algorithm, task, checkpoint): ``results.md``, ``results.csv``, PNG.

    Seeds of one (algorithm, task) are cut to their common number of checkpoints (a warning says so).

    :param out: the results folder
    :param reps: bootstrap replications
    :param confidence: size of the confidence intervals
    :param seed: seed of the bootstrap
    :param algos: only these algorithms (None: all found)
    :param envs: only these tasks (None: all found)
    :param log: where messages go
    :param backend: bootstrap of :func:`~sb3_diskill.common.evaluation.iqm_interval_estimates`: ``"auto"``
        (rliable where it imports), ``"rliable"`` or ``"numpy"`` (the same bootstrap, vectorised: much faster)
    :return: one row per (task, algorithm, checkpoint)
    """
    from sb3_diskill.common.evaluation import _rliable_library, iqm_interval_estimates
    from sb3_diskill.plots import plot_learning_curves

    runs = {
        key: value
        for key, value in collect_runs(out).items()
        if (algos is None or key[0] in algos) and (envs is None or key[1] in envs)
    }
    if not runs:
        raise SystemExit(f"no evaluations.npz under {out}")
    if backend == "auto":
        backend = "rliable" if _rliable_library() is not None else "numpy"
    scores: dict[str, dict[str, dict[str, Any]]] = {}  # env -> algo -> arrays
    for (algo, env_id), seeds in runs.items():
        lengths = [len(data["timesteps"]) for _, data in seeds]
        n = min(lengths)
        if len(set(lengths)) > 1:
            log(f"warning: {algo} on {env_id}: seeds have {lengths} checkpoints; using the first {n}")
        timesteps = np.asarray(seeds[0][1]["timesteps"][:n])
        if any(not np.array_equal(data["timesteps"][:n], timesteps) for _, data in seeds):
            log(f"warning: {algo} on {env_id}: checkpoint episodes differ between seeds; x = seed {seeds[0][0]}'s")
        scores.setdefault(env_id, {})[algo] = {
            "timesteps": timesteps,
            "seeds": [s for s, _ in seeds],
            "return": np.stack([data["mean_reward"][:n] for _, data in seeds]),  # (n_seeds, T)
            "success": np.stack([data["success_rate"][:n] for _, data in seeds]),
        }
    rows: list[dict[str, Any]] = []
    curves: dict[str, dict[str, dict[str, np.ndarray]]] = {}
    for env_id in sorted(scores):
        by_algo = scores[env_id]
        estimates = {
            metric: iqm_interval_estimates(
                {a: v[metric] for a, v in by_algo.items()}, reps, confidence, seed, backend=backend
            )
            for metric in ("return", "success")
        }
        for algo in sorted(by_algo, key=_algo_order):
            v = by_algo[algo]
            curve: dict[str, np.ndarray] = {"timesteps": v["timesteps"]}
            for metric, (point, interval) in estimates.items():
                curve[metric] = np.stack([point[algo], interval[algo][0], interval[algo][1]])  # (3, T)
            curves.setdefault(env_id, {})[algo] = curve
            for t, episodes in enumerate(v["timesteps"]):
                row = {
                    "env": env_id,
                    "algo": algo,
                    "checkpoint": t,
                    "episodes": int(episodes),
                    "seeds": len(v["seeds"]),
                }
                for metric in ("return", "success"):
                    row[f"{metric}_iqm"] = float(curve[metric][0, t])
                    row[f"{metric}_ci_low"] = float(curve[metric][1, t])
                    row[f"{metric}_ci_high"] = float(curve[metric][2, t])
                    row[f"{metric}_mean"] = float(v[metric][:, t].mean())
                    row[f"{metric}_std"] = float(v[metric][:, t].std())
                rows.append(row)
    _write_csv(out / "results.csv", rows)
    (out / "results.md").write_text(_markdown(out, rows, reps, confidence, backend))
    plot_learning_curves(
        curves,
        metrics=(("return", "IQM return"), ("success", "IQM success rate")),
        path=out / "learning_curves.png",
        title=f"IQM over seeds, {100 * confidence:g}% stratified bootstrap CI",
    )
    files = ", ".join(str(out / name) for name in ("results.md", "results.csv", "learning_curves.png"))
    log(f"aggregated {len(runs)} (algo, task) pairs ({backend} bootstrap, {reps} reps): {files}")
    return rows


def _algo_order(algo: str) -> tuple[int, str]:
    names = list(ALGOS)
    return (names.index(algo) if algo in names else len(names), algo)


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def _fmt(row: dict[str, Any], metric: str) -> str:
    return f"{row[f'{metric}_iqm']:.4g} [{row[f'{metric}_ci_low']:.4g}, {row[f'{metric}_ci_high']:.4g}]"


def _markdown(out: Path, rows: list[dict[str, Any]], reps: int, confidence: float, backend: str) -> str:
    ci = f"{100 * confidence:g}% CI"
    lines = [
        f"# Evaluation: {out}",
        "",
        f"IQM over seeds with {ci}s (stratified percentile bootstrap, {reps} reps, {backend}). Each checkpoint "
        "evaluates contexts from p(c), the expert sampled from the gating pi(o|c), its mean executed.",
        "",
        "## Final checkpoint",
        "",
        f"| task | algorithm | seeds | episodes | return IQM [{ci}] | success rate IQM [{ci}] |",
        "|---|---|---:|---:|---|---|",
    ]
    final: dict[tuple[str, str], dict[str, Any]] = {}
    for row in rows:
        final[(row["env"], row["algo"])] = row  # rows are in checkpoint order: the last one stays
    for (env_id, algo), row in final.items():
        cells = (env_id, algo, row["seeds"], row["episodes"], _fmt(row, "return"), _fmt(row, "success"))
        lines.append("| " + " | ".join(str(cell) for cell in cells) + " |")
    lines += ["", "## Every checkpoint"]
    for env_id, algo in final:
        lines += [
            "",
            f"### {env_id}: {algo}",
            "",
            f"| checkpoint | episodes | return IQM [{ci}] | success rate IQM [{ci}] |",
            "|---:|---:|---|---|",
        ]
        lines += [
            f"| {row['checkpoint']} | {row['episodes']} | {_fmt(row, 'return')} | {_fmt(row, 'success')} |"
            for row in rows
            if row["env"] == env_id and row["algo"] == algo
        ]
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------ CLI
def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m sb3_diskill.evaluate",
        description="Multi-seed training + evaluation (paper protocol) and IQM/bootstrap-CI aggregation.",
    )
    parser.add_argument("--algos", nargs="+", choices=sorted(ALGOS), help="algorithms to run")
    parser.add_argument("--envs", nargs="+", help="black-box env ids, e.g. diskill/Reacher5L-v0")
    parser.add_argument("--seeds", type=int, default=3, help="number of seeds per (algorithm, task)")
    parser.add_argument("--seed-offset", type=int, default=0, help="first seed")
    parser.add_argument("--budget", type=int, help="episodes per run (default: the YAML's n_timesteps)")
    parser.add_argument("--eval-freq", type=int, help="evaluate every this many episodes (default: budget / 10)")
    parser.add_argument("--n-eval-contexts", type=int, default=500, help="contexts per evaluation")
    parser.add_argument("--out", required=True, help="results folder")
    parser.add_argument("--workers", type=int, help="parallel processes (default: CPU cores; 0: in this process)")
    parser.add_argument("--threads", type=int, default=1, help="torch and simulation threads per run")
    parser.add_argument(
        "--runs-per-process", type=int, default=1, help="runs per local worker process before a fresh one (1: each run)"
    )
    parser.add_argument("--ray-address", help="run on Ray: auto, ray://host:port, or local (start one here)")
    parser.add_argument("--hyperparams-dir", default=str(DEFAULT_HYPERPARAMS_DIR), help="folder of <algo>.yml")
    parser.add_argument(
        "--hyperparams-overrides", nargs="+", metavar="KEY=VALUE", help="override hyperparameters (algo.key=value)"
    )
    parser.add_argument(
        "--analysis-freq", type=int, default=100, help="Figure 2 plots in TensorBoard every N iterations (0: off)"
    )
    parser.add_argument("--no-tensorboard", action="store_true", help="no TensorBoard events")
    parser.add_argument("--overwrite", action="store_true", help="rerun runs that have a summary.json")
    parser.add_argument("--aggregate-only", action="store_true", help="only aggregate the runs under --out")
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap replications")
    parser.add_argument("--confidence", type=float, default=0.95, help="size of the confidence intervals")
    parser.add_argument(
        "--bootstrap", choices=("auto", "rliable", "numpy"), default="auto", help="bootstrap implementation"
    )
    parser.add_argument("--verbose", type=int, default=0, help="verbosity of each run (1: SB3 logs on stdout)")
    args = parser.parse_args(argv)
    if not args.aggregate_only and (not args.algos or not args.envs):
        parser.error("--algos and --envs are required unless --aggregate-only")
    for name in ("seeds", "threads", "n_eval_contexts", "reps", "runs_per_process"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.budget is not None and args.budget < 1:
        parser.error(f"--budget must be >= 1, got {args.budget}")
    if not 0 < args.confidence < 1:
        parser.error(f"--confidence must be in (0, 1), got {args.confidence}")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    out = Path(args.out)
    log = RunLog(out / "evaluate.log")
    failed = 0
    if not args.aggregate_only:
        try:
            specs = build_specs(args, log)
        except ValueError as error:
            log(f"error: {error}")
            return 2
        todo = []
        for spec in specs:
            if not args.overwrite and (Path(spec.run_dir) / "summary.json").is_file():
                log(f"{spec.algo} on {spec.env_id} seed {spec.seed}: done before (summary.json), skipped")
            else:
                todo.append(spec)
        start = time.perf_counter()
        summaries = run_experiments(todo, args.workers, args.ray_address, log, args.runs_per_process)
        failed = sum(s.get("status") != "ok" for s in summaries)
        log(f"{len(summaries) - failed} runs done, {failed} failed, in {time.perf_counter() - start:.1f} s")
    try:
        aggregate(out, args.reps, args.confidence, algos=args.algos, envs=args.envs, log=log, backend=args.bootstrap)
    except SystemExit as error:  # nothing to aggregate
        if failed:  # the runs' own errors (logged above) are the news, not the missing results
            log(f"nothing to aggregate: every run failed (their tracebacks: <run folder>/error.txt under {out})")
        else:
            log(f"error: {error}")
        return 1
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
