"""Diversity metrics: how many different skills solve a context (numbers for what the paper shows as pictures).

The paper shows diversity only as pictures (Fig. 2b: experts active per context; Figs. 4-6: different solutions
to the same context). Per evaluation context c this module counts:

- **active experts**: those with gating ``pi(o|c) >= 1 / (2K)`` (K experts; the threshold scales with K, so
  that a uniform gating makes every expert active and one expert cannot be active alone below half its share).
  A gating equal to the threshold up to rounding (64 ulps, relative) counts as active
  (:func:`sb3_diskill.moe.mixture.active_mask`, with which the plots draw Fig. 2b). BBRL's one expert has
  ``pi(0|c) = 1``, threshold 1/2;
- **successful skills**: active experts whose *mean* parameters ``mu_o(c)`` succeed when executed in c (the
  task's ``success`` flag). BBRL has at most one by construction;
- **solution modes**: the number of distinct labels ``infos["mode"] >= 0`` among the successful skills (the
  task's label of the simulated episode, e.g. the side on which the box passes the obstacle; see
  ``mode_names`` of each task). NaN where the task defines no label (the key is absent).

Averaged over the contexts: :attr:`DiversityResult.active_experts`, :attr:`~DiversityResult.successful_skills`,
:attr:`~DiversityResult.multi_skill_contexts` (fraction of contexts with >= 2 successful skills, the paper's
"two or more experts active in most parts of the context region" with success required) and
:attr:`~DiversityResult.solution_modes`.

No random number is drawn (the gating is evaluated, not sampled; the means are executed), so computing these
during training leaves every random stream of a run as it was. All active (context, expert) pairs are executed
in one batched ``execute``.

On a replanning task (the env's ``replan`` set; :mod:`sb3_diskill.moe.replanning`) an expert's episode in c is
the closed loop of its means: the expert kept for the episode, its mean at every plan's observation
(:func:`~sb3_diskill.analysis.protocol.execute_episodes`, all active pairs batched plan by plan: m + 2 env calls).
The gating and the activity test are those of the start context c. The randomness of such episodes that the
context does not fix (e.g. whether a goal switches) is drawn per pair, from a generator of ``episode_seed``, and
the env's own generator is put back afterwards (:func:`~sb3_diskill.analysis.envs.episode_randomness`), so that
the counts are reproducible and the run's random streams stay as they were. Each pair has its own draw (the env
draws per row of a batch): a context's count is over its experts' episodes, not over one shared episode, which
would need a batch per expert over every context (K n episodes instead of the active pairs).
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.vec_env import VecEnv

from sb3_diskill.analysis.envs import black_box_env, episode_randomness
from sb3_diskill.analysis.protocol import EvalResult, execute_episodes, replans
from sb3_diskill.moe.mixture import THRESHOLD_ULPS, active_mask, active_threshold
from sb3_diskill.moe.policies import mixture_policy

__all__ = ["DiversityResult", "active_mask", "active_threshold", "diversity_from_outcomes", "evaluate_diversity"]

#: the activity test's rounding allowance for float64 gatings (:data:`~sb3_diskill.moe.mixture.THRESHOLD_ULPS`)
THRESHOLD_RTOL = THRESHOLD_ULPS * float(np.finfo(np.float64).eps)


@dataclass
class DiversityResult:
    """Diversity of a policy on a batch of contexts: per-context counts and their averages.

    :param contexts: (n, dc) the contexts
    :param gating: (n, K) pi(o|c)
    :param threshold: activity threshold, ``1 / (2K)``
    :param active: (n, K) pi(o|c) >= threshold
    :param successful: (n, K) active and the expert's mean succeeds in the context
    :param returns: (n, K) return of each active expert's mean (NaN where not active)
    :param modes: (n, K) the task's mode label of each active expert's episode (-1 where not active, where the
        episode has no mode, or where the task has no labels)
    :param mode_names: the task's mode names (label = index; empty: no labels)
    :param has_modes: whether the task labels modes (``infos["mode"]``)
    :param n_active: (n,) active experts per context
    :param n_successful: (n,) successful skills per context
    :param n_modes: (n,) distinct modes among the successful skills (float; NaN without labels)
    """

    contexts: np.ndarray
    gating: np.ndarray
    threshold: float
    active: np.ndarray
    successful: np.ndarray
    returns: np.ndarray
    modes: np.ndarray
    mode_names: tuple[str, ...]
    has_modes: bool
    n_active: np.ndarray
    n_successful: np.ndarray
    n_modes: np.ndarray

    @property
    def num_experts(self) -> int:
        return int(self.gating.shape[1])

    @property
    def active_experts(self) -> float:
        """Mean number of active experts per context."""
        return float(np.mean(self.n_active))

    @property
    def successful_skills(self) -> float:
        """Mean number of successful skills per context."""
        return float(np.mean(self.n_successful))

    @property
    def multi_skill_contexts(self) -> float:
        """Fraction of contexts with two or more successful skills."""
        return float(np.mean(self.n_successful >= 2))

    @property
    def solution_modes(self) -> float:
        """Mean number of distinct solution modes per context (NaN where the task has no labels)."""
        return float(np.mean(self.n_modes)) if self.has_modes else float("nan")


def diversity_from_outcomes(
    contexts: np.ndarray,
    gating: np.ndarray,
    successes: np.ndarray,
    returns: np.ndarray | None = None,
    modes: np.ndarray | None = None,
    mode_names: tuple[str, ...] = (),
) -> DiversityResult:
    """The diversity counts from the gating and the outcomes of the experts' means (entries of inactive experts are
    ignored).

    :param contexts: (n, dc)
    :param gating: (n, K) pi(o|c), rows summing to one
    :param successes: (n, K) bool, success of expert o's mean in context c
    :param returns: (n, K) their returns (None: NaN)
    :param modes: (n, K) int mode labels of their episodes, -1 for none (None: the task has no labels)
    :param mode_names: the task's mode names
    :return: the result
    """
    contexts = np.asarray(contexts, dtype=np.float64)
    gating = np.asarray(gating)
    if not np.issubdtype(gating.dtype, np.floating):
        gating = gating.astype(np.float64)
    if gating.ndim != 2 or gating.shape[0] < 1 or gating.shape[1] < 1:
        raise ValueError(f"gating must have shape (n, K) with n, K >= 1, got {gating.shape}")
    n, num_experts = gating.shape
    if contexts.ndim != 2 or contexts.shape[0] != n:
        raise ValueError(f"contexts must have shape ({n}, dc), got {contexts.shape}")
    if not np.all(np.isfinite(gating)) or np.any(gating < 0) or not np.allclose(gating.sum(axis=1), 1.0, atol=1e-6):
        raise ValueError("gating must hold probabilities >= 0 with rows summing to one")
    successes = np.asarray(successes)
    if successes.shape != (n, num_experts) or successes.dtype != bool:
        raise ValueError(
            f"successes must be a bool array of shape {(n, num_experts)}, got {successes.dtype} {successes.shape}"
        )
    returns = np.full((n, num_experts), np.nan) if returns is None else np.asarray(returns, dtype=np.float64)
    if returns.shape != (n, num_experts):
        raise ValueError(f"returns must have shape {(n, num_experts)}, got {returns.shape}")
    has_modes = modes is not None
    modes = np.full((n, num_experts), -1, dtype=np.int64) if modes is None else np.asarray(modes)
    if modes.shape != (n, num_experts) or modes.dtype.kind not in "iu":
        raise ValueError(f"modes must be an integer array of shape {(n, num_experts)}, got {modes.dtype} {modes.shape}")

    threshold = active_threshold(num_experts)
    active = active_mask(gating, expert_axis=1)  # (n, K)
    successful = active & successes  # (n, K)
    modes = np.where(active, modes, -1).astype(np.int64)  # (n, K)
    # distinct labels >= 0 among the successful skills: sort each row, count the first of every run of equal labels
    labels = np.sort(np.where(successful, modes, -1), axis=1)  # (n, K)
    first = np.ones_like(labels, dtype=bool)
    first[:, 1:] = labels[:, 1:] != labels[:, :-1]
    n_modes = ((labels >= 0) & first).sum(axis=1).astype(np.float64)  # (n,)
    return DiversityResult(
        contexts=contexts,
        gating=gating,
        threshold=threshold,
        active=active,
        successful=successful,
        returns=np.where(active, returns, np.nan),
        modes=modes,
        mode_names=tuple(mode_names),
        has_modes=has_modes,
        n_active=active.sum(axis=1),
        n_successful=successful.sum(axis=1),
        n_modes=n_modes if has_modes else np.full(n, np.nan),
    )


def evaluate_diversity(
    model: BaseAlgorithm | BasePolicy,
    env: gym.Env | VecEnv | str,
    contexts: np.ndarray,
    executed: EvalResult | None = None,
    episode_seed: int = 0,
) -> DiversityResult:
    """Diversity of a black-box policy on the given contexts: the gating of every context, then the mean of every
    active (context, expert) pair executed in one batched ``execute``. Draws no random numbers.

    On a replanning env every active pair runs its closed-loop episode (the expert's mean at every plan's
    observation), all pairs batched plan by plan, ``executed`` unused (see the module docstring).

    An episode is a function of its context and parameters (the tasks' ``execute`` draws nothing), so a pair whose
    episode ``executed`` holds already, the same context and bit for bit the same parameters, takes that episode's
    outcome instead of being executed again (the evaluation protocol has run the mean of one expert per context):
    the result is the same, in fewer episodes.

    :param model: a DiSkilL/LinDi-SkilL/BBRL/SVSL model or its policy
    :param env: the evaluation env (id, Gymnasium env or VecEnv)
    :param contexts: (n, dc) valid contexts, n >= 1
    :param executed: episodes already run at the first rows of ``contexts`` (row i: ``executed.contexts[i]`` with
        expert ``executed.experts[i]``'s parameters ``executed.params[i]``), e.g. the evaluation's
        :func:`~sb3_diskill.analysis.protocol.evaluate_black_box` on them (None: execute every pair); ignored on a
        replanning env, whose episodes the protocol ran with other draws of their randomness
    :param episode_seed: replanning: seed of the generator the episodes' randomness (e.g. goal switches) is drawn
        from; the env's ``np_random`` is put back afterwards
    :return: the per-context counts and their averages
    """
    policy, bb_env = mixture_policy(model), black_box_env(env)
    contexts_np = np.asarray(contexts, dtype=np.float64)
    if contexts_np.ndim != 2 or contexts_np.shape[0] < 1:
        raise ValueError(f"contexts must have shape (n, dc) with n >= 1, got {contexts_np.shape}")
    with th.no_grad():
        contexts_t = policy._as_contexts(contexts_np)  # (n, dc); checks dc and finiteness
        gating = policy.log_gating(contexts_t).exp().T.cpu().numpy()  # (n, K) pi(o|c); BBRL's: ones
        n, num_experts = gating.shape
        active = active_mask(gating, expert_axis=1)  # (n, K)
        rows, experts = np.nonzero(active)  # (M,) every active pair, context-major
        experts_t = th.as_tensor(experts, device=contexts_t.device)
        replanning = replans(bb_env)
        if not replanning:
            index = th.as_tensor(rows, device=contexts_t.device)
            params_np = policy.expert_params(contexts_t[index], experts_t, sample=False).cpu().numpy()  # (M, dtheta)
    if replanning:  # closed-loop episodes: none of the protocol's is one of these
        known = np.zeros(rows.shape[0], dtype=bool)
    else:
        known = _known_episodes(executed, contexts_np, rows, experts, params_np)  # (M,) bool
    run = ~known
    episode_returns = np.full(rows.shape[0], np.nan)
    episode_success = np.zeros(rows.shape[0], dtype=bool)
    episode_modes = np.full(rows.shape[0], -1, dtype=np.int64)
    has_modes = executed is not None and known.any() and executed.modes is not None
    if run.any():
        if replanning:  # every pair, batched plan by plan; the episodes' randomness from episode_seed
            with episode_randomness(bb_env, int(episode_seed)):
                returns, infos, _ = execute_episodes(policy, bb_env, contexts_np[rows], experts_t, sample=False)
        else:
            returns, infos = bb_env.execute(contexts_np[rows[run]], params_np[run])  # one batched call
        episode_returns[run] = returns
        episode_success[run] = np.asarray(infos["success"], dtype=bool)
        has_modes = "mode" in infos
        if has_modes:
            episode_modes[run] = np.asarray(infos["mode"], dtype=np.int64)
    if known.any():
        assert executed is not None  # known episodes are executed's
        source = rows[known]
        episode_returns[known] = executed.returns[source]
        episode_success[known] = executed.successes[source]
        if has_modes:
            if executed.modes is None:
                raise ValueError("executed has no mode labels, the task's episodes have")
            episode_modes[known] = executed.modes[source]
    success = np.zeros((n, num_experts), dtype=bool)
    success[rows, experts] = episode_success
    expert_returns = np.full((n, num_experts), np.nan)
    expert_returns[rows, experts] = episode_returns
    modes = None
    if has_modes:
        modes = np.full((n, num_experts), -1, dtype=np.int64)
        modes[rows, experts] = episode_modes
    return diversity_from_outcomes(
        contexts_np, gating, success, expert_returns, modes, tuple(getattr(bb_env, "mode_names", ()) or ())
    )


def _known_episodes(
    executed: EvalResult | None, contexts: np.ndarray, rows: np.ndarray, experts: np.ndarray, params: np.ndarray
) -> np.ndarray:
    """(M,) bool: the pairs (``rows``, ``experts``) with ``params`` whose episode ``executed`` holds, the same
    context, expert and parameters bit for bit (anything else, e.g. parameters that differ in the last bit, is
    executed again)."""
    known = np.zeros(rows.shape[0], dtype=bool)
    if executed is None or executed.params is None or rows.shape[0] == 0:
        return known
    n = min(contexts.shape[0], executed.contexts.shape[0])
    inside = rows < n
    if not inside.any():
        return known
    r = rows[inside]
    same = (
        (np.asarray(executed.experts)[r] == experts[inside])
        & np.all(executed.contexts[r] == contexts[r], axis=1)
        & np.all(np.asarray(executed.params)[r] == params[inside], axis=1)
    )
    known[np.flatnonzero(inside)[same]] = True
    return known
