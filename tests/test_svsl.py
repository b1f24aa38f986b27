"""SVSL in particular: MORE-style closed-form updates, context punishment, gating, schedule, short learning runs.

What every algorithm does (learn, predict, save/load, callbacks, bad input, determinism) is in test_algorithms.py.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium.envs.registration import registry

import sb3_diskill_envs  # noqa: F401  (registers the diskill/ envs)
from sb3_diskill.moe import gaussian
from sb3_diskill.svsl import SVSL, SVSLPolicy
from sb3_diskill.svsl.more import (
    fit_quadratic_surrogate,
    more_dual,
    more_kl,
    more_linear_gaussian_update,
    solve_more_dual,
)
from sb3_diskill.svsl.punishment import BallDistancePunishment, BoxDistancePunishment, NearestValidPunishment
from sb3_diskill_envs.tasks.bandit import MultimodalBanditEnv

BANDIT = "diskill/MultimodalBandit-v0"
TABLE_TENNIS = "diskill/TableTennis-v0"
DT = th.float64


# ------------------------------------------------------------------------------------------ MORE updates
def _quadratic_problem(num: int, d: int, dc: int, seed: int = 0):
    """K concave quadratic rewards R(c, x) = -(x - opt(c))^T H (x - opt(c)) with opt(c) = M c + m."""
    gen = th.Generator().manual_seed(seed)
    factors = th.randn(num, d, d, generator=gen, dtype=DT)
    hess = factors @ factors.transpose(-1, -2) / d + 0.5 * th.eye(d, dtype=DT)  # (K, d, d)
    opt_weight = th.randn(num, d, dc, generator=gen, dtype=DT)
    opt_bias = 3.0 * th.randn(num, d, generator=gen, dtype=DT)

    def reward(contexts: th.Tensor, x: th.Tensor) -> th.Tensor:
        diff = x - (contexts @ opt_weight.transpose(-1, -2) + opt_bias[:, None])  # (K, n, d)
        return -(diff * (diff @ hess)).sum(-1)  # (K, n)

    return reward, hess, opt_weight, opt_bias, gen


def _linear_gaussian(num: int, d: int, dc: int, gen: th.Generator):
    weight = 0.1 * th.randn(num, d, dc, generator=gen, dtype=DT)
    bias = th.zeros(num, d, dtype=DT)
    chol = th.linalg.cholesky(th.eye(d, dtype=DT) + 0.2 * th.ones(d, d, dtype=DT)).expand(num, d, d).clone()
    return weight, bias, chol


@pytest.mark.parametrize("bound", [1e-3, 0.01, 0.1])
def test_more_update_satisfies_kl_bound_and_improves(bound):
    num, d, dc, n = 3, 4, 2, 300
    reward, _, _, _, gen = _quadratic_problem(num, d, dc)
    weight, bias, chol = _linear_gaussian(num, d, dc, gen)
    contexts = th.rand(num, n, dc, generator=gen, dtype=DT) * 2 - 1  # (K, n, dc)
    mean_old = contexts @ weight.transpose(-1, -2) + bias[:, None]  # (K, n, d)
    samples = gaussian.sample(mean_old, chol[:, None], generator=gen)
    result = more_linear_gaussian_update(
        weight, bias, chol, contexts, samples, reward(contexts, samples), th.ones(num, n, dtype=DT),
        bound, 1e-4, 1e-8,
    )  # fmt: skip
    mean_new = contexts @ result.weight.transpose(-1, -2) + result.bias[:, None]
    kl = gaussian.kl(mean_new, result.chol[:, None], mean_old, chol[:, None]).mean(dim=1)  # (K,)
    assert th.all(kl <= bound + 1e-6)
    assert th.all(kl >= 0.9 * bound)  # the bound is active: the optimum is far away
    th.testing.assert_close(result.kl, kl, rtol=1e-6, atol=1e-9)  # the solver's KL is the true expected KL
    assert th.all(result.eta > 0)
    # the expected reward (exact for a quadratic) increases: evaluate with many samples of both distributions
    test_contexts = contexts.repeat(1, 20, 1)
    before = reward(
        test_contexts,
        gaussian.sample(test_contexts @ weight.transpose(-1, -2) + bias[:, None], chol[:, None], generator=gen),
    )
    new_mean = test_contexts @ result.weight.transpose(-1, -2) + result.bias[:, None]
    after = reward(test_contexts, gaussian.sample(new_mean, result.chol[:, None], generator=gen))
    assert th.all(after.mean(dim=1) > before.mean(dim=1))


def test_more_update_unconstrained_reaches_the_optimum():
    """With a loose bound (eta = 0) and an exact surrogate the solution is N(opt(c), omega H^-1 / 2)."""
    num, d, dc, n = 2, 3, 2, 400
    reward, hess, opt_weight, opt_bias, gen = _quadratic_problem(num, d, dc, seed=1)
    weight, bias, chol = _linear_gaussian(num, d, dc, gen)
    contexts = th.rand(num, n, dc, generator=gen, dtype=DT) * 2 - 1
    samples = gaussian.sample(contexts @ weight.transpose(-1, -2) + bias[:, None], chol[:, None], generator=gen)
    omega = 0.5
    result = more_linear_gaussian_update(
        weight, bias, chol, contexts, samples, reward(contexts, samples), th.ones(num, n, dtype=DT),
        1e6, omega, 1e-10,
    )  # fmt: skip
    assert th.all(result.eta == 0)
    th.testing.assert_close(result.weight, opt_weight, atol=1e-5, rtol=1e-5)
    th.testing.assert_close(result.bias, opt_bias, atol=1e-5, rtol=1e-5)
    # R = -(x - opt)^T H (x - opt) = -1/2 x^T (2H) x + ...: Sigma = omega (2H)^-1
    th.testing.assert_close(
        result.chol @ result.chol.transpose(-1, -2), omega * th.linalg.inv(2 * hess), atol=1e-5, rtol=1e-5
    )


def test_solver_minimises_the_dual():
    gen = th.Generator().manual_seed(3)
    num, d = 5, 6
    eigvals = th.randn(num, d, generator=gen, dtype=DT)  # indefinite surrogates: eta_min > 0
    sq_lin = th.rand(num, d, generator=gen, dtype=DT) * 5
    bound, omega = 0.05, 0.1
    eta, kl = solve_more_dual(eigvals, sq_lin, omega, bound)
    assert th.all(eta > (-eigvals.min(dim=1).values).clamp_min(0))
    th.testing.assert_close(kl, th.full_like(kl, bound), atol=1e-9, rtol=0)
    assert th.all(kl <= bound)
    # g'(eta) = eps - KL (envelope theorem), checked by central differences; and eta is the minimiser
    step = 1e-6
    derivative = (
        more_dual(eta + step, eigvals, sq_lin, omega, bound) - more_dual(eta - step, eigvals, sq_lin, omega, bound)
    ) / (2 * step)
    th.testing.assert_close(derivative, bound - more_kl(eta, eigvals, sq_lin, omega), atol=1e-5, rtol=0)
    for factor in (0.9, 1.1, 2.0):
        other = (-eigvals.min(dim=1).values).clamp_min(0) + factor * (eta - (-eigvals.min(dim=1).values).clamp_min(0))
        assert th.all(more_dual(other, eigvals, sq_lin, omega, bound) >= more_dual(eta, eigvals, sq_lin, omega, bound))
    scipy_optimize = pytest.importorskip("scipy.optimize")
    for k in range(num):
        low = float((-eigvals[k].min()).clamp_min(0)) + 1e-9

        def dual(x: float, k: int = k) -> float:
            return more_dual(th.tensor([x], dtype=DT), eigvals[k : k + 1], sq_lin[k : k + 1], omega, bound).item()

        best = scipy_optimize.minimize_scalar(dual, bounds=(low, low + 1e4), method="bounded", options={"xatol": 1e-10})
        assert dual(eta[k].item()) <= best.fun + 1e-7


def test_context_distribution_update_without_inputs():
    """The context update is the dc = 0 case: a Gaussian moves towards the maximum of a quadratic in c."""
    gen = th.Generator().manual_seed(4)
    num, d, n, bound, beta = 2, 3, 200, 0.01, 0.5
    target = th.tensor([[2.0, -1.0, 0.5], [-3.0, 0.0, 1.0]], dtype=DT)
    mean, chol = th.zeros(num, d, dtype=DT), 0.5 * th.eye(d, dtype=DT).repeat(num, 1, 1)
    for _ in range(30):
        samples = gaussian.sample(mean, chol, n, generator=gen).transpose(0, 1)  # (K, n, d)
        rewards = -(samples - target[:, None]).square().sum(-1)  # (K, n)
        result = more_linear_gaussian_update(
            th.zeros(num, d, 0, dtype=DT), mean, chol, th.zeros(num, n, 0, dtype=DT), samples, rewards,
            th.ones(num, n, dtype=DT), bound, beta, 1e-6,
        )  # fmt: skip
        kl = gaussian.kl(result.bias, result.chol, mean, chol)
        assert th.all(kl <= bound + 1e-6)
        distance_before = (mean - target).norm(dim=-1)
        mean, chol = result.bias, result.chol
        assert th.all((mean - target).norm(dim=-1) < distance_before)


def test_fit_recovers_an_exact_quadratic_and_ignores_zero_weights():
    gen = th.Generator().manual_seed(5)
    num, d, du, n = 2, 3, 2, 300
    quad = th.randn(num, d, d, generator=gen, dtype=DT)
    quad = quad + quad.transpose(-1, -2)
    cross = th.randn(num, d, du, generator=gen, dtype=DT)
    linear = th.randn(num, d, generator=gen, dtype=DT)
    z = th.randn(num, n, d, generator=gen, dtype=DT)
    u = th.randn(num, n, du, generator=gen, dtype=DT)
    y = -0.5 * (z * (z @ quad)).sum(-1) + (z * (u @ cross.transpose(-1, -2) + linear[:, None])).sum(-1)
    y = y + 3.0 * u[..., 0] ** 2 - u[..., 1] + 7.0  # context-only terms go to q(u)
    weights = th.ones(num, n, dtype=DT)
    weights[:, ::3] = 0.0
    y_corrupt = th.where(weights > 0, y, th.full_like(y, 1e6))  # dropped samples must not matter
    model = fit_quadratic_surrogate(z, u, y_corrupt, weights, ridge=1e-10)
    th.testing.assert_close(model.quad, quad, atol=1e-6, rtol=1e-6)
    th.testing.assert_close(model.cross, cross, atol=1e-6, rtol=1e-6)
    th.testing.assert_close(model.linear, linear, atol=1e-6, rtol=1e-6)


# ----------------------------------------------------------------------------------------- punishments
def test_box_punishment_is_minus_20_d_squared_outside_and_zero_inside():
    punish = BoxDistancePunishment(np.array([-1.0, -0.2]), np.array([1.0, 0.5]))
    inside = np.array([[0.0, 0.0], [1.0, 0.5], [-1.0, -0.2], [0.3, 0.1]])
    np.testing.assert_array_equal(punish(inside), 0.0)
    outside = np.array([[1.5, 0.0], [0.0, -0.5], [2.0, 1.5], [-1.3, 0.9]])
    distances = np.array([0.5, 0.3, math.hypot(1.0, 1.0), math.hypot(0.3, 0.4)])
    np.testing.assert_allclose(punish(outside), -20.0 * distances**2, rtol=1e-12)
    np.testing.assert_allclose(BoxDistancePunishment([-1, -1], [1, 1], scale=5.0)([[3.0, 0.0]]), [-20.0])


def test_ball_and_nearest_valid_punishments():
    ball = BallDistancePunishment(0.5)
    np.testing.assert_allclose(ball(np.array([[0.3, 0.0], [0.0, -0.5], [0.6, 0.8]])), [0.0, 0.0, -20.0 * 0.5**2])
    reference = MultimodalBanditEnv().sample_contexts(4000, np.random.default_rng(0))
    nearest = NearestValidPunishment(reference)
    box = BoxDistancePunishment(np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    outside = np.array([[1.5, 0.0], [0.0, -1.2], [-2.0, 0.3]])
    np.testing.assert_allclose(nearest.distance(outside), box.distance(outside), atol=0.05)


def test_auto_punishment_follows_the_valid_set():
    bandit = SVSL("MPPolicy", BANDIT, seed=0, samples_per_component=20)
    assert isinstance(bandit._resolve_punishment(), BoxDistancePunishment)
    reacher = SVSL("MPPolicy", "diskill/Reacher5L-v0", seed=0, samples_per_component=20)
    # the reacher exposes its disk (context_radius): the exact distance to the disk, not the Box's (0 in its corners)
    assert isinstance(reacher._resolve_punishment(), BallDistancePunishment)


def test_invalid_contexts_are_punished_not_executed():
    calls = []

    def punishment(contexts: np.ndarray) -> np.ndarray:
        calls.append(contexts.copy())
        return -20.0 * np.square(np.linalg.norm(contexts - np.clip(contexts, -1.0, 1.0), axis=-1))

    # wide context distributions: many samples fall outside the bandit's Box [-1, 1]^2
    model = SVSL(
        "MPPolicy", BANDIT, seed=0, samples_per_component=200, init_context_std_scale=2.0, context_punishment=punishment
    )
    model.learn(1)
    returns, infos = model._last_returns, model._last_infos
    valid = infos["context_valid"]
    assert model.num_timesteps == 200 == len(returns)  # executed + punished episodes
    assert 0 < valid.sum() < 200
    assert len(calls) == 1 and len(calls[0]) == int((~valid).sum())
    assert np.all(np.abs(calls[0]).max(axis=1) > 1.0)  # only invalid contexts reach the punishment
    np.testing.assert_allclose(returns[~valid], punishment(calls[0]))
    assert np.all(returns[~valid] < 0) and np.all(infos["context_punishment"][valid] == 0)
    assert not infos["executed"][~valid].any() and infos["executed"][valid].all()
    assert not infos["success"][~valid].any()
    np.testing.assert_allclose(model._train_stats["punished_rate"], 1 - valid.mean())

    offset = SVSL("MPPolicy", BANDIT, seed=0, init_context_std_scale=2.0, punishment_offset="min_return")
    offset.learn(1)
    returns, valid = offset._last_returns, offset._last_infos["context_valid"]
    assert returns[~valid].max() <= returns[valid].min()


# ------------------------------------------------------------------------------ policy, schedule, save/load
def test_gating_sums_to_one_and_predict():
    model = SVSL("MPPolicy", BANDIT, seed=0, num_initial_components=4, samples_per_component=20)
    model.learn(40)
    contexts = np.random.default_rng(0).uniform(-1.5, 1.5, size=(30, 2))
    gating = model.policy.gating(contexts)  # (M, K)
    assert gating.shape == (30, 4)
    np.testing.assert_allclose(gating.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(gating >= 0)
    np.testing.assert_allclose(model.policy.gating(contexts[:1]), gating[:1], atol=1e-14)  # no batch dependence
    assert np.ptp(gating[0]) > 1e-6
    # Bayes with a uniform prior: the gating is the normalised Gaussian context densities
    densities = model.policy.context_probabilities(contexts)  # (K, M)
    np.testing.assert_allclose(gating, (densities / densities.sum(axis=0)).T, rtol=1e-10)
    # contexts outside the Box too (SVSL's Gaussians reach there): predict extrapolates on request
    # the deterministic parameters are the mean of the most probable component (shapes: test_algorithms.py)
    batch, _ = model.predict(contexts, deterministic=True, extrapolate=True)
    expert = gating.argmax(axis=1)
    policy = model.policy
    means = (policy.expert_weight[expert] @ th.as_tensor(contexts)[..., None])[..., 0] + policy.expert_bias[expert]
    np.testing.assert_allclose(batch, means.numpy())


def test_schedule_adds_components_and_updates_newest_or_all():
    model = SVSL(
        "MPPolicy", BANDIT, seed=0, samples_per_component=10, add_component_every=3, fine_tune_every=4, max_components=3
    )
    log = []
    for _ in range(12):
        model.learn(1, reset_num_timesteps=False)  # exactly one iteration
        stats = model._train_stats
        log.append((int(stats["num_components"]), int(stats["updated_components"])))
    # t:        0       1       2       3 (add)  4 (all) 5       6 (add)  7       8 (all)  9      10      11
    expected = [(1, 1), (1, 1), (1, 1), (2, 1), (2, 2), (2, 1), (3, 1), (3, 1), (3, 3), (3, 1), (3, 1), (3, 1)]
    assert log == expected
    assert model.num_timesteps == 10 * sum(updated for _, updated in expected)


def test_save_load_keeps_the_component_schedule(tmp_path):
    """The round trip of one component is in test_algorithms.py; here the schedule's state with several."""
    model = SVSL("MPPolicy", BANDIT, seed=1, samples_per_component=20, add_component_every=2, fine_tune_every=3)
    model.learn(20 * 8)
    assert model.policy.num_components >= 3
    path = tmp_path / "svsl.zip"
    model.save(path)
    loaded = SVSL.load(path, env=gym.make(BANDIT))
    assert isinstance(loaded.policy, SVSLPolicy)
    assert loaded.policy.num_components == model.policy.num_components
    assert loaded._svsl_iteration == model._svsl_iteration and loaded._newest_start == model._newest_start
    # training goes on identically (rng, schedule and punishment are saved): a component added, all fine-tuned
    model.learn(40, reset_num_timesteps=False)
    loaded.learn(40, reset_num_timesteps=False)
    for name, value in model.policy.state_dict().items():
        th.testing.assert_close(loaded.policy.state_dict()[name], value, rtol=0, atol=0)


def test_constructor_validates_arguments():
    with pytest.raises(ValueError, match="max_components"):
        SVSL("MPPolicy", BANDIT, num_initial_components=3, max_components=2)
    with pytest.raises(ValueError, match="context_punishment"):
        SVSL("MPPolicy", BANDIT, context_punishment="sphere")
    with pytest.raises(ValueError, match="expert_kl_bound"):
        SVSL("MPPolicy", BANDIT, expert_kl_bound=0.0)
    with pytest.raises(ValueError, match="samples_per_component"):
        SVSL("MPPolicy", BANDIT, samples_per_component=1)


def test_defaults_are_the_papers_table():
    model = SVSL("MPPolicy", BANDIT)
    assert (model.add_component_every, model.fine_tune_every, model.num_components_add) == (1000, 50, 1)
    assert (model.num_initial_components, model.max_components, model.samples_per_component) == (1, 20, 200)
    assert (model.alpha, model.beta, model.expert_kl_bound, model.context_kl_bound) == (1e-4, 0.5, 0.01, 0.01)
    assert model.punishment_scale == 20.0


# ----------------------------------------------------------------------------------------- learning runs
def _evaluate(model: SVSL, num: int = 1000) -> float:
    env = MultimodalBanditEnv()
    contexts = env.sample_contexts(num, np.random.default_rng(123))
    return float(env.execute(contexts, model.predict(contexts, deterministic=True)[0])[0].mean())


def test_bandit_short_run_raises_the_mean_return():
    model = SVSL("MPPolicy", BANDIT, seed=0)
    before = _evaluate(model)
    model.learn(200 * 60)  # 60 iterations of one component, a few seconds
    after = _evaluate(model)
    assert before < -2.0
    assert after > before + 1.0
    assert model._train_stats["expert_kl"] <= 0.01 + 1e-6 and model._train_stats["context_kl"] <= 0.01 + 1e-6


@pytest.mark.skipif(TABLE_TENNIS not in registry, reason=f"{TABLE_TENNIS} is not registered yet (env in progress)")
def test_table_tennis_iterations_run():
    model = SVSL("MPPolicy", TABLE_TENNIS, seed=0, samples_per_component=40)
    model.learn(80)
    returns, infos = model._last_returns, model._last_infos
    assert model.num_timesteps == 80 and returns.shape == (40,)
    assert np.all(np.isfinite(returns))
    assert infos["context_valid"].any()  # some contexts executed (and possibly some punished)
    assert np.all(np.isfinite(model.policy.expert_bias.numpy()))
    assert model.policy.param_dim == model.action_space.shape[0]


@pytest.mark.slow
def test_bandit_long_run_with_components():
    model = SVSL("MPPolicy", BANDIT, seed=0, add_component_every=150, fine_tune_every=10, max_components=4)
    model.learn(200 * 700)
    assert model.policy.num_components == 4
    assert _evaluate(model) > -0.3
