"""Running runs: one (algorithm, task, seed) trained and evaluated in a process, many in local processes or on Ray."""

from __future__ import annotations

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
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from sb3_diskill.common.safe_io import atomic_write_bytes, atomic_write_text, resolve_inside
from sb3_diskill.evaluate.specs import RunSpec, constructor_keys, load_algo_class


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
    worker = importlib.import_module("sb3_diskill.evaluate.runs").run_one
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
    task = ray.remote(num_cpus=1)(importlib.import_module("sb3_diskill.evaluate.runs").run_one_collect)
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
