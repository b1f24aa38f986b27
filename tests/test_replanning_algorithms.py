"""Replanning in the algorithms (issue 38): the maths of :mod:`sb3_diskill.moe.replanning`, DiSkilL, LinDi-SkilL and
BBRL on a replanning env (learn, predict, save/load, resume, refusals), and the evaluation protocol.

Most cases run on :class:`PointReplanEnv`, a tiny task of this file that implements the replanning env contract
(``start_plans``/``execute_plan``/``plan_results``/``execute_plans``, ``context_space``, ``num_plans``) without a
simulator, so that the algorithm half is tested apart from the MuJoCo tasks; the cases on the reacher
(``diskill/Reacher5L-v0`` with ``replan=...``, ``diskill/Reacher5LGoalSwitch-v0``) run the real env end to end.
"""

from __future__ import annotations

import copy
import json
import math
import warnings
import zipfile
from collections import Counter
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_diskill import BBRL, SVSL, DiSkilL
from sb3_diskill.analysis.protocol import evaluate_black_box
from sb3_diskill.common.iteration_batch import PlanBatch
from sb3_diskill.moe import replanning
from sb3_diskill.moe.updates import normalize_per_expert
from sb3_diskill_envs.mp.black_box import ContextualBlackBoxEnv
from tests.sizes import TINY, TINY_BBRL, TINY_LINEAR, assert_same_state, policy_state

pytestmark = pytest.mark.filterwarnings("ignore::sb3_diskill.common.black_box_algorithm.PaperSettingsWarning")

NUM_PLANS = 3


class PointReplanEnv(ContextualBlackBoxEnv):
    """A point in the plane that reaches its goal (the context) in ``num_plans`` moves, replanning before each.

    Plan j moves the point by its parameters theta_j (2,); a plan with ``max |theta| > REJECT`` is rejected and ends
    its episode there (return ``-10`` on that plan, ``executed=False``). The return, ``-|p - g|`` at the end, is put on
    the last plan. With ``switch`` the goal of a row is mirrored to (x, -y) from the second plan on with probability
    1/2, drawn in ``start_plans`` from the env's ``np_random``. The plan observation is ``[g_j (2), j / m (1),
    p (2), v (2)]`` (d_obs = 7). ``num_plans=None`` makes a plain black-box env (one move, ``execute``).
    """

    metadata: dict[str, Any] = {"render_modes": []}
    REJECT = 1.5

    def __init__(self, num_plans: int | None = NUM_PLANS, switch: bool = False) -> None:
        super().__init__()
        self.replan = None if num_plans is None else {"every": 1, "max_plans": num_plans}
        self.num_plans = 1 if num_plans is None else int(num_plans)
        self.switch = switch
        self._contexts = spaces.Box(-1.0, 1.0, (2,), np.float64)
        self.plan_observation_space = spaces.Box(-20.0, 20.0, (7,), np.float64)
        self.observation_space = self._contexts if num_plans is None else self.plan_observation_space
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float64)
        self.calls: Counter[str] = Counter()
        self._pos: np.ndarray | None = None

    @property
    def context_space(self) -> spaces.Box:
        return self._contexts

    def sample_contexts(self, n: int, rng: np.random.Generator | None = None) -> np.ndarray:
        return rng.uniform(-1.0, 1.0, size=(int(n), 2))

    # ------------------------------------------------------------------------ without replanning: one move
    def _execute(self, contexts: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        if self.replan is not None:
            raise ValueError("the env replans: use execute_plans or start_plans/execute_plan/plan_results")
        distance = np.linalg.norm(params - contexts, axis=1)
        ones = np.ones(len(contexts), dtype=bool)
        return -distance, {"success": distance < 0.2, "executed": ones, "trajectory_length": ones.astype(np.int64)}

    # ------------------------------------------------------------------------ the replanning contract
    def start_plans(self, contexts: np.ndarray) -> np.ndarray:
        self.calls["start_plans"] += 1
        return self._start(contexts)

    def _start(self, contexts: np.ndarray) -> np.ndarray:
        """start_plans without counting the call (reset's, which SB3's learn calls once)."""
        contexts = self._check_contexts(contexts, "contexts")
        batch = len(contexts)
        self._goal0 = contexts.copy()
        self._flip = self.np_random.random(batch) < 0.5 if self.switch else np.zeros(batch, dtype=bool)
        self._pos, self._vel = np.zeros((batch, 2)), np.zeros((batch, 2))
        self._j, self._alive = 0, np.ones(batch, dtype=bool)
        self._executed, self._plans = np.ones(batch, dtype=bool), np.zeros(batch, dtype=np.int64)
        self._seg = np.zeros((batch, self.num_plans))
        return self._observations()

    def _goals(self, j: int) -> np.ndarray:
        goals = self._goal0.copy()
        if j >= 1:
            goals[self._flip, 1] *= -1.0
        return goals

    def _observations(self) -> np.ndarray:
        time = np.full((len(self._pos), 1), self._j / self.num_plans)
        return np.concatenate([self._goals(self._j), time, self._pos, self._vel], axis=1)

    def execute_plan(self, params: np.ndarray) -> np.ndarray | None:
        self.calls["execute_plan"] += 1
        if self._pos is None or self._j >= self.num_plans:
            raise RuntimeError("no batch in flight: call start_plans first")
        params = self._check_params(params, "params", batch=len(self._pos))
        j, running = self._j, self._alive
        rejected = running & (np.abs(params).max(axis=1) > self.REJECT)
        moving = running & ~rejected
        self._pos[moving] += params[moving]
        self._vel[moving] = params[moving]
        self._plans[running] += 1
        self._seg[rejected, j] = -10.0
        self._executed &= ~rejected
        self._alive = moving
        self._j = j + 1
        if self._j < self.num_plans and self._alive.any():
            return self._observations()
        # after the last plan, or earlier where every row has ended (rejected): the batch is done
        self._distance = np.linalg.norm(self._pos - self._goals(j), axis=1)
        self._seg[self._alive, j] -= self._distance[self._alive]
        self._j = self.num_plans
        return None

    def plan_results(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        self.calls["plan_results"] += 1
        if self._pos is None or self._j != self.num_plans:
            raise RuntimeError("the batch has plans left to execute")
        infos = {
            "success": self._alive & (self._distance < 0.2),
            "executed": self._executed.copy(),
            "trajectory_length": 10 * self._plans,
            "segment_returns": self._seg.copy(),
            "plans_executed": self._plans.copy(),
        }
        self._pos = None
        return infos["segment_returns"].sum(axis=1), infos

    def execute_plans(
        self, contexts: np.ndarray, policy: Callable[[np.ndarray, int], np.ndarray]
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        observations, params = [self.start_plans(contexts)], []
        for j in range(self.num_plans):
            params.append(np.asarray(policy(observations[-1], j), dtype=np.float64))
            following = self.execute_plan(params[-1])
            if following is not None:
                observations.append(following)
        returns, infos = self.plan_results()
        infos["plan_observations"] = np.stack(observations, axis=1)
        infos["plan_params"] = np.stack(params, axis=1)
        return returns, infos

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        gym.Env.reset(self, seed=seed)
        if self.replan is None:
            return super().reset(options=options)
        options = options or {}
        context = options["context"] if "context" in options else self.sample_contexts(1, self.np_random)[0]
        self._last = self._start(np.asarray(context)[None])[0]
        return self._last.copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self.replan is None:
            return super().step(action)
        j = self._j
        following = self.execute_plan(np.asarray(action, dtype=np.float64)[None])
        reward = float(self._seg[0, j])
        if following is not None and self._alive[0]:
            self._last = following[0]
            return self._last.copy(), reward, False, False, {}
        if following is None:
            returns, infos = self.plan_results()
        else:  # rejected before the last plan: the remaining plans are not run
            self._pos = None
            infos = {"success": np.zeros(1, dtype=bool)}
        return self._last.copy(), reward, True, False, {"is_success": bool(infos["success"][0])}


def point_env(**kwargs: Any) -> PointReplanEnv:
    return PointReplanEnv(**kwargs)


MODELS: dict[str, tuple[type, str, dict[str, Any], int]] = {
    "diskill": (DiSkilL, "MPPolicy", TINY, 24),
    "lindiskill": (DiSkilL, "LinearMPPolicy", TINY_LINEAR, 24),
    "bbrl": (BBRL, "MPPolicy", TINY_BBRL, 20),
}


def model_on(name: str, env: Any, seed: int = 0, **kwargs: Any) -> Any:
    cls, policy, settings, _ = MODELS[name]
    return cls(policy, env, seed=seed, **{**settings, **kwargs})


@pytest.fixture(params=list(MODELS))
def name(request: pytest.FixtureRequest) -> str:
    return request.param


# ============================================================================================ the maths
def test_returns_to_go_by_hand():
    rewards = th.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, -4.0]], dtype=th.float64)
    expected = th.tensor([[6.0, 5.0, 3.0], [-4.0, -4.0, -4.0]], dtype=th.float64)
    th.testing.assert_close(replanning.returns_to_go(rewards), expected, rtol=0, atol=0)
    with pytest.raises(ValueError, match="plan axis"):
        replanning.returns_to_go(th.tensor(1.0))


def test_plan_mask_and_weights():
    mask = replanning.plan_mask(th.tensor([1, 3, 2]), 3)
    assert mask.tolist() == [[True, False, False], [True, True, True], [True, True, False]]
    for bad in (th.tensor([0, 1]), th.tensor([4])):
        with pytest.raises(ValueError, match=r"plans_run must lie in \[1, 3\]"):
            replanning.plan_mask(bad, 3)
    with pytest.raises(TypeError, match="integer"):
        replanning.plan_mask(th.tensor([1.0]), 3)
    # two experts, N = 6 columns: 6 and 3 executed plans
    mask = th.tensor([[True] * 6, [True, True, False, True, False, False]])
    weights = replanning.plan_weights(mask)
    th.testing.assert_close(weights.sum(dim=1), th.full((2,), 6.0, dtype=th.float64), rtol=0, atol=1e-12)
    assert th.all(weights[0] == 1.0) and th.all(weights[1][~mask[1]] == 0) and th.all(weights[1][mask[1]] == 2.0)
    with pytest.raises(ValueError, match="at least one executed plan"):
        replanning.plan_weights(th.zeros(1, 3, dtype=th.bool))


def test_augmented_returns_to_go_by_hand():
    segments = th.tensor([[0.0, 1.0, 2.0], [-10.0, 0.0, 0.0]], dtype=th.float64)
    log_resp = th.log(th.tensor([[0.5, 0.25, 1.0], [0.5, 0.1, 0.1]], dtype=th.float64))
    mask = th.tensor([[True, True, True], [True, False, False]])
    alpha = 0.1
    got = replanning.augmented_returns_to_go(segments, mask, alpha, log_resp)
    a, b = 0.1 * math.log(0.5), 0.1 * math.log(0.25)
    expected = th.tensor([[3.0 + a + b, 3.0 + b, 2.0], [-10.0 + a, 0.0, 0.0]], dtype=th.float64)
    th.testing.assert_close(got, expected, rtol=0, atol=1e-12)
    # alpha = 0 or no responsibilities: the plain return-to-go of the executed plans
    plain = th.tensor([[3.0, 3.0, 2.0], [-10.0, 0.0, 0.0]], dtype=th.float64)
    th.testing.assert_close(replanning.augmented_returns_to_go(segments, mask), plain, rtol=0, atol=0)
    th.testing.assert_close(replanning.augmented_returns_to_go(segments, mask, 0.0, log_resp), plain, rtol=0, atol=0)


def _random_experts(num_experts: int, d_obs: int, dtheta: int, seed: int = 0):
    from sb3_diskill.moe.experts import GaussianExperts

    th.manual_seed(seed)
    experts = GaussianExperts(num_experts, d_obs, dtheta, hidden_sizes=(8,), mean_output_gain=1.0, init_std=0.7)
    return experts


def test_plan_responsibilities_are_a_softmax_over_experts_with_the_start_gating():
    num_experts, n, m, d_obs, dtheta = 3, 4, 2, 5, 2
    experts = _random_experts(num_experts, d_obs, dtheta)
    g = th.Generator().manual_seed(1)
    z = th.randn(num_experts, n, m, d_obs, generator=g, dtype=th.float64)
    theta = th.randn(num_experts, n, m, dtheta, generator=g, dtype=th.float64)
    log_gating = th.randn(num_experts, num_experts * n, generator=g, dtype=th.float64).log_softmax(dim=0)
    own = replanning.own_plan_log_responsibilities(experts, z, theta, log_gating)
    assert own.shape == (num_experts, n, m)
    # by hand: for every plan, the posterior over all experts sums to one and the own entry is `own`
    with th.no_grad():
        for o in range(num_experts):
            for i in range(n):
                for j in range(m):
                    mean, chol = experts(z[o, i, j][None])  # (K, 1, dtheta)
                    log_lik = th.stack(
                        [
                            th.distributions.MultivariateNormal(mean[k, 0], scale_tril=chol[k]).log_prob(theta[o, i, j])
                            for k in range(num_experts)
                        ]
                    )
                    joint = log_lik + log_gating[:, o * n + i]
                    posterior = joint - th.logsumexp(joint, dim=0)
                    th.testing.assert_close(posterior.exp().sum(), th.tensor(1.0, dtype=th.float64))
                    th.testing.assert_close(own[o, i, j], posterior[o], rtol=0, atol=1e-10)
    with pytest.raises(ValueError, match="log_gating_start"):
        replanning.own_plan_log_responsibilities(experts, z, theta, log_gating[:, :-1])


def test_plan_advantages_and_context_rewards_by_hand():
    targets = th.tensor([[1.0, 2.0, 3.0, 100.0]], dtype=th.float64)
    values = th.tensor([[0.5, 0.5, 0.5, 0.5]], dtype=th.float64)
    mask = th.tensor([[True, True, True, False]])
    weights = replanning.plan_weights(mask)
    raw = replanning.plan_advantages(targets, values, weights, normalize=False)
    th.testing.assert_close(raw, th.tensor([[0.5, 1.5, 2.5, 0.0]], dtype=th.float64) * 4 / 3)
    std = replanning.plan_advantages(targets, values, weights, normalize=True)
    assert std[0, 3] == 0  # the plan that was not executed: no sample, whatever its target
    # standardised over the executed plans only: the same as normalize_per_expert on them (then weighted 4/3)
    th.testing.assert_close(std[:, :3] * 3 / 4, normalize_per_expert((targets - values)[:, :3]))
    # the context reward: (G_0 - b) + alpha (sum_j log q_j + m_e H)
    returns = th.tensor([[2.0, -1.0]], dtype=th.float64)
    log_resp = th.log(th.tensor([[[0.5, 0.5], [0.25, 0.9]]], dtype=th.float64))
    plan_mask = th.tensor([[[True, True], [True, False]]])
    reward = replanning.context_rewards(
        returns, th.tensor([[0.5]], dtype=th.float64), log_resp, plan_mask, th.tensor([3.0], dtype=th.float64), 0.1
    )
    expected = [1.5 + 0.1 * (2 * math.log(0.5) + 2 * 3.0), -1.5 + 0.1 * (math.log(0.25) + 3.0)]
    th.testing.assert_close(reward, th.tensor([expected], dtype=th.float64))


def test_episode_experts_follow_the_recurrent_convention():
    experts, starts = replanning.episode_experts(None, None, 3, 4)
    assert starts.all() and (experts == -1).all()
    experts, starts = replanning.episode_experts((np.array([2, 1, 3]),), np.array([False, True, False]), 3, 4)
    assert starts.tolist() == [False, True, False] and experts.tolist() == [2, -1, 3]
    experts, starts = replanning.episode_experts((np.array([2, 1, 3]),), None, 3, 4)
    assert not starts.any() and experts.tolist() == [2, 1, 3]
    with pytest.raises(ValueError, match="state is None but episode_start is False"):
        replanning.episode_experts(None, np.array([True, False]), 2, 4)
    with pytest.raises(ValueError, match=r"state must hold the \(3,\) integer experts"):
        replanning.episode_experts((np.array([0, 1]),), None, 3, 4)
    with pytest.raises(ValueError, match=r"state's experts must lie in \[0, 4\)"):
        replanning.episode_experts((np.array([0, 7, 1]),), None, 3, 4)
    with pytest.raises(ValueError, match="episode_start must be"):
        replanning.episode_experts(None, np.ones(5, dtype=bool), 3, 4)


def test_with_one_plan_the_plan_terms_are_the_papers():
    """m = 1: the plan advantages are Eq. 7's rewards and the context rewards Eq. 8's (point 4 and 6)."""
    model = model_on("diskill", point_env(num_plans=None), alpha=0.1)
    model.learn(24)
    batch = model._sample_batch()
    returns = th.randn(batch.contexts.shape[:2], dtype=th.float64, generator=th.Generator().manual_seed(3))
    batch = batch.with_returns(returns)
    expected = model._expert_advantages(batch)  # (K, n)
    plans = PlanBatch(
        observations=batch.contexts[:, :, None],
        params=batch.params[:, :, None],
        segment_returns=returns[:, :, None],
        mask=th.ones(*returns.shape, 1, dtype=th.bool),
    )
    with th.no_grad():
        log_resp = replanning.own_plan_log_responsibilities(
            model.policy.experts, plans.observations, plans.params, batch.log_gating_samples
        )
        th.testing.assert_close(
            log_resp[:, :, 0],
            model._own_log_responsibilities(batch.contexts, batch.params, batch.log_gating_samples),
            rtol=0,
            atol=1e-12,
        )
    _, advantages = model._plan_expert_advantages(plans, model.alpha, log_resp)
    th.testing.assert_close(advantages, expected, rtol=1e-10, atol=1e-10)
    # the context reward: Eq. 8's with the whole return
    with th.no_grad():
        entropy = th.zeros(batch.num_groups, dtype=th.float64) + 1.5
        baseline = th.full((batch.num_groups, 1), 0.25, dtype=th.float64)
        reward = replanning.context_rewards(returns, baseline, log_resp, plans.mask, entropy, model.alpha)
        th.testing.assert_close(reward, returns - baseline + model.alpha * (log_resp[:, :, 0] + 1.5))


def test_plan_batch_samples_lay_the_plans_out_episode_major():
    num_groups, n, m = 2, 3, 2
    obs = th.arange(num_groups * n * m * 1, dtype=th.float64).reshape(num_groups, n, m, 1)
    plans = PlanBatch(
        observations=obs,
        params=obs.clone(),
        segment_returns=th.ones(num_groups, n, m, dtype=th.float64),
        mask=replanning.plan_mask(th.tensor([[2, 1, 2], [2, 2, 2]]), m),
    )
    samples, weights = plans.samples()
    assert samples.contexts.shape == (num_groups, n * m, 1) and samples.params.shape == (num_groups, n * m, 1)
    assert samples.contexts[0, :, 0].tolist() == [0, 1, 2, 3, 4, 5]  # column i m + j: plan j of episode i
    assert samples.executed_returns()[0].tolist() == [2, 1, 1, 0, 2, 1]
    np.testing.assert_allclose(weights[0], [1.2, 1.2, 1.2, 0, 1.2, 1.2], rtol=1e-15)
    assert weights[1].tolist() == [1.0] * 6
    assert plans.grouped(1).observations.shape == (1, num_groups * n, m, 1)
    with pytest.raises(RuntimeError, match="no results"):
        PlanBatch(observations=obs, params=obs).samples()


# ============================================================================================ the algorithms
def test_learn_runs_the_plans_batched_and_counts_episodes(name):
    env = point_env()
    model = model_on(name, env)
    per_iteration = MODELS[name][3]
    model.learn(2 * per_iteration)
    assert model.num_timesteps == 2 * per_iteration  # episodes, not plans
    # per iteration: one start_plans, one execute_plan per plan, one plan_results (m + 2 calls, not one per sample)
    assert env.calls == {"start_plans": 2, "execute_plan": 2 * NUM_PLANS, "plan_results": 2}
    policy = model.policy
    assert policy.replans and policy.context_dim == 2 and policy.expert_input_dim == 7
    assert policy.experts.context_dim == 7 and policy.critics.context_dim == 7
    if name != "bbrl":
        assert policy.context_dist.energy_net.weights[0].shape[-2] == 2  # pi(c|o) on the start contexts
        assert policy.reference_contexts.shape[1] == 2
    assert model._sim_steps > 0 and model._train_stats["critic_loss"] > 0
    # the trust regions hold at the plan observations (the projection is per input; the stats are means over them)
    stats = model._train_stats
    assert stats["kl_mean_projected"] <= model.mean_bound * (1 + 1e-6)
    assert stats["kl_cov_projected"] <= model.cov_bound * (1 + 1e-6)


def test_the_release_variants_and_the_autograd_backends_replan():
    variants = dict(
        expert_update_backend="autograd",
        context_update_backend="autograd",
        gating_normalization="expert_samples",
        context_ratio_normalization="expert_samples",
        baseline_window=2,
        curriculum=False,
    )
    model = model_on("diskill", point_env(), alpha=0.1, **variants)
    model.learn(48)
    assert model._skipped_updates == 0 and all(math.isfinite(v) for v in model._train_stats.values())
    w2 = model_on("diskill", point_env(), alpha=0.1, projection_type="w2")
    w2.learn(48)
    assert w2._skipped_updates == 0


def test_the_logger_keys_are_those_without_replanning_plus_the_plans(name):
    keys = {}
    for replans in (True, False):
        model = model_on(name, point_env(num_plans=NUM_PLANS if replans else None))
        logger = configure(None, [])
        recorded: set[str] = set()
        dump = logger.dump

        def record_keys(step: int = 0, recorded: set[str] = recorded, logger: Any = logger, dump: Any = dump) -> None:
            recorded.update(logger.name_to_value)
            dump(step)

        logger.dump = record_keys
        model.set_logger(logger)
        model.learn(MODELS[name][3])
        keys[replans] = recorded
    assert "rollout/ep_rew_mean" in keys[True] and "train/critic_loss" in keys[True]
    assert keys[True] == keys[False] | {"rollout/plans_mean"}


def test_tensorboard_logging_runs_without_failing_plots(tmp_path):
    """The default analysis callback runs with replanning and no plot fails (the point task has no plan path
    extractor: the context maps, over the start contexts, and no trajectory plot; tests/test_replanning_evaluate.py
    has the reacher's)."""
    model = model_on("diskill", point_env(), tensorboard_log=str(tmp_path), tensorboard_analysis_freq=1)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.learn(48)
    assert not [w for w in caught if "TensorBoardAnalysisCallback" in str(w.message)]
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (events,) = tmp_path.glob("*/events.out.tfevents.*")
    accumulator = EventAccumulator(str(events), size_guidance={"images": 0})
    accumulator.Reload()
    assert set(accumulator.Tags()["images"]) == {"eval/context_regions", "eval/active_experts"}


def test_rejected_plans_end_their_rows_and_are_no_samples():
    env = point_env()
    model = model_on("diskill", env)
    batch_size = 24

    def plan_params(j: int, observations: np.ndarray) -> th.Tensor:
        """Rows 0..7 rejected at plan 0, rows 8..15 at plan 1 (max |theta| > 1.5); the later plans of a rejected
        row get parameters the env ignores (99)."""
        theta = th.zeros(batch_size, 2, dtype=th.float64)
        theta[: 8 * j, 0] = 99.0
        if j < 2:
            theta[8 * j : 8 * (j + 1), 0] = 2.0
        return theta

    contexts = env.sample_contexts(batch_size, np.random.default_rng(0))
    returns, infos, plans = model._execute_plans(contexts, plan_params, model.policy.reference_contexts)
    assert infos["plans_executed"].tolist() == [1] * 8 + [2] * 8 + [3] * 8
    assert not infos["executed"][:16].any() and infos["executed"][16:].all()
    assert plans.mask[0].sum(dim=1).tolist() == infos["plans_executed"].tolist()
    grouped = plans.grouped(3)
    samples, advantages = model._plan_expert_advantages(grouped)
    assert (advantages.reshape(3, 8, NUM_PLANS)[~grouped.mask] == 0).all()
    # the ignored parameters change nothing in the advantages
    changed = PlanBatch(
        observations=grouped.observations,
        params=th.where(grouped.mask[..., None], grouped.params, th.full_like(grouped.params, 5.0)),
        segment_returns=grouped.segment_returns,
        mask=grouped.mask,
    )
    th.testing.assert_close(model._plan_expert_advantages(changed)[1], advantages, rtol=0, atol=0)


def test_predict_keeps_the_expert_for_the_episode(name):
    model = model_on(name, point_env())
    model.learn(MODELS[name][3])
    z = model.env.env_method("start_plans", np.array([[0.5, -0.5], [-0.2, 0.1]]))[0]  # (2, 7) plan 0
    theta, state = model.predict(z, deterministic=True)
    assert theta.shape == (2, 2) and isinstance(state, tuple) and state[0].shape == (2,)
    expected = model.policy.select_experts(th.as_tensor(z[:, :2]), deterministic=True).numpy()
    np.testing.assert_array_equal(state[0], expected)
    # mid-episode: the kept expert answers, whatever the gating at the (switched) task context says
    kept = (np.array([0, 0]),)
    later = z.copy()
    later[:, 2] = 1 / 3
    theta_kept, state_kept = model.predict(
        later, state=kept, episode_start=np.array([False, False]), deterministic=True
    )
    np.testing.assert_array_equal(state_kept[0], [0, 0])
    mean = model.policy.expert_params(th.as_tensor(later), th.zeros(2, dtype=th.long), sample=False).detach().numpy()
    np.testing.assert_array_equal(theta_kept, mean)
    # one observation (d_obs,): one action, the state of one row
    single, single_state = model.predict(z[0], deterministic=True)
    assert single.shape == (2,) and single_state[0].shape == (1,)
    # stochastic: the expert from the gating, the parameters a sample
    sampled, _ = model.predict(z)
    assert sampled.shape == (2, 2)


def test_evaluate_policy_runs_episodes_over_reset_and_step(name):
    model = model_on(name, point_env())
    model.learn(MODELS[name][3])
    venv = DummyVecEnv([lambda: point_env(), lambda: point_env()])
    rewards, lengths = evaluate_policy(model, venv, n_eval_episodes=4, deterministic=True, return_episode_rewards=True)
    assert len(rewards) == 4 and all(1 <= length <= NUM_PLANS for length in lengths)
    assert all(np.isfinite(rewards))


@pytest.mark.parametrize(
    "observation, kwargs, error, message",
    [
        (np.zeros(2), {}, ValueError, r"observation \(the plan observations\) must have shape \(7,\)"),
        (np.full(7, np.nan), {}, ValueError, "finite"),
        (np.array(["1"] * 7), {}, TypeError, "real numbers"),
        (
            np.r_[5.0, 5.0, np.zeros(5)],
            {},
            ValueError,
            r"observation\[:dc\] \(the start contexts.*must lie in the Box \[\[-1",
        ),
        (np.zeros((2, 7)), {"episode_start": np.array([True, False])}, ValueError, "state is None"),
        (np.zeros((2, 7)), {"state": (np.array([0]),)}, ValueError, r"state must hold the \(2,\)"),
    ],
)
def test_predict_refuses_bad_input_by_name(observation, kwargs, error, message):
    model = model_on("diskill", point_env())
    with pytest.raises(error, match=message):
        model.predict(observation, **kwargs)


def test_extrapolate_answers_for_a_start_context_outside_the_set():
    model = model_on("diskill", point_env())
    outside = np.r_[5.0, 5.0, np.zeros(5)]
    theta, state = model.predict(outside, extrapolate=True, deterministic=True)
    assert theta.shape == (2,) and state[0].shape == (1,)


@pytest.mark.parametrize("safe", [False, True], ids=["load", "safe_load"])
def test_save_load_and_resume_equal_an_uninterrupted_run(name, safe, tmp_path):
    per_iteration = MODELS[name][3]
    model = model_on(name, point_env())
    model.learn(per_iteration)
    model.save(tmp_path / "model.zip")
    loaded = type(model).load(tmp_path / "model.zip", env=point_env(), safe=safe)
    assert loaded.context_space == model.context_space and loaded.observation_space == model.observation_space
    assert loaded.policy.replans and loaded.policy.context_space == model.context_space
    assert_same_state(policy_state(loaded), policy_state(model))
    z = point_env().start_plans(np.array([[0.3, 0.3], [-0.6, 0.2]]))
    np.testing.assert_array_equal(loaded.predict(z, deterministic=True)[0], model.predict(z, deterministic=True)[0])
    for run in (model, loaded):
        th.manual_seed(7)  # torch's global generator is not the model's to save
        run.learn(2 * per_iteration, reset_num_timesteps=False)
    assert loaded.num_timesteps == model.num_timesteps == 3 * per_iteration
    assert_same_state(policy_state(loaded), policy_state(model))
    # without an env: predict works from the file alone
    no_env = type(model).load(tmp_path / "model.zip", safe=safe)
    assert no_env.get_env() is None and no_env.context_space == model.context_space
    no_env.predict(z, deterministic=True)


def test_the_episode_randomness_is_the_models_so_a_resumed_run_with_goal_switches_is_exact(tmp_path):
    model = model_on("diskill", point_env(switch=True))
    model.learn(24)
    model.save(tmp_path / "model.zip")
    loaded = DiSkilL.load(tmp_path / "model.zip", env=point_env(switch=True))
    for run in (model, loaded):
        th.manual_seed(7)
        run.learn(48, reset_num_timesteps=False)
    assert_same_state(policy_state(loaded), policy_state(model))
    np.testing.assert_array_equal(loaded._last_returns, model._last_returns)
    # and two runs of one seed are the same run, on envs seeded differently
    runs = []
    for env_seed in (1, 2):
        env = point_env(switch=True)
        env.reset(seed=env_seed)
        run = model_on("diskill", env)
        th.manual_seed(3)
        run.learn(48)
        runs.append(policy_state(run))
    assert_same_state(*runs)


def test_a_file_without_replanning_has_no_context_space(tmp_path):
    model = model_on("diskill", point_env(num_plans=None))
    assert model.context_space is None and not model.policy.replans
    model.save(tmp_path / "model.zip")
    with zipfile.ZipFile(tmp_path / "model.zip") as archive:
        assert "context_space" not in json.loads(archive.read("data"))


def test_set_env_refuses_an_env_with_the_other_replan_setting(tmp_path):
    replanning_model = model_on("diskill", point_env())
    with pytest.raises(ValueError, match="a replanning model .* cannot run on .* does not replan"):
        replanning_model.set_env(point_env(num_plans=None))
    plain = model_on("diskill", point_env(num_plans=None))
    with pytest.raises(ValueError, match="a model that does not replan cannot run on .* replans"):
        plain.set_env(point_env())
    replanning_model.set_env(point_env(num_plans=2))  # another schedule, the same spaces: fine


def test_load_refuses_an_env_with_the_other_replan_setting(tmp_path):
    model_on("diskill", point_env()).save(tmp_path / "replans.zip")
    model_on("diskill", point_env(num_plans=None)).save(tmp_path / "plain.zip")
    message = "DiSkilL.load: .*replans.zip holds a replanning model, and .* does not replan"
    with pytest.raises(ValueError, match=message):
        DiSkilL.load(tmp_path / "replans.zip", env=point_env(num_plans=None))
    with pytest.raises(ValueError, match="plain.zip holds a model that does not replan, and .* replans"):
        DiSkilL.load(tmp_path / "plain.zip", env=point_env())
    assert DiSkilL.load(tmp_path / "replans.zip", env=point_env(num_plans=2)).context_space is not None


def test_svsl_and_sample_reuse_refuse_replanning():
    with pytest.raises(ValueError, match="SVSL does not replan"):
        SVSL("MPPolicy", point_env(), samples_per_component=20)
    for cls, settings in ((DiSkilL, TINY), (BBRL, TINY_BBRL)):
        with pytest.raises(ValueError, match="reuse_iterations=1: sample reuse is not designed for replanning"):
            cls("MPPolicy", point_env(), reuse_iterations=1, **settings)
    model = model_on("bbrl", point_env())
    model.reuse_iterations = 1  # set after construction: refused when the iteration starts
    with pytest.raises(ValueError, match="sample reuse is not designed for replanning"):
        model.learn(20)


class BrokenPlans(PointReplanEnv):
    """A replanning env whose results break the contract in the way ``fault`` names."""

    def __init__(self, fault: str) -> None:
        super().__init__()
        self.fault = fault

    def execute_plan(self, params: np.ndarray) -> np.ndarray | None:
        following = super().execute_plan(params)
        if self.fault == "early_end":  # runs the remaining plans itself and ends the batch after the first
            while following is not None:
                following = super().execute_plan(np.zeros_like(params))
            return None
        if self.fault == "observation_shape" and following is not None:
            return following[:, :3]
        return following

    def plan_results(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        returns, infos = super().plan_results()
        if self.fault == "segments":
            infos["segment_returns"] = infos["segment_returns"] + 1.0
        elif self.fault == "plans":
            infos["plans_executed"] = infos["plans_executed"] + 5
        elif self.fault == "missing":
            del infos["segment_returns"]
        return returns, infos


@pytest.mark.parametrize(
    "fault, error, message",
    [
        ("early_end", ValueError, r"plans_executed .* must be integers in \[1, 1\] \(the plans given before"),
        ("observation_shape", ValueError, r"plan observations of shape \(24, 3\); expected finite values"),
        ("segments", ValueError, "segment_returns .* must be finite and sum to the returns"),
        ("plans", ValueError, r"plans_executed .* must be integers in \[1, 3\]"),
        ("missing", ValueError, r"infos without the keys \['segment_returns'\]"),
    ],
)
def test_plan_results_that_break_the_contract_are_refused_clearly(fault, error, message):
    model = model_on("diskill", BrokenPlans(fault))
    with pytest.raises(error, match=message):
        model.learn(24)


def test_a_batch_whose_rows_all_end_early_is_padded_with_no_samples():
    env = point_env()
    model = model_on("diskill", env)

    def reject_all(j: int, observations: np.ndarray) -> th.Tensor:
        return th.full((len(observations), 2), 3.0, dtype=th.float64)

    contexts = env.sample_contexts(24, np.random.default_rng(0))
    returns, infos, plans = model._execute_plans(contexts, reject_all, model.policy.reference_contexts)
    assert env.calls["execute_plan"] == 1 and (infos["plans_executed"] == 1).all() and (returns == -10).all()
    assert plans.observations.shape == (1, 24, NUM_PLANS, 7) and plans.mask[0].sum().item() == 24
    np.testing.assert_array_equal(plans.observations[0, :, 2], plans.observations[0, :, 0])


def test_evaluate_black_box_runs_whole_replanning_episodes(name):
    model = model_on(name, point_env())
    model.learn(MODELS[name][3])
    env = point_env()
    result = evaluate_black_box(model, env, n_contexts=10, rng=0)
    assert result.contexts.shape == (10, 2) and result.returns.shape == (10,) and result.params is None
    assert result.plan_params.shape == (10, NUM_PLANS, 2) and result.plans.shape == (10,)
    assert env.calls == {"start_plans": 1, "execute_plan": NUM_PLANS, "plan_results": 1}
    # the same episodes as the mean of the chosen expert at every plan, by hand
    z = env.start_plans(result.contexts)
    experts = th.as_tensor(result.experts)
    for j in range(NUM_PLANS):
        theta = model.policy.expert_params(th.as_tensor(z), experts, sample=False).detach().numpy()
        np.testing.assert_array_equal(theta, result.plan_params[:, j])
        z = env.execute_plan(theta)
    returns, _ = env.plan_results()
    np.testing.assert_array_equal(returns, result.returns)
    again = evaluate_black_box(model, point_env(), n_contexts=10, rng=0)
    np.testing.assert_array_equal(again.returns, result.returns)
    # the episode randomness (goal switches) comes from rng too: one rng, one evaluation, whatever the env's seed
    switching = [point_env(switch=True) for _ in range(2)]
    switching[1].reset(seed=123)
    first, second = (evaluate_black_box(model, env, n_contexts=30, rng=5) for env in switching)
    np.testing.assert_array_equal(first.returns, second.returns)


def test_goal_switches_of_the_env_are_credited_per_plan():
    """With a switching goal the later plans see the goal in effect: the experts take it from z_j."""
    env = point_env(switch=True)
    env.reset(seed=0)
    model = model_on("bbrl", env)
    model.learn(20)
    seen = []

    def plan_params(j: int, observations: np.ndarray) -> th.Tensor:
        seen.append(observations.copy())
        return th.zeros(len(observations), 2, dtype=th.float64)

    contexts = np.tile([[0.5, 0.5]], (20, 1))
    model._execute_plans(contexts, plan_params, model.policy.experts.cholesky.raw)
    goals = np.stack([s[:, :2] for s in seen], axis=1)  # (20, m, 2)
    np.testing.assert_array_equal(goals[:, 0], contexts)
    flipped = goals[:, 1, 1] < 0
    assert 0 < flipped.sum() < 20 and np.array_equal(goals[:, 2], goals[:, 1])


def test_deepcopy_of_a_replanning_policy_predicts_alike():
    model = model_on("diskill", point_env())
    policy = copy.deepcopy(model.policy)
    z = np.zeros((3, 7))
    np.testing.assert_array_equal(
        policy.predict(z, deterministic=True)[0], model.policy.predict(z, deterministic=True)[0]
    )


# ============================================================================================ the reacher, end to end
REPLANNING_REACHERS = {
    "5LR": ("diskill/Reacher5L-v0", {"replan": {"every": 50, "max_plans": 4}}),
    "5LR-goal-switch": ("diskill/Reacher5LGoalSwitch-v0", {"replan": {"every": 50}}),
}


@pytest.mark.parametrize("task", list(REPLANNING_REACHERS))
@pytest.mark.parametrize("name", ["diskill", "bbrl"])
def test_reacher_learns_predicts_saves_and_resumes_with_replanning(name, task, tmp_path):
    env_id, kwargs = REPLANNING_REACHERS[task]
    per_iteration = MODELS[name][3]
    model = model_on(name, gym.make(env_id, **kwargs))
    model.learn(per_iteration)
    u = gym.make(env_id, **kwargs).unwrapped
    assert model.observation_space == u.plan_observation_space and model.context_space == u.context_space
    z = u.start_plans(u.sample_contexts(4, np.random.default_rng(0)))
    theta, state = model.predict(z, deterministic=True)
    assert theta.shape == (4, u.action_space.shape[0]) and state[0].shape == (4,)
    model.save(tmp_path / "model.zip")
    for safe in (False, True):
        loaded = type(model).load(tmp_path / "model.zip", env=gym.make(env_id, **kwargs), safe=safe)
        np.testing.assert_array_equal(loaded.predict(z, deterministic=True)[0], theta)
    for run in (model, loaded):  # the goal switches are drawn from the model's generator: the same episodes
        th.manual_seed(7)
        run.learn(per_iteration, reset_num_timesteps=False)
    assert_same_state(policy_state(loaded), policy_state(model))
    np.testing.assert_array_equal(loaded._last_returns, model._last_returns)
    result = evaluate_black_box(model, gym.make(env_id, **kwargs), n_contexts=8, rng=0)
    assert result.plan_params.shape == (8, u.num_plans, u.action_space.shape[0])
    assert np.all(np.isfinite(result.returns)) and (result.plans >= 1).all()


def test_reacher_goal_switch_episodes_through_reset_and_step():
    env_id, kwargs = REPLANNING_REACHERS["5LR-goal-switch"]
    model = model_on("diskill", gym.make(env_id, **kwargs))
    venv = DummyVecEnv([lambda: gym.make(env_id, **kwargs)])
    rewards, lengths = evaluate_policy(model, venv, n_eval_episodes=2, return_episode_rewards=True, warn=False)
    assert lengths == [4, 4] and all(np.isfinite(rewards))  # 4 plans of 50 control steps: 4 steps per episode
