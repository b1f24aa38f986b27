"""One run: an (algorithm, task, seed) trained and evaluated in a process, with its checkpoints and resume.

Many runs at once (local processes, Ray, SIGTERM): :mod:`sb3_diskill.evaluate.launch`.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import io
import json
import os
import shutil
import subprocess
import threading
import time
import traceback
import zipfile
from collections.abc import Callable
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import TensorBoardOutputFormat, configure
from stable_baselines3.common.utils import LinearSchedule
from torch.utils.tensorboard import SummaryWriter

import sb3_diskill_envs  # noqa: F401  (registers the diskill/ envs)
from sb3_diskill.analysis.evaluation import BlackBoxEvalCallback
from sb3_diskill.evaluate import step_based
from sb3_diskill.evaluate.checkpoints import (
    CHECKPOINT_NAME,
    FINAL_STATE_NAME,
    RunCheckpoint,
    RunPaused,
    checkpoint_files,
    continuation_seed,
    eval_state_from_npz,
    read_checkpoint,
    read_final_state,
    restore_progress_csv,
    trim_progress_csv,
    write_final_state,
)
from sb3_diskill.evaluate.policy_kwargs import eval_policy_kwargs
from sb3_diskill.evaluate.specs import (
    RunSpec,
    analysis_plot_freq,
    constructor_keys,
    episodes_per_iteration,
    load_algo_class,
)
from sb3_diskill.saving.atomic import atomic_write_text


def limit_threads(threads: int) -> None:
    """Cap the BLAS/OpenMP threads of this process and the processes it starts (where not set already)."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, str(threads))


def _materialize(hyperparams: dict[str, Any]) -> dict[str, Any]:
    """rl-zoo3 conventions: ``policy_kwargs`` given as a string is read as a Python expression, but not ``eval``'d:
    only literals, ``dict``/``list``/``tuple`` and torch's activation and optimiser classes are allowed
    (:func:`~sb3_diskill.common.safe_io.eval_policy_kwargs`); ``"lin_<x>"`` is a linear schedule from x to 0 (SB3's
    ``LinearSchedule``, which a saved model describes in plain data for ``load(safe=True)``)."""
    kwargs = dict(hyperparams)
    if isinstance(kwargs.get("policy_kwargs"), str):
        kwargs["policy_kwargs"] = eval_policy_kwargs(kwargs["policy_kwargs"])
    for key, value in kwargs.items():
        if isinstance(value, str) and value.startswith("lin_"):
            kwargs[key] = LinearSchedule(float(value[len("lin_") :]), 0.0, 1.0)  # progress_remaining * x
    return kwargs


def make_env(env_id: str, env_kwargs: dict[str, Any], threads: int) -> Any:
    """``gym.make`` with ``num_threads=threads`` where the env takes it (MuJoCo batch execution)."""
    kwargs = dict(env_kwargs)
    try:
        entry_point = gym.spec(env_id).entry_point
        if isinstance(entry_point, str):  # "module:Name" (another entry point: the kwargs as they are)
            creator = gym.envs.registration.load_env_creator(entry_point)
            if "num_threads" in inspect.signature(creator).parameters:
                kwargs.setdefault("num_threads", threads)
    except Exception:  # noqa: BLE001  (an id gym.spec cannot resolve: leave the kwargs as they are)
        pass
    return gym.make(env_id, **kwargs)


class RunProgress(BaseCallback):
    """Print one line per ``every`` share of a run's budget (at iteration ends): episodes, the training batch's
    return and success (the model's rolling window of its last training episodes, labelled as such: the
    evaluations are another protocol, see :class:`EvaluationWatch`), time left.

    :param label: the run's name in the lines (algorithm, task, seed)
    :param budget: the run's episodes
    :param every: share of the budget between two lines
    :param episodes: the model's episodes so far (default: its ``num_timesteps``, a black-box algorithm's count)
    """

    def __init__(self, label: str, budget: int, every: float = 0.1, episodes: Callable[[], int] | None = None) -> None:
        super().__init__()
        self.label = label
        self.budget = int(budget)
        self.step = max(int(self.budget * every), 1)
        self.episodes = episodes
        self._next = self.step
        self._start = 0.0
        self._done_at_start = 0

    def _episodes(self) -> int:
        return self.episodes() if self.episodes is not None else int(self.model.num_timesteps)

    def _on_training_start(self) -> None:
        self._start = time.perf_counter()
        self._done_at_start = self._episodes()
        self._next = self._done_at_start + self.step

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        done = self._episodes()
        if done < self._next:
            return
        self._next = (done // self.step + 1) * self.step
        elapsed = time.perf_counter() - self._start
        left = elapsed * max(self.budget - done, 0) / max(done - self._done_at_start, 1)  # at this attempt's pace
        assert self.model.ep_info_buffer is not None  # made by learn's setup
        returns = [info["r"] for info in self.model.ep_info_buffer]
        success = self.model.ep_success_buffer
        # the rolling window of training episodes (exploration noise, the latest batch), not an evaluation
        print(
            f"[{time.strftime('%H:%M:%S')}] {self.label}: {min(done / self.budget, 1):4.0%} ({done}/{self.budget} "
            f"episodes), train batch return {np.mean(returns) if returns else float('nan'):.4g}, success "
            f"{np.mean(success) if success else float('nan'):.2f} (last {len(returns)} training episodes), "
            f"{elapsed:.0f} s, ~{left:.0f} s left",
            flush=True,
        )


class EvaluationWatch:
    """Time a run's evaluations, and say what the run is doing when one takes long.

    Wraps the evaluation callback's ``evaluate``: an evaluation still running after ``after_s`` seconds prints one
    line (which checkpoint, how many contexts), so a run that is quiet for a while says why; every evaluation's
    duration adds to :attr:`seconds` (the summary's ``eval_s``: the share of a run spent evaluating).

    :param callback: the run's :class:`~sb3_diskill.analysis.evaluation.BlackBoxEvalCallback`
    :param label: the run's name in the lines (algorithm, task, seed)
    :param after_s: seconds an evaluation runs before its line is printed
    """

    def __init__(self, callback: Any, label: str, after_s: float = 10.0) -> None:
        self.callback = callback
        self.label = label
        self.after_s = float(after_s)
        self.seconds = 0.0
        self.count = 0
        self._evaluate = callback.evaluate
        callback.evaluate = self._timed  # an instance attribute: the callback's own calls go through it too

    def describe(self) -> str:
        """The evaluation protocol in words: contexts per checkpoint, and those measured for diversity."""
        diversity = getattr(self.callback, "n_diversity_contexts", 0)
        extra = f", diversity on {diversity} of them" if diversity else ""
        return f"{self.callback.n_eval_contexts} contexts{extra}"

    def _announce(self, episodes: int) -> None:
        print(
            f"[{time.strftime('%H:%M:%S')}] {self.label}: evaluating the checkpoint at {episodes} episodes "
            f"({self.describe()}), {self.after_s:.0f} s so far",
            flush=True,
        )

    def _timed(self) -> Any:
        timer = threading.Timer(self.after_s, self._announce, args=(int(self.callback.num_timesteps),))
        timer.daemon = True
        start = time.perf_counter()
        timer.start()
        try:
            return self._evaluate()
        finally:
            timer.cancel()
            self.seconds += time.perf_counter() - start
            self.count += 1


#: the spec's entries a resumed run must share with its checkpoint's run (the others do not change the numbers)
RESUME_KEYS = (
    "algo",
    "env_id",
    "seed",
    "budget",
    "eval_freq",
    "n_eval_contexts",
    "policy",
    "hyperparams",
    "env_kwargs",
    "n_diversity_contexts",
    "vec_env",
)
#: what a run writes into its folder (a fresh start removes them first, so no stale file survives)
RUN_OUTPUTS = (
    *("evaluations.npz", "model.zip", step_based.VEC_NORMALIZE_FILE, "summary.json", "error.txt", "attempts.jsonl"),
    *(CHECKPOINT_NAME, FINAL_STATE_NAME, "tb"),
)


def resume_mismatch(spec: dict[str, Any], run_dir: Path, extend: bool = False) -> list[str]:
    """The :data:`RESUME_KEYS` in which ``spec`` differs from the run folder's ``config.json`` (none: resumable).

    :param spec: the run to resume
    :param run_dir: its folder
    :param extend: continue a finished run to a larger budget (:func:`extendable_budget`): the budget may grow,
        every other key must still match
    :return: "key: saved -> now" per difference; ``["config.json missing"]`` without one
    """
    config = run_dir / "config.json"
    if not config.is_file():
        return ["config.json missing"]
    saved = {**_spec_defaults(), **json.loads(config.read_text())}  # a key added since the run started: its default
    now = json.loads(json.dumps(spec, default=str))  # as it would be saved
    return [
        f"{key}: {saved.get(key)!r} -> {now.get(key)!r}"
        for key in RESUME_KEYS
        if saved.get(key) != now.get(key)
        and not (extend and key == "budget" and int(saved.get(key) or 0) < int(now.get(key) or 0))
    ]


def keep_saved_settings(spec: Any, run_dir: Path, keys: tuple[str, ...]) -> list[str]:
    """Set ``keys`` of ``spec`` to the values of the run folder's ``config.json``: a resumed or extended run keeps
    the settings it was made with where the command line did not give them (a default that follows the budget, as
    the evaluation contexts' do, would otherwise differ from the run's and :func:`resume_mismatch` refuse it).

    :param spec: the run's :class:`~sb3_diskill.evaluate.specs.RunSpec` (changed in place)
    :param run_dir: its folder
    :param keys: the spec's fields whose command-line flags were not given
    :return: "key: default -> saved" per value changed (none without a ``config.json``)
    """
    config = run_dir / "config.json"
    if not config.is_file():
        return []
    saved = {**_spec_defaults(), **json.loads(config.read_text())}  # a key added since the run started: its default
    changed = []
    for key in keys:
        if key in saved and saved[key] != getattr(spec, key):
            changed.append(f"{key}: {getattr(spec, key)!r} -> {saved[key]!r}")
            setattr(spec, key, saved[key])
    return changed


def finished_summaries(run_dir: Path) -> dict[int, Path]:
    """The summaries a run folder keeps of the budgets its run finished at: budget -> ``summary_<budget>.json``
    (the earlier budgets of an extended run) or ``summary.json`` (the last one, while it is the run's verdict)."""
    found = {}
    for path in run_dir.glob("summary_*.json"):
        try:
            found[int(path.stem[len("summary_") :])] = path
        except ValueError:
            continue
    if (run_dir / "summary.json").is_file():
        found[int(json.loads((run_dir / "summary.json").read_text())["budget"])] = run_dir / "summary.json"
    return found


def extendable_budget(run_dir: Path) -> int | None:
    """The budget a run finished at, if ``evaluate --extend`` can continue it from its final ``model.zip``: a
    finished run (``summary.json``), or an extension stopped before its first checkpoint (``summary_<b>.json`` of its
    last budget and the ``model.zip`` of that budget, no ``summary.json``, no checkpoint); None otherwise.

    :param run_dir: the run folder
    :return: the budget (episodes) or None
    """
    if (run_dir / CHECKPOINT_NAME).is_file() or not (run_dir / "model.zip").is_file():
        return None
    summaries = finished_summaries(run_dir)
    return max(summaries) if summaries else None


def _spec_defaults() -> dict[str, Any]:
    """The defaults of :class:`~sb3_diskill.evaluate.specs.RunSpec`'s fields, as ``config.json`` would hold them."""
    defaults = {}
    for spec_field in dataclasses.fields(RunSpec):
        if spec_field.default is not dataclasses.MISSING:
            defaults[spec_field.name] = spec_field.default
        elif spec_field.default_factory is not dataclasses.MISSING:
            defaults[spec_field.name] = spec_field.default_factory()
    return json.loads(json.dumps(defaults, default=str))


@functools.cache
def code_version() -> str:
    """The commit of the package's checkout (``+dirty`` with uncommitted changes to tracked files), else its version.

    :return: e.g. ``"fc8d4a6...+dirty"`` or ``"sb3-diskill 0.2.0"`` (installed without git)
    """
    root = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, check=True, timeout=10
        ).stdout.strip()
        changes = subprocess.run(
            [
                "git",
                "-C",
                str(root),
                "status",
                "--porcelain",
                "--untracked-files=no",
                "--",
                "sb3_diskill",
                "sb3_diskill_envs",
            ],
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout.strip()
        return commit + ("+dirty" if changes else "")
    except (OSError, subprocess.SubprocessError):
        try:
            return f"sb3-diskill {version('sb3-diskill')}"
        except PackageNotFoundError:
            return "unknown"


def _record_attempt(run_dir: Path, **entry: Any) -> None:
    """Append one line to ``attempts.jsonl``: which code ran the run, from where to where (one per start and end)."""
    entry = {"time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "commit": code_version(), **entry}
    with open(run_dir / "attempts.jsonl", "a") as f:
        f.write(json.dumps(entry, default=str) + "\n")


def clear_outputs(run_dir: Path) -> None:
    """Remove what an earlier attempt of a run left in its folder (:data:`RUN_OUTPUTS`, the ``summary_<budget>.json``
    of an extended run), before it starts afresh."""
    for name in RUN_OUTPUTS:
        path = run_dir / name
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)
    for path in run_dir.glob("summary_*.json"):
        path.unlink()


def _extension_state(spec: dict[str, Any], run_dir: Path, old_budget: int) -> tuple[bytes, dict[str, Any]]:
    """The model and state a continuation of a finished run starts from (see :func:`run_one`, ``extend``).

    With ``final_state.json``: the final model and that state, as a checkpoint at the old budget (the evaluation
    history, which it does not repeat, read back from ``evaluations.npz``: the same numbers). Without it (a run
    finished before it was kept): the final model, the evaluation history rebuilt from ``evaluations.npz`` with a
    fresh evaluation generator, and the random states reseeded, both from :func:`continuation_seed` of the run's
    seed and ``old_budget`` (streams 1 and 0).
    """
    model_bytes = (run_dir / "model.zip").read_bytes()
    final_state = run_dir / FINAL_STATE_NAME
    if final_state.is_file():
        state = read_final_state(final_state)
        kept = state["eval_callback"]
        if kept.get("history") == "evaluations.npz":  # the lean layout: the history is the npz's (exactly)
            rebuilt = eval_state_from_npz(run_dir / "evaluations.npz", int(state["num_timesteps"]), 0)
            state["eval_callback"] = {**rebuilt, **{k: v for k, v in kept.items() if k != "history"}}
        return model_bytes, state
    if spec["algo"] in step_based.STEP_BASED_ALGOS:
        raise ValueError(
            f"cannot extend {run_dir}: a step-based run without {FINAL_STATE_NAME} (its training envs' state is lost)"
        )
    with zipfile.ZipFile(io.BytesIO(model_bytes)) as zf:  # SB3's zip: the counters are in its JSON "data"
        num_timesteps = int(json.loads(zf.read("data"))["num_timesteps"])
    seed = int(spec["seed"])
    return model_bytes, {
        "num_timesteps": num_timesteps,
        "device": "cpu",
        "random": None,
        "reseed": continuation_seed(seed, old_budget, 0),
        "eval_callback": eval_state_from_npz(
            run_dir / "evaluations.npz", num_timesteps, continuation_seed(seed, old_budget, 1)
        ),
    }


def _purge_tensorboard_after(logger: Any, step: int) -> None:
    """Reopen the logger's TensorBoard writer with ``purge_step=step + 1``: TensorBoard then hides the events a
    killed attempt wrote after its last checkpoint (steps > ``step``), which the resumed run writes again.

    :param logger: the run's SB3 logger
    :param step: the checkpoint's ``num_timesteps`` (the logger's step: episodes for black-box algorithms; the
        checkpoint's own iteration was logged at it before the checkpoint was written)
    """
    for output in logger.output_formats:
        if isinstance(output, TensorBoardOutputFormat):
            log_dir = output.writer.log_dir
            output.writer.close()
            output.writer = SummaryWriter(log_dir=log_dir, purge_step=step + 1)


#: set by SIGTERM (:func:`request_stop`): runs not started yet are left as they are
_stop_requested = False
#: a local-process campaign's stop flag, shared by its worker processes (each run may get a fresh one)
_stop_event: Any = None


def request_stop() -> None:
    """Ask the running run to checkpoint at its iteration end and pause (SIGTERM's handler)."""
    global _stop_requested
    _stop_requested = True
    if _stop_event is not None:
        _stop_event.set()


def reset_stop(stop_event: Any = None) -> None:
    """Forget an earlier stop request and watch ``stop_event`` (a campaign's shared ``Event``; None: none)."""
    global _stop_requested, _stop_event
    _stop_requested, _stop_event = False, stop_event


def _stopped() -> bool:
    return _stop_requested or (_stop_event is not None and _stop_event.is_set())


@dataclasses.dataclass
class _RunStart:
    """Where a run starts: afresh, from its ``checkpoint.zip`` (resume) or from its final model (extend).

    :param resuming: continuing from the run folder's checkpoint
    :param model_bytes: the model zip to load (None: a fresh model)
    :param state: the checkpoint's state (:class:`~sb3_diskill.evaluate.checkpoints.RunCheckpoint`; None: afresh)
    :param progress: the rows of ``progress.csv`` up to the checkpoint ("" afresh)
    """

    resuming: bool = False
    model_bytes: bytes | None = None
    state: dict[str, Any] | None = None
    progress: str = ""

    @property
    def fresh(self) -> bool:
        """Whether the run starts from episode 0."""
        return self.state is None


@dataclasses.dataclass
class _RunModel:
    """A run's model and envs (:func:`_build_model`).

    :param model: the algorithm's model, fresh or loaded
    :param env: its training env (a step-based run's: the vectorised twin)
    :param eval_env: the black-box env the evaluations draw contexts from (p(c))
    :param step_based: whether the algorithm is step-based (:data:`~sb3_diskill.evaluate.step_based.STEP_BASED_ALGOS`)
    :param twin: a step-based run's env id (the task's step-based twin; None: black-box)
    :param horizon: a step-based run's steps per episode (None: black-box)
    """

    model: Any
    env: Any
    eval_env: Any
    step_based: bool = False
    twin: str | None = None
    horizon: int | None = None

    @property
    def steps_per_episode(self) -> int:
        """The model's ``num_timesteps`` per episode (one black-box step is one episode)."""
        if not self.step_based:
            return 1
        assert self.horizon is not None  # a step-based run has one
        return self.horizon


def _not_started(spec: dict[str, Any]) -> dict[str, Any] | None:
    """The summary entries of a run that does not start (queued past the time limit, or after SIGTERM); else None."""
    deadline = spec.get("deadline")
    if deadline is not None and time.time() >= deadline:  # queued past the time limit: leave it as it is
        return {"status": "paused", "reason": "time limit before start", "wall_s": 0.0}
    if _stopped():
        return {"status": "paused", "reason": "SIGTERM before start", "wall_s": 0.0}
    return None


def _starting_point(
    spec: dict[str, Any], run_dir: Path, resuming: bool, old_budget: int | None, summary: dict[str, Any]
) -> _RunStart:
    """Check that the run folder may be continued as asked and read where the run starts from; a fresh start clears
    the folder (:func:`clear_outputs`), an extension renames its ``summary.json`` and records an ``"extend"`` attempt.

    :param spec: the run
    :param run_dir: its folder
    :param resuming: the folder has a checkpoint and ``spec["resume"]`` is set
    :param old_budget: with ``spec["extend"]``, the budget the folder's run finished at (:func:`extendable_budget`)
    :param summary: the run's summary (gets ``extended_from``)
    :raises ValueError: a finished run that the budget does not extend, or settings other than the run's
    """
    extending = old_budget is not None and old_budget < int(spec["budget"])
    if old_budget is not None and not extending:  # never start afresh over a finished run's results
        raise ValueError(f"cannot extend {run_dir} to {spec['budget']} episodes: it finished at {old_budget}")
    if not (resuming or extending):
        clear_outputs(run_dir)
        return _RunStart()
    mismatch = resume_mismatch(spec, run_dir, extend=extending)
    if mismatch:
        raise ValueError(f"cannot resume {run_dir}: the run was made with other settings ({'; '.join(mismatch)})")
    if resuming:
        model_bytes, state = read_checkpoint(run_dir / CHECKPOINT_NAME)
    else:
        assert old_budget is not None  # extending
        model_bytes, state = _extension_state(spec, run_dir, old_budget)
        done = run_dir / "summary.json"
        if done.is_file():  # the earlier budget's verdict stays beside the new one; the run is unfinished now
            done.replace(run_dir / f"summary_{old_budget}.json")
        _record_attempt(
            run_dir,
            event="extend",
            from_budget=old_budget,
            to_budget=int(spec["budget"]),
            num_timesteps=int(state["num_timesteps"]),
            random_states="kept" if state.get("random") is not None else "reseeded",
        )
        summary["extended_from"] = old_budget
    progress = trim_progress_csv(run_dir / "tb" / "progress.csv", state["num_timesteps"])
    return _RunStart(resuming, model_bytes, state, progress)


def _build_model(spec: dict[str, Any], run_dir: Path, start: _RunStart) -> _RunModel:
    """The run's envs and model: a fresh one, or the one ``start`` continues (with a step-based run's env state).

    :param spec: the run
    :param run_dir: its folder
    :param start: where it starts (:func:`_starting_point`)
    """
    cls = load_algo_class(spec["algo"])
    kwargs = _materialize(spec["hyperparams"])
    step = spec["algo"] in step_based.STEP_BASED_ALGOS
    twin = horizon = None
    if step:  # PPO on the task's step-based twin, counted in episodes (sb3_diskill.evaluate.step_based)
        twin = step_based.step_twin(spec["env_id"])
        horizon = step_based.horizon_of(twin)
        kwargs.setdefault("device", "cpu")
        env = step_based.make_training_env(
            twin, spec["vec_env"], spec["seed"], kwargs.get("gamma", 0.99), spec["env_kwargs"]
        )
    else:
        env = make_env(spec["env_id"], spec["env_kwargs"], spec["threads"])
        if "torch_threads" in constructor_keys(cls):
            kwargs.setdefault("torch_threads", spec["threads"])  # --threads, unless the YAML or an override says
    eval_env = make_env(spec["env_id"], spec["env_kwargs"], spec["threads"])  # the black-box env: p(c)
    if start.fresh:
        model = cls(spec["policy"], env, seed=spec["seed"], verbose=spec["verbose"], **kwargs)
        return _RunModel(model, env, eval_env, step, twin, horizon)
    load_kwargs: dict[str, Any] = {"force_reset": False} if step else {}  # PPO continues from its saved _last_obs
    assert start.model_bytes is not None and start.state is not None  # not fresh: a checkpoint or a final model
    model = cls.load(
        io.BytesIO(start.model_bytes),
        env=env,
        device=start.state.get("device", "cpu"),
        verbose=spec["verbose"],
        **load_kwargs,
    )
    if step:
        if start.resuming:
            files = checkpoint_files(run_dir / CHECKPOINT_NAME)
        else:  # a finished run's VecNormalize statistics are its vecnormalize.pkl
            names = (step_based.VEC_NORMALIZE_FILE,)
            files = {name: (run_dir / name).read_bytes() for name in names if (run_dir / name).is_file()}
        step_based.restore_env_state(env, start.state["extra"], files)
    return _RunModel(model, env, eval_env, step, twin, horizon)


def _attach_logger(spec: dict[str, Any], run_dir: Path, model: Any, start: _RunStart) -> None:
    """Give the model the run's logger (``<run_dir>/tb``: ``progress.csv``, TensorBoard where asked, stdout with
    ``verbose``); a continued run's kept ``progress.csv`` rows go back in and its later TensorBoard events are hidden.
    """
    formats = ["csv"] + (["tensorboard"] if spec["tensorboard"] else []) + (["stdout"] if spec["verbose"] else [])
    logger = configure(str(run_dir / "tb"), formats)  # opens progress.csv anew: the kept rows go back in
    restore_progress_csv(logger, start.progress)
    if not start.fresh:
        assert start.state is not None  # not fresh
        _purge_tensorboard_after(logger, int(start.state["num_timesteps"]))
    model.set_logger(logger)


def _make_eval_checkpoint(
    spec: dict[str, Any], run_dir: Path, run: _RunModel, start: _RunStart
) -> tuple[Any, RunCheckpoint, Callable[[], bool] | None]:
    """The run's evaluation callback (the paper's protocol; a step-based run's on its twin) and its checkpointing.

    :param spec: the run
    :param run_dir: its folder
    :param run: its model and envs (:func:`_build_model`)
    :param start: where it starts (a continued run's evaluation history and random states come from there)
    :return: the evaluation callback, the :class:`~sb3_diskill.evaluate.checkpoints.RunCheckpoint`, and the test of
        whether the run may checkpoint now (a step-based run: at an episode start; None: always)
    """
    eval_kwargs = {
        "n_eval_contexts": spec["n_eval_contexts"],
        "eval_freq": spec["eval_freq"],
        "log_path": run_dir,
        "seed": spec["seed"] + 1_000_003,
        "eval_at_start": start.fresh,  # a resumed run was evaluated where the first attempt was
        "verbose": spec["verbose"],
    }
    if run.step_based:
        assert run.twin is not None and run.horizon is not None  # a step-based run has both
        eval_callback: BlackBoxEvalCallback = step_based.StepBasedEvalCallback(
            run.eval_env, run.twin, env_kwargs=spec["env_kwargs"], **eval_kwargs
        )
        random_envs = {**step_based.training_envs(run.env), "eval_env": run.eval_env}
        ready = functools.partial(step_based.at_episode_start, run.model, run.horizon)
        extra_state = functools.partial(step_based.capture_env_state, run.env)
    else:
        eval_callback = BlackBoxEvalCallback(
            run.eval_env, n_diversity_contexts=spec.get("n_diversity_contexts", 100), **eval_kwargs
        )
        random_envs, ready, extra_state = {"env": run.env, "eval_env": run.eval_env}, None, None
    if not start.fresh:
        assert start.state is not None  # not fresh
        eval_callback.load_state_dict(start.state["eval_callback"])
    checkpoint = RunCheckpoint(
        run_dir / CHECKPOINT_NAME,
        eval_callback,
        random_envs,
        interval_s=spec.get("checkpoint_interval", 600.0),
        resume_state=start.state,
        deadline=spec.get("deadline"),
        pause_at=spec.get("pause_at"),
        stop_requested=_stopped,
        ready=ready,
        extra_state=extra_state,
    )
    return eval_callback, checkpoint, ready


def _run_callbacks(
    spec: dict[str, Any], label: str, run: _RunModel, eval_callback: Any, checkpoint: RunCheckpoint, start: _RunStart
) -> list[BaseCallback]:
    """The callbacks of ``learn``: evaluation, checkpoint, progress lines and, with TensorBoard, the hyperparameters
    and the analysis plots (none in a run of fewer iterations than ``analysis_freq``: :func:`analysis_plot_freq`)."""
    from sb3_diskill.callbacks.tensorboard import TensorBoardAnalysisCallback  # matplotlib: ~1 s, not in the CLI

    callbacks = [eval_callback, checkpoint, RunProgress(label, spec["budget"], episodes=eval_callback.episodes_done)]
    if spec["tensorboard"] and not run.step_based:  # the Fig. 2 plots are of mixtures of experts
        hparams = {"seed": spec["seed"], "budget": spec["budget"], "hyperparams_source": spec["hyperparams_source"]}
        per_iteration = episodes_per_iteration(type(run.model), spec["hyperparams"])
        plot_freq = analysis_plot_freq(spec["budget"], spec["analysis_freq"], per_iteration)
        callbacks.append(  # a resumed run's hyperparameters are in its first attempt's events already
            TensorBoardAnalysisCallback(plot_freq=plot_freq, log_hparams=start.fresh, hparams=hparams, env=run.eval_env)
        )
    return callbacks


def _save_final(run_dir: Path, run: _RunModel, checkpoint: RunCheckpoint, ready: Callable[[], bool] | None) -> None:
    """Write a finished run's ``model.zip`` (a step-based run's ``vecnormalize.pkl``) and ``final_state.json``
    (what a continuation starts from; a step-based run only where it ended at an episode start)."""
    final_state, _ = checkpoint.state()  # before anything else draws: the state a continuation starts from
    model = run.model
    model.save(run_dir / "model")
    if run.step_based and model.get_vec_normalize_env() is not None:  # rl-zoo3's file name, for enjoy
        model.get_vec_normalize_env().save(str(run_dir / step_based.VEC_NORMALIZE_FILE))
    if ready is None or ready():  # a step-based run (ready given) continues exactly only from an episode start
        # lean: the evaluation history is evaluations.npz's (a second copy in JSON would be larger than it)
        history = final_state["eval_callback"]
        final_state["eval_callback"] = {
            "history": "evaluations.npz",
            **{k: v for k, v in history.items() if not k.startswith("evaluations_")},
        }
        write_final_state(run_dir / FINAL_STATE_NAME, final_state)
    else:
        (run_dir / FINAL_STATE_NAME).unlink(missing_ok=True)


def _finished_entries(model: Any, eval_callback: Any, watch: EvaluationWatch) -> dict[str, Any]:
    """The summary entries of a finished run: its episodes, checkpoints and final evaluation."""
    return dict(
        status="ok",
        num_timesteps=int(model.num_timesteps),
        episodes=eval_callback.episodes_done(),
        checkpoints=len(eval_callback.evaluations_timesteps),
        # the last checkpoint's evaluation (the protocol on n_eval_contexts contexts), not the training batch
        final_mean_reward=float(np.mean(eval_callback.evaluations_results[-1])),
        final_success_rate=float(np.mean(eval_callback.evaluations_successes[-1])),
        final_eval_episodes=int(eval_callback.evaluations_timesteps[-1]),
        n_eval_contexts=int(len(eval_callback.evaluations_results[-1])),
        eval_s=round(watch.seconds, 2),  # this attempt's evaluations (a resumed run's earlier ones not)
    )


def _close_attempt(run_dir: Path, summary: dict[str, Any]) -> None:
    """Record the attempt's end in ``attempts.jsonl``; a finished run writes ``summary.json`` (with the commits of
    its attempts) and removes its checkpoint."""
    if (run_dir / "attempts.jsonl").is_file():
        _record_attempt(run_dir, event="end", **{k: summary.get(k) for k in ("status", "num_timesteps", "wall_s")})
    if summary["status"] != "ok":
        return
    attempts = (run_dir / "attempts.jsonl").read_text().splitlines()
    summary["commits"] = list(dict.fromkeys(json.loads(line)["commit"] for line in attempts if line))
    atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2))  # the "done" mark: whole or none
    (run_dir / CHECKPOINT_NAME).unlink(missing_ok=True)  # finished: the final model and the evaluations stay


def run_one(spec: dict[str, Any]) -> dict[str, Any]:
    """Train and evaluate one (algorithm, task, seed); returns the summary (also written to summary.json).

    With ``spec["resume"]`` and a ``checkpoint.zip`` in the run folder, the run continues from it (see
    :mod:`sb3_diskill.evaluate.checkpoints`); otherwise it starts afresh (removing what an earlier attempt wrote).
    A run that pauses (``deadline``, ``pause_at``, SIGTERM) returns ``status="paused"`` and keeps its checkpoint;
    a finished one writes ``model.zip``, ``final_state.json`` (the checkpoint's state at the end, without the model)
    and ``summary.json`` and removes its checkpoint.

    With ``spec["extend"]`` and a run folder whose run finished at a smaller budget (:func:`extendable_budget`), the
    run continues from its ``model.zip`` and ``final_state.json`` to ``spec["budget"]``: the same as a run of that
    budget in one go (the same evaluations), provided nothing in the hyperparameters depends on the budget (a
    ``lin_`` schedule follows the progress through the budget) and the old budget was a multiple of ``eval_freq``
    (otherwise its extra evaluation at the end stays in the series and drew from the evaluation generator). Its
    ``summary.json`` becomes ``summary_<old budget>.json`` and ``attempts.jsonl`` gets an ``"extend"`` entry; until
    the new budget is reached it is an unfinished run (a checkpoint, no ``summary.json``). A run finished before
    ``final_state.json`` was kept continues with reseeded random states and its evaluation history rebuilt from
    ``evaluations.npz`` (see :func:`_extension_state`): deterministic, but not what one run in one go would draw.

    The steps: :func:`_starting_point`, :func:`_build_model`, :func:`_attach_logger`, :func:`_make_eval_checkpoint`,
    :func:`_run_callbacks`, ``learn``, :func:`_save_final`, :func:`_close_attempt`.
    """
    limit_threads(spec["threads"])
    th.set_num_threads(spec["threads"])

    run_dir = Path(spec["run_dir"])
    summary: dict[str, Any] = {k: spec[k] for k in ("algo", "env_id", "seed", "budget", "policy")}
    not_started = _not_started(spec)
    if not_started is not None:
        return {**summary, **not_started}
    run_dir.mkdir(parents=True, exist_ok=True)
    resuming = bool(spec.get("resume")) and (run_dir / CHECKPOINT_NAME).is_file()
    old_budget = extendable_budget(run_dir) if spec.get("extend") and not resuming else None
    begin = time.perf_counter()
    checkpoint: RunCheckpoint | None = None
    try:
        start = _starting_point(spec, run_dir, resuming, old_budget, summary)
        atomic_write_text(run_dir / "config.json", json.dumps(spec, indent=2, default=str))
        (run_dir / "error.txt").unlink(missing_ok=True)
        run = _build_model(spec, run_dir, start)
        model = run.model
        _attach_logger(spec, run_dir, model, start)
        eval_callback, checkpoint, ready = _make_eval_checkpoint(spec, run_dir, run, start)
        label = f"{spec['algo']} on {spec['env_id']} seed {spec['seed']}"
        watch = EvaluationWatch(eval_callback, label)
        first = "" if start.fresh else f" from {int(model.num_timesteps)} episodes"
        print(  # the run's first line: a long first iteration or evaluation is then no silence
            f"[{time.strftime('%H:%M:%S')}] {label}: training{first} to {spec['budget']} episodes, evaluating every "
            f"{spec['eval_freq']} episodes ({watch.describe()})",
            flush=True,
        )
        callbacks = _run_callbacks(spec, label, run, eval_callback, checkpoint, start)
        if not start.fresh:
            summary["resumed_at"] = int(model.num_timesteps)
        _record_attempt(run_dir, event="start", num_timesteps=int(model.num_timesteps))
        # <= 0 when a checkpoint of the last iteration resumes (whole iterations overshoot): learn runs none
        remaining = max(spec["budget"] * run.steps_per_episode - model.num_timesteps, 0)
        model.learn(remaining, callback=CallbackList(callbacks), reset_num_timesteps=start.fresh)
        _save_final(run_dir, run, checkpoint, ready)
        summary.update(_finished_entries(model, eval_callback, watch))
    except RunPaused as paused:
        summary.update(
            status="paused",
            num_timesteps=paused.num_timesteps,
            episodes=eval_callback.episodes_done(),  # the same as num_timesteps but for a step-based run
            reason=paused.reason,
        )
    except Exception as error:  # noqa: BLE001  (one failed run must not take the others down)
        (run_dir / "error.txt").write_text(traceback.format_exc())
        summary.update(status="error", error=f"{type(error).__name__}: {error}")
    finally:
        if checkpoint is not None:
            checkpoint.close()
    summary["wall_s"] = round(time.perf_counter() - begin, 2)
    _close_attempt(run_dir, summary)
    return summary
