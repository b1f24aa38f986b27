"""The paper's evaluation protocol (:func:`evaluate_black_box`) and its per-context result (:class:`EvalResult`).

Protocol (docs/FIDELITY.md, "The evaluation protocol"; paper Sec. 5):
sample contexts from the env's context distribution
p(c) (``env.unwrapped.sample_contexts``), choose the expert by *sampling* from the gating pi(o|c)
(``policy.select_experts(contexts, deterministic=False)``; BBRL's single expert is always chosen), execute
that expert's *mean* parameters (``policy.expert_params(..., sample=False)``) in one batched
``env.unwrapped.execute``, and record the mean return and the success rate (the task's success flag at the end
of the episode). The policy is used through the :class:`~sb3_diskill.moe.policies.MixturePolicy` contract only.

The callback that runs it during training is :class:`sb3_diskill.analysis.evaluation.BlackBoxEvalCallback`.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.vec_env import VecEnv

from sb3_diskill.analysis.envs import black_box_env
from sb3_diskill.moe.policies import mixture_policy

__all__ = ["EvalResult", "evaluate_black_box"]


def _as_generator(rng: np.random.Generator | int | None) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


# ------------------------------------------------------------------------------------ protocol
@dataclass
class EvalResult:
    """One evaluation: per-context results of the protocol.

    :param contexts: (n, dc) evaluated contexts
    :param experts: (n,) chosen expert per context
    :param returns: (n,) episode returns
    :param successes: (n,) success flags
    :param lengths: (n,) simulator steps per episode (``trajectory_length``; 0 where the task has none)
    :param params: (n, dtheta) the executed parameters (None: not kept)
    :param modes: (n,) the task's mode label of each episode (``infos["mode"]``; None: the task has no labels)
    """

    contexts: np.ndarray
    experts: np.ndarray
    returns: np.ndarray
    successes: np.ndarray
    lengths: np.ndarray
    params: np.ndarray | None = None
    modes: np.ndarray | None = None

    @property
    def mean_reward(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std_reward(self) -> float:
        return float(np.std(self.returns))

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.successes))


def evaluate_black_box(
    model: BaseAlgorithm | BasePolicy,
    env: gym.Env | VecEnv | str,
    n_contexts: int = 500,
    rng: np.random.Generator | int | None = None,
    deterministic: bool = False,
) -> EvalResult:
    """Evaluate a black-box policy with the paper's protocol, in one batched ``execute``.

    Torch's global random state is left untouched (the expert sampling runs under a forked generator
    seeded from ``rng``), so evaluating during training does not change the training run.

    :param model: a DiSkilL/LinDi-SkilL/BBRL/SVSL model or its policy (a
        :class:`~sb3_diskill.moe.policies.MixturePolicy`)
    :param env: the evaluation env (id, Gymnasium env or VecEnv)
    :param n_contexts: number of contexts drawn from p(c)
    :param rng: random generator (or seed) for the contexts and the expert choice
    :param deterministic: take the argmax expert of the gating instead of sampling it (what
        ``predict(deterministic=True)`` and SB3's EvalCallback do); the paper samples
    :return: the per-context results
    """
    if int(n_contexts) != n_contexts or n_contexts < 1:
        raise ValueError(f"n_contexts must be a positive integer, got {n_contexts}")
    policy, bb_env, rng = mixture_policy(model), black_box_env(env), _as_generator(rng)
    contexts_np = np.asarray(bb_env.sample_contexts(int(n_contexts), rng), dtype=np.float64)  # (n, dc)
    with th.random.fork_rng(devices=[]), th.no_grad():
        th.manual_seed(int(rng.integers(2**63)))
        contexts = policy._as_contexts(contexts_np)  # (n, dc)
        experts = policy.select_experts(contexts, deterministic=deterministic)  # (n,) o ~ pi(o|c)
        params = policy.expert_params(contexts, experts, sample=False)  # (n, dtheta) the expert's mean
    params_np = params.cpu().numpy()  # (n, dtheta)
    returns, infos = bb_env.execute(contexts_np, params_np)
    n = contexts_np.shape[0]
    return EvalResult(
        contexts=contexts_np,
        experts=experts.cpu().numpy(),
        returns=np.asarray(returns, dtype=np.float64),
        successes=np.asarray(infos.get("success", np.zeros(n)), dtype=bool),
        lengths=np.asarray(infos.get("trajectory_length", np.zeros(n)), dtype=np.int64),
        params=params_np,
        modes=np.asarray(infos["mode"], dtype=np.int64) if "mode" in infos else None,
    )
