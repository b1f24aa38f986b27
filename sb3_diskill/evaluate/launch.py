"""Running many runs: in spawned local processes, in this process or on Ray; SIGTERM pauses them all.

A run itself (:func:`~sb3_diskill.evaluate.runs.run_one`) lives in :mod:`sb3_diskill.evaluate.runs`.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import os
import signal
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch as th

from sb3_diskill.evaluate.checkpoints import CHECKPOINT_NAME
from sb3_diskill.evaluate.paths import resolve_inside
from sb3_diskill.evaluate.runs import (
    RUN_OUTPUTS,
    clear_outputs,
    extendable_budget,
    limit_threads,
    request_stop,
    reset_stop,
    run_one,
)
from sb3_diskill.evaluate.specs import RunSpec
from sb3_diskill.saving.atomic import atomic_write_bytes, atomic_write_text


def run_one_collect(spec: dict[str, Any]) -> dict[str, Any]:
    """:func:`run_one` in a temporary folder; the run folder's files come back in the result (for Ray).

    ``spec["files"]`` (relative name -> bytes), where given, is written into the folder first: a run to resume
    takes its checkpoint, evaluations and logs along. (A worker's periodic checkpoints stay on its node until the
    task ends, paused or finished: a killed Ray task resumes from the checkpoint this machine last received.)
    """
    spec = dict(spec)
    files = spec.pop("files", None) or {}
    with tempfile.TemporaryDirectory(prefix="sb3_diskill_run_") as tmp:
        for rel, content in files.items():
            target = resolve_inside(Path(tmp), rel, "a file name sent to a worker")
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(content)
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
    for name in RUN_OUTPUTS:  # what the worker's folder no longer has (its error.txt, a finished run's checkpoint)
        path = run_dir / name
        if name not in files and path.is_file():
            path.unlink()  # (an extended run's summary.json, which it renamed summary_<budget>.json, comes back so)
    done = "summary.json"  # the "done" mark goes last: a driver that dies here leaves the run unfinished
    for rel in sorted(files, key=lambda rel: rel == done):
        atomic_write_bytes(paths[rel], files[rel])
    config = run_dir / "config.json"
    if config.is_file():  # the worker's temporary folder -> the run folder here
        data = json.loads(config.read_text())
        data["run_dir"] = str(run_dir)
        atomic_write_text(config, json.dumps(data, indent=2, default=str))


def _init_worker(threads: int, stop_event: Any = None) -> None:
    reset_stop(stop_event)
    signal.signal(signal.SIGTERM, lambda signum, frame: request_stop())  # a run's RunCheckpoint chains to it
    limit_threads(threads)
    th.set_num_threads(threads)


def _describe(summary: dict[str, Any]) -> str:
    head = f"{summary['algo']} on {summary['env_id']} seed {summary['seed']}"
    if summary.get("status") == "paused":
        done = summary.get("episodes", summary.get("num_timesteps"))
        where = f"at {done} of {summary['budget']} episodes" if done is not None else "before it started"
        return f"{head}: paused {where} ({summary.get('reason')}); continue it with --resume"
    if summary.get("status") != "ok":
        return f"{head}: FAILED after {summary.get('wall_s', 0):.1f} s: {summary.get('error')}"
    episodes = summary.get("episodes", summary["num_timesteps"])
    budget = summary.get("budget")
    # whole iterations may end past the budget (BBRL's 240-episode iterations: 2160 of 2000): say so
    past = f" (budget {budget}: whole iterations end past it)" if budget is not None and episodes > budget else ""
    # the final values are the last checkpoint's evaluation (the protocol), not the training batch's
    at = summary.get("final_eval_episodes", episodes)
    contexts = summary.get("n_eval_contexts")
    protocol = f" ({contexts} contexts)" if contexts is not None else ""
    eval_s = summary.get("eval_s")
    seconds = f"{summary['wall_s']:.1f} s" + (f", of which evaluating {eval_s:.1f} s" if eval_s is not None else "")
    return (
        f"{head}: trained {episodes} episodes{past}, {summary['checkpoints']} checkpoints; final evaluation at {at} "
        f"episodes{protocol}: return {summary['final_mean_reward']:.4g}, success {summary['final_success_rate']:.3f} "
        f"({seconds})"
    )


def run_experiments(
    specs: Sequence[RunSpec],
    workers: int | None = None,
    ray_address: str | None = None,
    log: Callable[[str], None] = print,
    runs_per_process: int | None = None,
    log_for: Callable[[dict[str, Any]], Callable[[str], None]] | None = None,
) -> list[dict[str, Any]]:
    """Run every spec: in local spawned processes, in this process (``workers=0``) or on Ray.

    :param specs: the runs
    :param workers: parallel processes (None: one per CPU core; 0: in this process, sequentially);
        with Ray and ``ray_address="local"``, the CPUs of the local Ray
    :param ray_address: Ray address (``auto``, ``ray://host:port``, ``local``); None: local processes.
        If Ray is already initialised, that Ray is used as it is.
    :param log: where progress goes
    :param runs_per_process: runs a local worker process executes (one after another) before it is
        replaced by a fresh one; None (default): no limit, each worker's start (spawn, imports of torch and the
        envs: seconds) is paid once. Every run seeds its model, envs and generators itself, so a reused
        process gives the numbers of a fresh one (``workers=0`` runs all runs in this one process). 1: every
        run in a fresh process. Python 3.10 always reuses.
    :param log_for: where a run's own lines go, given its spec (as a dict; default: ``log``): a queue of several
        results folders logs each run into its folder's log
    :return: one summary per run, in completion order, each with its ``run_dir``
    """
    reset_stop()  # a SIGTERM of an earlier campaign in this process does not stop this one
    spec_dicts: list[dict[str, Any]] = [asdict(spec) for spec in specs]  # what run_one takes
    summaries: list[dict[str, Any]] = []
    if not spec_dicts:
        return summaries

    def finished(spec: dict[str, Any], summary: dict[str, Any]) -> None:
        summary.setdefault("run_dir", spec["run_dir"])  # (in memory only: summary.json is the run's)
        summaries.append(summary)
        (log if log_for is None else log_for(spec))(_describe(summary))

    if ray_address is not None:
        _run_ray(spec_dicts, workers, ray_address, log, finished)
        return summaries
    if workers == 0:
        with _on_sigterm(request_stop):  # the running run pauses itself (RunCheckpoint chains to this)
            for spec in spec_dicts:
                finished(spec, run_one(spec))
        return summaries
    workers = min(len(spec_dicts), workers or os.cpu_count() or 1)
    threads = max(spec["threads"] for spec in spec_dicts)
    context = mp.get_context("spawn")
    stop_event = context.Event()
    kwargs: dict[str, Any] = dict(max_workers=workers, mp_context=context)
    if sys.version_info >= (3, 11) and runs_per_process is not None:
        # (a replaced worker's successor starts at once, even when no run is left for it: with N, the pool's
        # shutdown waits for those imports)
        kwargs["max_tasks_per_child"] = int(runs_per_process)
    # each process imports torch and the envs before its run's first line: seconds on a busy machine
    fresh = "" if runs_per_process is None else f", a fresh one after every {runs_per_process} run(s)"
    log(
        f"running {len(spec_dicts)} runs in {workers} local processes (each starts by importing torch and the "
        f"envs{fresh})"
    )
    with ProcessPoolExecutor(initializer=_init_worker, initargs=(threads, stop_event), **kwargs) as pool:
        futures = {pool.submit(run_one, spec): spec for spec in spec_dicts}

        def stop() -> None:  # SIGTERM here: queued runs stay as they are, running ones checkpoint and pause
            log("SIGTERM: the running runs checkpoint at their iteration end and pause; queued runs are not started")
            stop_event.set()  # every worker polls it at its iteration ends and before a run starts
            for future in futures:
                future.cancel()

        with _on_sigterm(stop):
            for future in as_completed(futures):
                spec = futures[future]
                if future.cancelled():
                    summary = {**{k: spec[k] for k in ("algo", "env_id", "seed", "budget")}, "status": "paused"}
                    summary["reason"] = "SIGTERM before start"
                else:
                    try:
                        summary = future.result()
                    except Exception as error:  # noqa: BLE001  (the worker process itself died)
                        summary = {**{k: spec[k] for k in ("algo", "env_id", "seed")}, "status": "error"}
                        summary["error"] = repr(error)
                finished(spec, summary)
    return summaries


@contextlib.contextmanager
def _on_sigterm(handler: Callable[[], None]) -> Iterator[None]:
    """Call ``handler`` on SIGTERM while inside (main thread only; elsewhere nothing changes).

    :param handler: what to do
    """
    try:
        previous = signal.getsignal(signal.SIGTERM)
        signal.signal(signal.SIGTERM, lambda signum, frame: handler())
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _run_ray(
    specs: list[dict[str, Any]],
    workers: int | None,
    address: str,
    log: Callable[[str], None],
    finished: Callable[[dict[str, Any], dict[str, Any]], None],
) -> None:
    try:
        import ray  # optional: the extra sb3-diskill[ray]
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
    task = ray.remote(num_cpus=1)(run_one_collect)
    pending = {}
    for spec in specs:
        run_dir = Path(spec["run_dir"])
        continues = (run_dir / CHECKPOINT_NAME).is_file() or (spec.get("extend") and extendable_budget(run_dir))
        if spec.get("resume") and continues:  # the worker starts from this folder
            files = {str(p.relative_to(run_dir)): p.read_bytes() for p in run_dir.rglob("*") if p.is_file()}
            pending[task.remote({**spec, "files": files})] = spec
        else:
            clear_outputs(run_dir)  # the worker starts afresh: nothing of an earlier attempt may stay here
            pending[task.remote(spec)] = spec
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        spec = pending.pop(done[0])
        try:
            summary = ray.get(done[0])
        except Exception as error:  # noqa: BLE001  (a task or its node died)
            summary = {**{k: spec[k] for k in ("algo", "env_id", "seed")}, "status": "error", "error": repr(error)}
        _write_files(Path(spec["run_dir"]), summary.pop("files", {}))
        if summary.get("status") == "ok":
            (Path(spec["run_dir"]) / CHECKPOINT_NAME).unlink(missing_ok=True)
        finished(spec, summary)
