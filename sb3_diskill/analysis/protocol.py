"""The paper's evaluation protocol (:func:`evaluate_black_box`) and its per-context result (:class:`EvalResult`).

Protocol (docs/FIDELITY.md, "The evaluation protocol"; paper Sec. 5):
sample contexts from the env's context distribution
p(c) (``env.unwrapped.sample_contexts``), choose the expert by *sampling* from the gating pi(o|c)
(``policy.select_experts(contexts, deterministic=False)``; BBRL's single expert is always chosen), execute
that expert's *mean* parameters (``policy.expert_params(..., sample=False)``) in one batched
``env.unwrapped.execute``, and record the mean return and the success rate (the task's success flag at the end
of the episode). The policy is used through the :class:`~sb3_diskill.moe.policies.MixturePolicy` contract only.

On a replanning task (the env's ``replan`` set; :mod:`sb3_diskill.moe.replanning`) the expert is drawn once per
context from the gating at the start context and kept for the episode; each plan executes that expert's mean at
the plan's observation, all contexts batched plan by plan (:func:`execute_episodes`: m + 2 env calls); return,
success and mode are those of the whole episode, and the env's episode randomness (e.g. a goal switch) is drawn
from ``rng`` as well.

The callback that runs it during training is :class:`sb3_diskill.analysis.evaluation.BlackBoxEvalCallback`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.vec_env import VecEnv

from sb3_diskill.analysis.envs import black_box_env
from sb3_diskill.moe.policies import MixturePolicy, mixture_policy

__all__ = ["EvalResult", "evaluate_black_box", "execute_episodes", "replans"]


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
    :param params: (n, dtheta) the executed parameters (None: not kept; a replanning task's plans are in
        ``plan_params``)
    :param modes: (n,) the task's mode label of each episode (``infos["mode"]``; None: the task has no labels)
    :param plan_params: (n, m, dtheta) the parameters of every plan of a replanning task (None: no replanning)
    :param plans: (n,) the plans each episode ran (None: no replanning)
    """

    contexts: np.ndarray
    experts: np.ndarray
    returns: np.ndarray
    successes: np.ndarray
    lengths: np.ndarray
    params: np.ndarray | None = None
    modes: np.ndarray | None = None
    plan_params: np.ndarray | None = None
    plans: np.ndarray | None = None

    @classmethod
    def from_episodes(
        cls, contexts: np.ndarray, experts: th.Tensor, returns: np.ndarray, infos: dict[str, Any], **kept: Any
    ) -> EvalResult:
        """The result of executed episodes: their returns and the infos' ``success``, ``trajectory_length`` and
        ``mode`` (zeros, or None for the modes, where the task reports none).

        :param contexts: (n, dc) the contexts
        :param experts: (n,) the chosen experts
        :param returns: (n,) the returns
        :param infos: the env's infos of the batch
        :param kept: the other fields (``params``, ``plan_params``, ``plans``)
        """
        n = contexts.shape[0]
        return cls(
            contexts=contexts,
            experts=experts.cpu().numpy(),
            returns=np.asarray(returns, dtype=np.float64),
            successes=np.asarray(infos.get("success", np.zeros(n)), dtype=bool),
            lengths=np.asarray(infos.get("trajectory_length", np.zeros(n)), dtype=np.int64),
            modes=np.asarray(infos["mode"], dtype=np.int64) if "mode" in infos else None,
            **kept,
        )

    @property
    def mean_reward(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std_reward(self) -> float:
        return float(np.std(self.returns))

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.successes))


def replans(bb_env: Any) -> bool:
    """Whether a black-box env (:func:`~sb3_diskill.analysis.envs.black_box_env`) replans (its ``replan`` set).

    :param bb_env: the env, or the stand-in of a VecEnv whose envs live in other processes
    :return: whether it replans (an env without the attribute does not)
    """
    venv = None if isinstance(bb_env, gym.Env) else getattr(bb_env, "_venv", None)
    if isinstance(venv, VecEnv):  # ask first: reading an attribute an env lacks ends a subprocess worker
        return bool(venv.has_attr("replan")) and venv.get_attr("replan", indices=[0])[0] is not None
    return getattr(bb_env, "replan", None) is not None


def execute_episodes(
    policy: MixturePolicy,
    bb_env: Any,
    contexts: np.ndarray,
    experts: th.Tensor,
    sample: bool = False,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray]:
    """Run one episode per (context, expert) pair in one batch: the expert's mean (or a sample) at the context, or on
    a replanning env at every plan's observation, the expert kept for the episode.

    Replanning runs the plan loop the algorithms train with, batched over the pairs: one ``start_plans``, one
    ``execute_plan`` per plan, one ``plan_results`` (m + 2 env calls; the env's ``execute_plans`` with the policy
    in-process, but through the methods that also cross a process boundary).

    :param policy: the mixture policy
    :param bb_env: the black-box env
    :param contexts: (B, dc) valid (start) contexts
    :param experts: (B,) long, the expert of each episode
    :param sample: draw the parameters from the experts (torch's global generator) instead of taking their means
    :param rng: replanning: the generator the env's ``np_random`` is seeded from before ``start_plans`` (the task's
        episode randomness, e.g. a goal switch; None: the env's own)
    :return: returns (B,), the env's infos, and the parameters: (B, dtheta), or (B, m, dtheta) for a replanning env
        (the plans after a row ended: the parameters given, which the env ignored)
    """
    if not replans(bb_env):
        with th.no_grad():
            params_np = policy.expert_params(policy._as_contexts(contexts), experts, sample=sample).cpu().numpy()
        returns, infos = bb_env.execute(contexts, params_np)
        return returns, infos, params_np
    if rng is not None:  # also through a VecEnv's stand-in, which forwards the assignment to its env
        bb_env.np_random = np.random.default_rng(rng.integers(2**63))
    observations, params = bb_env.start_plans(contexts), []
    for _ in range(int(bb_env.num_plans)):
        with th.no_grad():
            inputs = policy._as_expert_inputs(observations, "plan observations")  # (B, d_obs)
            params.append(policy.expert_params(inputs, experts, sample=sample).cpu().numpy())  # (B, dtheta)
        following = bb_env.execute_plan(params[-1])
        if following is None:  # after the last plan (or every row ended)
            break
        observations = following
    returns, infos = bb_env.plan_results()
    params += [params[-1]] * (int(bb_env.num_plans) - len(params))
    return returns, infos, np.stack(params, axis=1)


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
    if replans(bb_env):
        return _evaluate_plans(policy, bb_env, contexts_np, rng, deterministic)
    with th.random.fork_rng(devices=[]), th.no_grad():
        th.manual_seed(int(rng.integers(2**63)))
        contexts = policy._as_contexts(contexts_np)  # (n, dc)
        experts = policy.select_experts(contexts, deterministic=deterministic)  # (n,) o ~ pi(o|c)
        params = policy.expert_params(contexts, experts, sample=False)  # (n, dtheta) the expert's mean
    params_np = params.cpu().numpy()  # (n, dtheta)
    returns, infos = bb_env.execute(contexts_np, params_np)
    return EvalResult.from_episodes(contexts_np, experts, returns, infos, params=params_np)


def _evaluate_plans(
    policy: MixturePolicy, bb_env: Any, contexts_np: np.ndarray, rng: np.random.Generator, deterministic: bool
) -> EvalResult:
    """:func:`evaluate_black_box` on a replanning env: o ~ pi(o|c) at the start context, kept for the episode; its
    mean at every plan (:func:`execute_episodes`)."""
    with th.random.fork_rng(devices=[]), th.no_grad():
        th.manual_seed(int(rng.integers(2**63)))
        contexts = policy._as_contexts(contexts_np)  # (n, dc) start contexts
        experts = policy.select_experts(contexts, deterministic=deterministic)  # (n,) o ~ pi(o|c)
    # the episodes' randomness (e.g. goal switches) from rng too: the same rng, the same evaluation
    returns, infos, plan_params = execute_episodes(policy, bb_env, contexts_np, experts, rng=rng)  # (n, m, dtheta)
    plans = np.asarray(infos["plans_executed"], dtype=np.int64) if "plans_executed" in infos else None
    return EvalResult.from_episodes(contexts_np, experts, returns, infos, plan_params=plan_params, plans=plans)
