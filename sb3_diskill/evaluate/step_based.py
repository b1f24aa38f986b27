"""Step-based runs: SB3's PPO on the step-based twin of a black-box task, counted and evaluated in episodes.

The paper's step-based baseline (PPO, claims on 5LR and BPO) learns on ``diskill/<Task>Step-v0``: the same
dynamics and return as ``diskill/<Task>-v0``, with one torque action per simulator step. ``evaluate`` runs it with
the rest of a campaign under the black-box id, so that its run folder, budget and evaluations line up with the
black-box algorithms':

- **Budget and checkpoints in episodes.** A run's budget of B episodes is ``B x horizon`` simulator steps. The
  ``n_envs`` training envs run in lockstep (every task here has a fixed horizon and no early termination), so
  after ``t`` steps ``n_envs x floor(t / (n_envs x horizon))`` episodes are complete (:func:`episodes_done`).
- **Evaluation** (:class:`StepBasedEvalCallback`) at the first PPO iteration end at or past every multiple of
  ``eval_freq`` episodes: contexts drawn from p(c) as for the black-box algorithms (``sample_contexts`` of the
  black-box env, from the same random stream: the k-th evaluation of a seed has the contexts of the k-th evaluation
  of a black-box run of that seed), one episode each with PPO's deterministic (mean) action on the
  observations normalised with the training statistics (rl-zoo3's ``normalize``), the raw return and the task's
  success flag at the last step. ``evaluations.npz`` has the black-box layout (``timesteps`` in episodes); the
  diversity metrics do not apply (one policy, no experts).
- **Exact resume.** A checkpoint is written only at an iteration end where every env has just started an episode
  (:func:`at_episode_start`; for 16 x 1024 steps per iteration and 100- or 200-step episodes, every 25
  iterations): the envs' state is then their episode's context and their random generator, which the checkpoint
  holds with ``VecNormalize``'s statistics; PPO's own ``_last_obs`` and episode starts are in its saved model.
  A due checkpoint or pause waits for such an iteration end.
- **Logging.** TensorBoard and ``progress.csv`` count simulator steps, as SB3's PPO does.
- **Envs.** Training and evaluation envs are SB3's ``make_vec_env`` with
  :class:`~sb3_diskill.common.batched_vec_env.BatchedStepVecEnv` as its VecEnv class: the same observations, rewards,
  infos and random streams as rl-zoo3's ``DummyVecEnv`` of ``Monitor``-wrapped envs, bit for bit, with all envs
  stepped in one call of the task's ``step_batch`` (half the env time or less).
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize

from sb3_diskill.analysis.evaluation import BlackBoxEvalCallback, EvalResult
from sb3_diskill.common.batched_vec_env import BatchedStepVecEnv
from sb3_diskill_envs import STEP_BASED_IDS

if TYPE_CHECKING:
    from sb3_diskill_envs.step_batch import ContextualStepEnv

#: evaluate's step-based algorithms (class "module:Name", policy)
STEP_BASED_ALGOS: dict[str, tuple[str, str]] = {"ppo": ("stable_baselines3.ppo:PPO", "MlpPolicy")}
#: rl-zoo3 keys that shape the training env of a step-based run (not constructor arguments)
VEC_ENV_KEYS = frozenset({"n_envs", "normalize", "normalize_kwargs"})
#: the checkpoint member holding VecNormalize's statistics
VEC_NORMALIZE_FILE = "vecnormalize.pkl"
#: most envs stepped together in an evaluation
MAX_EVAL_ENVS = 100
#: ``make_vec_env``'s VecEnv class (SB3's hint names DummyVecEnv and SubprocVecEnv; it takes any VecEnv class
#: built from a list of env constructors, as BatchedStepVecEnv is)
_BATCHED_VEC_ENV = cast(Any, BatchedStepVecEnv)


def step_twin(env_id: str) -> str:
    """The step-based twin of a black-box id: ``diskill/Reacher5L-v0`` -> ``diskill/Reacher5LStep-v0``.

    :param env_id: black-box id
    :return: the twin's id
    :raises ValueError: a task without a step-based twin
    """
    name, _, version = env_id.rpartition("-")
    twin = f"{name}Step-{version}"
    if twin not in STEP_BASED_IDS:
        with_twin = sorted(i.replace("Step-", "-") for i in STEP_BASED_IDS)
        raise ValueError(f"step-based algorithms need a task with a step-based twin ({with_twin}), got {env_id!r}")
    return twin


def horizon_of(twin: str) -> int:
    """The fixed episode length of a step-based id (its ``max_episode_steps``)."""
    steps = gym.spec(twin).max_episode_steps
    if not steps:
        raise ValueError(f"{twin} has no max_episode_steps: step-based runs need a fixed horizon")
    return int(steps)


def make_training_env(
    twin: str, vec_env: dict[str, Any], seed: int, gamma: float, env_kwargs: dict[str, Any] | None = None
) -> VecEnv:
    """The training envs as rl-zoo3 builds them (``n_envs`` envs, ``VecNormalize`` with ``normalize``), batched.

    :param twin: step-based id
    :param vec_env: ``n_envs`` (default 1), ``normalize`` (bool) and ``normalize_kwargs`` of the YAML
    :param seed: the run's seed (env ``i`` gets ``seed + i``)
    :param gamma: the algorithm's discount (VecNormalize's return normalisation)
    :param env_kwargs: keyword arguments of the envs (the black-box env of the run gets the same)
    :return: the VecEnv
    """
    n_envs = int(vec_env.get("n_envs", 1))
    venv: VecEnv = make_vec_env(twin, n_envs, seed=seed, env_kwargs=env_kwargs, vec_env_cls=_BATCHED_VEC_ENV)
    if vec_env.get("normalize"):
        venv = VecNormalize(venv, gamma=gamma, **dict(vec_env.get("normalize_kwargs") or {}))
    return venv


def _envs(venv: VecEnv) -> list[gym.Env]:
    inner = venv.venv if isinstance(venv, VecNormalize) else venv
    if not isinstance(inner, (BatchedStepVecEnv, DummyVecEnv)):
        raise TypeError(
            f"a step-based run needs a BatchedStepVecEnv or DummyVecEnv (optionally in VecNormalize), got {type(inner)}"
        )
    return list(inner.envs)


def training_envs(venv: VecEnv) -> dict[str, gym.Env]:
    """The training envs by name (``env_0``, ...), whose random generators a checkpoint keeps."""
    return {f"env_{i}": env for i, env in enumerate(_envs(venv))}


def episodes_done(model: BaseAlgorithm, horizon: int) -> int:
    """Complete episodes after ``model.num_timesteps`` steps of ``model.n_envs`` envs in lockstep."""
    return int(model.num_timesteps // (model.n_envs * horizon)) * int(model.n_envs)


def at_episode_start(model: BaseAlgorithm, horizon: int) -> bool:
    """Whether every training env has just started an episode (the only place a step-based run resumes exactly)."""
    return (model.num_timesteps // model.n_envs) % horizon == 0


def capture_env_state(venv: VecEnv) -> tuple[dict[str, Any], dict[str, bytes]]:
    """What a checkpoint at an episode start needs of the training envs besides their random generators.

    :param venv: the training VecEnv
    :return: ``{"contexts": [...]}`` (each env's current context) and ``VecNormalize``'s pickled statistics
    """
    envs = [cast("ContextualStepEnv", env.unwrapped) for env in _envs(venv)]  # the step-based twin's envs
    contexts = [np.asarray(env.context, dtype=np.float64).tolist() for env in envs]
    files = {VEC_NORMALIZE_FILE: pickle.dumps(venv)} if isinstance(venv, VecNormalize) else {}
    return {"contexts": contexts}, files


def restore_env_state(venv: VecEnv, state: dict[str, Any], files: dict[str, bytes]) -> None:
    """Put the training envs back at the checkpoint's episode start (before ``learn``; the random generators
    follow in :class:`~sb3_diskill.evaluate.checkpoints.RunCheckpoint`).

    Each env is reset to its checkpointed context (a reset with a given context draws nothing), below
    ``VecNormalize``, whose statistics are then replaced by the checkpoint's.

    :param venv: a fresh training VecEnv of the same settings
    :param state: from :func:`capture_env_state`
    :param files: the checkpoint's further files
    """
    envs = _envs(venv)
    if len(state["contexts"]) != len(envs):
        raise ValueError(f"the checkpoint has {len(state['contexts'])} training envs, the run {len(envs)}")
    for env, context in zip(envs, state["contexts"], strict=True):
        env.reset(options={"context": np.asarray(context, dtype=np.float64)})
    if isinstance(venv, VecNormalize):
        if VEC_NORMALIZE_FILE not in files:
            raise ValueError(f"the checkpoint has no {VEC_NORMALIZE_FILE}, the run normalises its observations")
        saved = pickle.loads(files[VEC_NORMALIZE_FILE])  # the run's own checkpoint (see checkpoints' docstring)
        venv.obs_rms, venv.ret_rms = saved.obs_rms, saved.ret_rms


def evaluate_step_based(model: BaseAlgorithm, contexts: np.ndarray, venv: VecEnv) -> EvalResult:
    """One episode per context with the deterministic (mean) action, on observations normalised as in training.

    :param model: the step-based model (its ``VecNormalize``, if any, normalises the observations; not updated)
    :param contexts: (n, dc), n a multiple of ``venv.num_envs``
    :param venv: envs of the step-based twin (not normalised), stepped together ``venv.num_envs`` contexts at a time
    :return: the raw returns summed over each episode, the success flag of its last step, its length
    """
    n, m = contexts.shape[0], venv.num_envs
    if n % m:
        raise ValueError(f"contexts: {n} is not a multiple of the {m} evaluation envs")
    normalizer = model.get_vec_normalize_env()
    returns, successes = np.zeros(n), np.zeros(n, dtype=bool)
    lengths = np.zeros(n, dtype=np.int64)
    for start in range(0, n, m):
        venv.set_options([{"context": context} for context in contexts[start : start + m]])
        obs = venv.reset()
        running = np.ones(m, dtype=bool)  # every task here ends all its episodes at the same step
        while running.any():
            assert not isinstance(obs, tuple)  # the twins' observations are arrays
            actions, _ = model.predict(obs if normalizer is None else normalizer.normalize_obs(obs), deterministic=True)
            obs, rewards, dones, infos = venv.step(actions)
            returns[start : start + m] += np.where(running, rewards, 0.0)
            lengths[start : start + m] += running
            for i in np.flatnonzero(dones & running):
                successes[start + i] = bool(infos[i].get("success", False))
            running &= ~dones
    return EvalResult(contexts, np.zeros(n, dtype=np.int64), returns, successes, lengths)


def load_with_statistics(
    algo_class: type[BaseAlgorithm], model_path: Path, stats_path: Path | None, venv: VecEnv
) -> BaseAlgorithm:
    """A saved step-based model with the observation statistics it trained with, for :func:`evaluate_step_based`.

    :param algo_class: its algorithm (``PPO``)
    :param model_path: its ``model.zip`` (or an exported ``<env name>.zip``)
    :param stats_path: the run's :data:`VEC_NORMALIZE_FILE` (rl-zoo3's ``vecnormalize.pkl``); None for a model
        trained without ``normalize``
    :param venv: envs of the step-based twin; with statistics, they become the model's env inside a frozen
        ``VecNormalize`` (statistics not updated, rewards not normalised)
    :return: the model, on the CPU
    """
    env: VecEnv = venv
    if stats_path is not None:
        env = VecNormalize.load(str(stats_path), venv)
        env.training, env.norm_reward = False, False
    return algo_class.load(model_path, env=env, device="cpu")


def eval_batch(n: int) -> int:
    """The largest number of envs up to :data:`MAX_EVAL_ENVS` that divides ``n`` contexts."""
    return max(d for d in range(1, min(n, MAX_EVAL_ENVS) + 1) if n % d == 0)


class StepBasedEvalCallback(BlackBoxEvalCallback):
    """:class:`~sb3_diskill.analysis.evaluation.BlackBoxEvalCallback` for a step-based model: episodes from its steps
    (:func:`episodes_done`), contexts from the black-box env's p(c), episodes on the step-based twin
    (:func:`evaluate_step_based`). No diversity metrics (one policy).

    :param eval_env: the black-box env (id or env) whose ``sample_contexts`` draws the evaluation contexts
    :param twin: its step-based id
    :param env_kwargs: keyword arguments of the twin's evaluation envs
    :param kwargs: the other arguments of :class:`~sb3_diskill.analysis.evaluation.BlackBoxEvalCallback`
    """

    def __init__(self, eval_env: Any, twin: str, env_kwargs: dict[str, Any] | None = None, **kwargs: Any) -> None:
        kwargs["n_diversity_contexts"] = 0
        super().__init__(eval_env, **kwargs)
        self.twin = twin
        self.horizon = horizon_of(twin)
        self._venv = make_vec_env(
            twin, eval_batch(self.n_eval_contexts), env_kwargs=env_kwargs, vec_env_cls=_BATCHED_VEC_ENV
        )

    def episodes_done(self) -> int:
        return episodes_done(self.model, self.horizon)

    def _run_protocol(self) -> EvalResult:
        contexts = np.asarray(self.eval_env.sample_contexts(self.n_eval_contexts, self._rng), dtype=np.float64)
        # the draw with which evaluate_black_box seeds its expert choice: a black-box run with the callback's seed is
        # then evaluated on the same contexts at every checkpoint
        self._rng.integers(2**63)
        return evaluate_step_based(self.model, contexts, self._venv)
