"""Resumable runs: one checkpoint file per run, written atomically, from which a stopped run continues exactly.

A checkpoint (``<run folder>/checkpoint.zip``) holds everything the rest of the run depends on:

- ``model.zip``: the model as :meth:`~sb3_diskill.common.black_box_algorithm.BlackBoxAlgorithm.save` writes it
  (networks, optimiser states, the algorithm's torch variables such as ``return_history``, its generator and
  counters);
- ``state.json``: the random states that live outside the model (torch's global generator, CUDA's where it is in
  use, numpy's global generator, Python's ``random``, both envs' ``np_random``, the model's own generator, to be
  sure), the evaluation callback's history and generator
  (:meth:`~sb3_diskill.analysis.evaluation.BlackBoxEvalCallback.state_dict`), the model's device and the episode
  count.

Resuming loads the model, puts every random state back once ``learn`` has set itself up (SB3's ``_setup_learn``
resets the env, which draws from its generator), rewrites ``evaluations.npz`` and ``progress.csv`` as they were at
the checkpoint (an evaluation or a log row made after it is made again) and trains the remaining episodes. The
evaluations are then the same as those of a run that was never stopped (tested on the bandit and on 5LR, also
with a learning-rate schedule). The TensorBoard analysis plots continue on the same iteration count.

Checkpoints are written between iterations: after every iteration that evaluated, at least every ``interval_s``
seconds of wall time, and when the run is paused (a deadline, an episode count, or SIGTERM: the run finishes the
iteration it is in, saves and stops). The file is replaced atomically, so a run killed at any moment keeps the previous
one. Loading a checkpoint unpickles the model's data (SB3's format): it is the run's own file, not one to accept
from others (use ``load(safe=True)`` on a ``model.zip`` for those).

A finished run removes its checkpoint and keeps, beside ``model.zip``, ``final_state.json`` (:data:`FINAL_STATE_NAME`):
the checkpoint's ``state.json`` as it is when ``learn`` returns, less the evaluation history that
``evaluations.npz`` holds already (no second copy of the model or of the evaluations, no TensorBoard). The
final ``model.zip`` and ``final_state.json`` together are a checkpoint at the run's budget, from which
``evaluate --extend`` continues the run to a larger budget exactly as an uninterrupted run of that budget would have
gone on. A run that finished before ``final_state.json`` existed has no random states: its continuation reseeds
them (:func:`continuation_seed`, :func:`reseed_random_state`) and rebuilds the evaluation history from its
``evaluations.npz`` (:func:`eval_state_from_npz`).
"""

from __future__ import annotations

import base64
import io
import json
import random
import signal
import time
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import CSVOutputFormat

from sb3_diskill.analysis.evaluation import BlackBoxEvalCallback
from sb3_diskill.saving.atomic import atomic_write_bytes, atomic_write_text

#: name of the checkpoint in a run folder
CHECKPOINT_NAME = "checkpoint.zip"
#: a finished run's continuation state beside its ``model.zip`` (the checkpoint's ``state.json`` at the budget)
FINAL_STATE_NAME = "final_state.json"
#: the wall clock of the checkpoint interval (a name of its own, so tests can drive it)
_clock = time.monotonic
#: bump when the layout changes; older checkpoints are refused with a clear error
CHECKPOINT_VERSION = 1
# The checkpoint zip's own members: the algorithm's SB3 zip and the run's state (JSON)
_MODEL_MEMBER, _STATE_MEMBER = "model.zip", "state.json"


class RunPaused(Exception):
    """Raised out of ``learn`` when a paused run would start its next iteration (a deadline, an episode count,
    SIGTERM): its checkpoint and the log row of its last iteration are written.

    :param num_timesteps: episodes done when it paused
    :param reason: why it paused
    """

    def __init__(self, num_timesteps: int, reason: str) -> None:
        super().__init__(f"paused at {num_timesteps} episodes ({reason})")
        self.num_timesteps = int(num_timesteps)
        self.reason = reason


# ----------------------------------------------------------------------------------- random states
def _np_generator_of(env: Any) -> np.random.Generator | None:
    unwrapped = getattr(env, "unwrapped", env)
    return getattr(unwrapped, "_np_random", None)


def capture_random_state(model: Any, envs: dict[str, Any]) -> dict[str, Any]:
    """Every random state a run draws from, as plain data (JSON).

    :param model: the algorithm (its ``_rng``, a numpy generator, where it has one)
    :param envs: name -> env whose ``np_random`` to keep (None where it has not been seeded yet)
    :return: the states
    """
    mt_name, keys, pos, has_gauss, cached = np.random.get_state()
    state: dict[str, Any] = {
        "torch": base64.b64encode(th.get_rng_state().numpy().tobytes()).decode("ascii"),
        "numpy": [mt_name, np.asarray(keys).tolist(), int(pos), int(has_gauss), float(cached)],
        "python": _to_lists(random.getstate()),
        "envs": {},
    }
    if th.cuda.is_available() and th.cuda.is_initialized():
        state["cuda"] = [base64.b64encode(s.numpy().tobytes()).decode("ascii") for s in th.cuda.get_rng_state_all()]
    if isinstance(getattr(model, "_rng", None), np.random.Generator):
        state["model_rng"] = model._rng.bit_generator.state
    for name, env in envs.items():
        generator = _np_generator_of(env)
        state["envs"][name] = None if generator is None else generator.bit_generator.state
    return state


def restore_random_state(state: dict[str, Any], model: Any, envs: dict[str, Any]) -> None:
    """Put back what :func:`capture_random_state` captured.

    :param state: its result
    :param model: the algorithm
    :param envs: the same names as when it was captured
    """
    torch_state = np.frombuffer(base64.b64decode(state["torch"]), dtype=np.uint8).copy()
    th.set_rng_state(th.from_numpy(torch_state))
    mt_name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((mt_name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    random.setstate(_to_tuples(state["python"]))
    if "cuda" in state:
        th.cuda.set_rng_state_all(
            [th.from_numpy(np.frombuffer(base64.b64decode(s), dtype=np.uint8).copy()) for s in state["cuda"]]
        )
    if "model_rng" in state:
        model._rng.bit_generator.state = state["model_rng"]
    for name, env_state in state["envs"].items():
        if env_state is None:
            continue
        if name not in envs:
            raise KeyError(f"the checkpoint holds the random state of env {name!r}; given: {sorted(envs)}")
        unwrapped = getattr(envs[name], "unwrapped", envs[name])
        generator = np.random.Generator(getattr(np.random, env_state["bit_generator"])())
        generator.bit_generator.state = env_state
        unwrapped.np_random = generator


def continuation_seed(seed: int, budget: int, stream: int = 0) -> int:
    """The seed of a continuation of a run that kept no random states (finished before ``final_state.json``).

    ``numpy.random.SeedSequence([seed, budget, stream])``'s first 32-bit word: deterministic in the run's seed and
    the budget it finished at, a different stream per ``stream`` (0: the run's generators, 1: the evaluation's).

    :param seed: the run's seed
    :param budget: the budget the run finished at (episodes)
    :param stream: which generator
    :return: a seed in [0, 2**32)
    """
    return int(np.random.SeedSequence([int(seed), int(budget), int(stream)]).generate_state(1)[0])


def reseed_random_state(seed: int, model: Any, envs: dict[str, Any]) -> None:
    """Seed every random state :func:`capture_random_state` keeps, from one seed (for a continuation without them).

    torch (and CUDA where in use), numpy's and Python's global generators get ``seed``; each env's ``np_random`` a
    generator of ``SeedSequence([seed, i])`` (i: its position in ``envs``). The model's own generator stays as its
    ``model.zip`` saved it (it is part of the model).

    :param seed: e.g. :func:`continuation_seed`
    :param model: the algorithm (unused: its generator is in its file)
    :param envs: name -> env
    """
    th.manual_seed(seed)  # also CUDA's generators
    np.random.seed(seed)
    random.seed(seed)
    for i, env in enumerate(envs.values()):
        unwrapped = getattr(env, "unwrapped", env)
        unwrapped.np_random = np.random.default_rng(np.random.SeedSequence([seed, i]))


def _to_lists(value: Any) -> Any:
    return [_to_lists(item) for item in value] if isinstance(value, (tuple, list)) else value


def _to_tuples(value: Any) -> Any:
    return tuple(_to_tuples(item) for item in value) if isinstance(value, list) else value


# ---------------------------------------------------------------------------------------- the file
def write_checkpoint(path: Path, model: Any, state: dict[str, Any], files: dict[str, bytes] | None = None) -> None:
    """Write ``model``, ``state`` and further ``files`` into one zip, atomically (the previous checkpoint survives a
    kill).

    :param path: the checkpoint file
    :param model: the algorithm
    :param state: plain data (JSON)
    :param files: further members, name -> content (e.g. a step-based run's ``VecNormalize`` statistics)
    """
    model_bytes = io.BytesIO()
    model.save(model_bytes)
    archive = io.BytesIO()
    with zipfile.ZipFile(archive, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(_MODEL_MEMBER, model_bytes.getvalue())
        zf.writestr(_STATE_MEMBER, json.dumps({"version": CHECKPOINT_VERSION, **state}))
        for name, content in (files or {}).items():
            if name in (_MODEL_MEMBER, _STATE_MEMBER):
                raise ValueError(f"files: {name!r} is the checkpoint's own member")
            zf.writestr(name, content)
    atomic_write_bytes(path, archive.getvalue())


def read_checkpoint(path: Path) -> tuple[bytes, dict[str, Any]]:
    """The model's bytes and the state of a checkpoint written by :func:`write_checkpoint`.

    :param path: the checkpoint file
    :return: (``model.zip``'s bytes, the state)
    :raises ValueError: a file that is not such a checkpoint, or one of another layout version
    """
    try:
        with zipfile.ZipFile(path) as zf:
            model_bytes = zf.read(_MODEL_MEMBER)
            state = json.loads(zf.read(_STATE_MEMBER))
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError) as error:
        raise ValueError(f"{path} is not a run checkpoint ({_MODEL_MEMBER} + {_STATE_MEMBER}): {error}") from error
    if state.get("version") != CHECKPOINT_VERSION:
        raise ValueError(
            f"{path}: checkpoint layout version {state.get('version')!r}, this code reads {CHECKPOINT_VERSION}; "
            "start the run anew with --overwrite"
        )
    return model_bytes, state


def write_final_state(path: Path, state: dict[str, Any]) -> None:
    """Write a finished run's continuation state (:data:`FINAL_STATE_NAME`), atomically.

    :param path: the file
    :param state: :meth:`RunCheckpoint.state` at the end of ``learn`` (plain data)
    """
    atomic_write_text(path, json.dumps({"version": CHECKPOINT_VERSION, **state}))


def read_final_state(path: Path) -> dict[str, Any]:
    """The state :func:`write_final_state` wrote.

    :param path: the file
    :return: the state (as a checkpoint's ``state.json``)
    :raises ValueError: another layout version
    """
    state = json.loads(Path(path).read_text())
    if state.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{path}: layout version {state.get('version')!r}, this code reads {CHECKPOINT_VERSION}")
    return state


def eval_state_from_npz(path: Path, upto: int, rng_seed: int) -> dict[str, Any]:
    """A :meth:`~sb3_diskill.analysis.evaluation.BlackBoxEvalCallback.state_dict` rebuilt from ``evaluations.npz``,
    for a run that finished before ``final_state.json`` kept it.

    Everything but the generator is in the file: the ``evaluations_*`` histories (checkpoints after ``upto``
    episodes are dropped; leading checkpoints without diversity, NaN rows in the file, are left out of the
    diversity lists as the callback had them), ``best_mean_reward`` (the best mean return so far) and
    ``_next_eval`` (recomputed by the callback from the episode count anyway). The generator of the evaluation
    contexts and expert choices is not in it: it gets a fresh one, ``numpy.random.default_rng(rng_seed)``.

    :param path: the run's ``evaluations.npz``
    :param upto: the run's episodes (its final model's)
    :param rng_seed: seed of the evaluation generator (e.g. :func:`continuation_seed` with ``stream=1``)
    :return: the state
    """
    with np.load(path) as data:
        arrays = {key: data[key] for key in data.files}
    keep = arrays["timesteps"] <= upto
    timesteps = arrays["timesteps"][keep]
    results = arrays["results"][keep]
    state: dict[str, Any] = {
        "rng": np.random.default_rng(rng_seed).bit_generator.state,
        "evaluations_timesteps": [int(t) for t in timesteps],
        "evaluations_results": results.tolist(),
        "evaluations_successes": arrays["successes"][keep].astype(bool).tolist()
        if "successes" in arrays
        else np.zeros(results.shape, dtype=bool).tolist(),
        "evaluations_length": arrays["ep_lengths"][keep].tolist()
        if "ep_lengths" in arrays
        else np.ones(results.shape, dtype=np.int64).tolist(),
        "best_mean_reward": float(results.mean(axis=1).max()) if len(results) else -float("inf"),
        "_next_eval": 0,
    }
    active = arrays.get("diversity_active")
    missing = 0
    if active is not None:
        # (N,): checkpoints with diversity
        measured = np.asarray(~np.isnan(np.asarray(active[keep], dtype=np.float64)).any(axis=1))
        missing = int(np.argmax(measured)) if measured.any() else len(measured)
    for key, name, dtype in (
        ("diversity_active", "evaluations_diversity_active", np.int64),
        ("diversity_successful", "evaluations_diversity_successful", np.int64),
        ("diversity_modes", "evaluations_diversity_modes", np.float64),
    ):
        values = arrays.get(key)
        state[name] = [] if values is None else np.asarray(values[keep][missing:]).astype(dtype).tolist()
    return state


def checkpoint_files(path: Path) -> dict[str, bytes]:
    """The further members of a checkpoint (``files`` of :func:`write_checkpoint`).

    :param path: the checkpoint file
    :return: name -> content (empty for a checkpoint without any)
    """
    with zipfile.ZipFile(path) as zf:
        return {name: zf.read(name) for name in zf.namelist() if name not in (_MODEL_MEMBER, _STATE_MEMBER)}


def trim_progress_csv(path: Path, num_timesteps: int) -> str:
    """The content of SB3's ``progress.csv`` up to ``num_timesteps`` episodes (rows logged later are dropped).

    :param path: the CSV (missing: empty)
    :param num_timesteps: the checkpoint's episodes
    :return: the header and the kept rows
    """
    if not path.is_file():
        return ""
    lines = path.read_text().splitlines(keepends=True)
    if not lines:
        return ""
    header = lines[0].rstrip("\n").split(",")
    if "time/total_timesteps" not in header:
        return "".join(lines)
    column = header.index("time/total_timesteps")
    kept = [lines[0]]
    for line in lines[1:]:
        cells = line.rstrip("\n").split(",")
        try:
            if int(float(cells[column])) > num_timesteps:
                break
        except (IndexError, ValueError):
            pass  # a row without the count: keep it with its neighbours
        kept.append(line)
    return "".join(kept)


def restore_progress_csv(logger: Any, content: str) -> None:
    """Write the kept ``progress.csv`` rows into the logger's fresh CSV output (SB3 opens it with ``w+``).

    :param logger: the run's SB3 logger
    :param content: from :func:`trim_progress_csv`
    """
    if not content:
        return
    for output in logger.output_formats:
        if isinstance(output, CSVOutputFormat):
            output.file.write(content)
            output.file.flush()
            output.keys = content.splitlines()[0].split(",")


# -------------------------------------------------------------------------------------- the callback
class RunCheckpoint(BaseCallback):
    """Write the run's checkpoint between iterations; on resume, put the random states back before training.

    A checkpoint is written when an iteration that evaluated, paused or came ``interval_s`` after the last
    checkpoint is complete: at the start of the next one (or at the end of training), when ``learn`` has counted it
    and logged it. Put it after the :class:`~sb3_diskill.analysis.evaluation.BlackBoxEvalCallback` in the callback
    list: its ``on_rollout_end`` decides from the evaluation of the same iteration.

    :param path: the checkpoint file
    :param eval_callback: the run's evaluation callback (its history goes into the checkpoint)
    :param envs: name -> env whose random state to keep (the training env and the evaluation env)
    :param interval_s: at most this many seconds of wall time between two checkpoints (also one after every
        evaluation)
    :param resume_state: the state of the checkpoint this run resumes from (None: a fresh run)
    :param deadline: a ``time.time()`` after which the run saves and pauses at the next iteration end (None: none)
    :param pause_at: pause once this many episodes are done (None: never; for tests and time-boxed sittings)
    :param handle_sigterm: pause at the next iteration end on SIGTERM (main thread only)
    :param stop_requested: polled at every iteration end: True pauses the run (e.g. a campaign's SIGTERM that came
        before this callback's handler was installed, or a stop flag shared between processes)
    :param ready: polled at every iteration end: False defers a due checkpoint (and a pause) to the next iteration
        end at which it is True (a step-based run can be resumed exactly only where all its envs start an episode);
        None: always ready
    :param extra_state: called at every save: further plain data for ``state.json`` (under ``"extra"``) and further
        files for the checkpoint (None: none)
    """

    def __init__(
        self,
        path: Path,
        eval_callback: BlackBoxEvalCallback,
        envs: dict[str, Any],
        interval_s: float = 600.0,
        resume_state: dict[str, Any] | None = None,
        deadline: float | None = None,
        pause_at: int | None = None,
        handle_sigterm: bool = True,
        stop_requested: Callable[[], bool] | None = None,
        ready: Callable[[], bool] | None = None,
        extra_state: Callable[[], tuple[dict[str, Any], dict[str, bytes]]] | None = None,
    ) -> None:
        super().__init__()
        if not interval_s > 0:
            raise ValueError(f"interval_s must be > 0 seconds, got {interval_s}")
        self.path = Path(path)
        self.eval_callback = eval_callback
        self.envs = envs
        self.interval_s = float(interval_s)
        self.resume_state = resume_state
        self.deadline = deadline
        self.pause_at = pause_at
        self.handle_sigterm = handle_sigterm
        self.stop_requested = stop_requested
        self.ready = ready
        self.extra_state = extra_state
        self.saves = 0
        self._last_save = _clock()
        self._sigterm = False
        self._paused: str | None = None
        self._save_pending = False
        self._previous_handler: Any = None

    def _init_callback(self) -> None:
        # Called at the end of SB3's _setup_learn, after its env.reset(): the last word on the random states.
        if self.resume_state is not None and self.resume_state.get("random") is not None:
            restore_random_state(self.resume_state["random"], self.model, self.envs)
        elif self.resume_state is not None and self.resume_state.get("reseed") is not None:  # none were kept
            reseed_random_state(int(self.resume_state["reseed"]), self.model, self.envs)
        self._last_save = _clock()
        if self.handle_sigterm:
            try:
                self._previous_handler = signal.signal(signal.SIGTERM, self._on_sigterm)
            except ValueError:  # not the main thread: no handler, the run is still checkpointed periodically
                self._previous_handler = None

    def _on_sigterm(self, signum: int, frame: Any) -> None:
        self._sigterm = True
        if callable(self._previous_handler):  # e.g. evaluate's own, which then starts no further run
            self._previous_handler(signum, frame)

    def _on_step(self) -> bool:
        return True

    def _pause_reason(self) -> str | None:
        if self._sigterm or (self.stop_requested is not None and self.stop_requested()):
            return "SIGTERM"
        if self.deadline is not None and time.time() >= self.deadline:
            return "time limit"
        if self.pause_at is not None and self.model.num_timesteps >= self.pause_at:
            return f"pause_at={self.pause_at}"
        return None

    def _ready(self) -> bool:
        return self.ready is None or self.ready()

    def _on_rollout_end(self) -> None:
        evaluated = self.eval_callback.evaluated_now()
        self._paused = self._pause_reason()
        due = evaluated or self._paused is not None or _clock() - self._last_save >= self.interval_s
        self._save_pending = self._save_pending or due  # a deferred save stays due (see ``ready``)

    def _on_rollout_start(self) -> None:
        # The previous iteration is complete only now: learn counts it (_n_updates, the progress of the learning-rate
        # schedules) and writes its log row after on_rollout_end.
        if not self._ready():
            return
        if self._save_pending:
            self.save()
        if self._paused is not None:
            raise RunPaused(self.model.num_timesteps, self._paused)

    def _on_training_end(self) -> None:
        if self._save_pending and self._ready():
            self.save()
        self.close()

    def close(self) -> None:
        """Give SIGTERM back to its previous handler (also when ``learn`` ended with :class:`RunPaused`)."""
        if self._previous_handler is not None:
            signal.signal(signal.SIGTERM, self._previous_handler)
            self._previous_handler = None

    def state(self) -> tuple[dict[str, Any], dict[str, bytes]]:
        """The checkpoint's ``state.json`` now (between two iterations, or after ``learn``) and its further files."""
        state = {
            "num_timesteps": int(self.model.num_timesteps),
            "device": str(self.model.device),
            "random": capture_random_state(self.model, self.envs),
            "eval_callback": self.eval_callback.state_dict(),
            "wall_time": time.time(),
        }
        files: dict[str, bytes] = {}
        if self.extra_state is not None:
            state["extra"], files = self.extra_state()
        return state, files

    def save(self) -> None:
        """Write the checkpoint now (between two iterations)."""
        self._save_pending = False
        state, files = self.state()
        write_checkpoint(self.path, self.model, state, files)
        self.saves += 1
        self._last_save = _clock()
