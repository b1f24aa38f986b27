"""Di-SkilL's algorithm settings that follow the authors' release (FIDELITY.md A1-A5), on hand-checked cases."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.running_mean_std import RunningMeanStd

from sb3_diskill import DiSkilL
from sb3_diskill.diskill.diskill import sampled_log_context_probs
from sb3_diskill.moe import gaussian
from sb3_diskill.moe.context_dist import EnergyContextDistribution
from sb3_diskill.moe.expert_objective import ExpertObjective
from sb3_diskill.moe.mixture import log_gating
from sb3_diskill.moe.projections import TrustRegionProjection, kl_mean_part, trust_region_loss
from tests.sizes import TINY

BANDIT = "diskill/MultimodalBandit-v0"
F64 = th.float64


def tiny(seed: int = 0, **kwargs) -> DiSkilL:
    return DiSkilL("MPPolicy", BANDIT, seed=seed, **{**TINY, **kwargs})


def shift_returns_after_first_iteration(model: DiSkilL, shift: float) -> None:
    """Add ``shift`` to every return the model sees from its second iteration on."""
    execute, calls = model._execute, []

    def shifted(contexts, params):
        returns, infos = execute(contexts, params)
        calls.append(None)
        return (returns + shift if len(calls) > 1 else returns), infos

    model._execute = shifted


def trained(shift: float | None = None, **kwargs) -> DiSkilL:
    """Build and train for 2 iterations (built and trained one after the other: models share torch's global RNG)."""
    model = tiny(**kwargs)
    if shift is not None:
        shift_returns_after_first_iteration(model, shift)
    model.learn(48)  # 2 iterations of 3 x 8
    return model


def context_params(model: DiSkilL) -> list[th.Tensor]:
    return [p.detach().clone() for p in model.policy.context_dist.parameters()]


# ------------------------------------------------------------------------------------- A1: the baseline
def test_constant_return_shift_leaves_the_context_update_unchanged():
    """R -> R + 1000 from the second iteration on cancels in (R - b_o) with b_o this iteration's own mean."""
    plain, shifted = trained(), trained(shift=1000.0)
    for a, b in zip(context_params(plain), context_params(shifted), strict=True):
        th.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    # the window is each expert's own returns: iteration 2's shifted returns are in it
    assert shifted.return_history.shape == (1, 3, 8)
    th.testing.assert_close(shifted.return_history - plain.return_history, th.full((1, 3, 8), 1000.0, dtype=F64))


def test_a_window_that_spans_the_shift_does_not_cancel_it():
    """The test above can fail: with a 2-iteration window the unshifted first iteration is in the baseline."""
    plain, shifted = trained(baseline_window=2), trained(shift=1000.0, baseline_window=2)
    diff = max((a - b).abs().max().item() for a, b in zip(context_params(plain), context_params(shifted), strict=True))
    assert diff > 1e-4


def test_baseline_is_each_experts_own_mean_over_its_window():
    model = tiny(baseline_window=2)
    first = th.arange(24, dtype=F64).reshape(3, 8)  # (K, n)
    second = 100.0 * th.ones(3, 8, dtype=F64)
    second[0] = -50.0
    b1 = model._context_baseline(first)  # window holds one iteration so far
    th.testing.assert_close(b1[:, 0], first.mean(dim=1))
    b2 = model._context_baseline(second)
    th.testing.assert_close(b2[:, 0], (first.mean(dim=1) + second.mean(dim=1)) / 2)
    b3 = model._context_baseline(first)  # the oldest iteration leaves the window
    th.testing.assert_close(b3[:, 0], (first.mean(dim=1) + second.mean(dim=1)) / 2)


def test_one_experts_returns_do_not_enter_another_experts_baseline():
    a, b = tiny(), tiny()
    returns = th.randn(3, 8, dtype=F64, generator=th.Generator().manual_seed(1))
    changed = returns.clone()
    changed[0] += 1e6
    base_a, base_b = a._context_baseline(returns), b._context_baseline(changed)
    th.testing.assert_close(base_a[1:], base_b[1:])
    assert abs(base_b[0, 0].item() - base_a[0, 0].item() - 1e6) < 1e-6


def test_baseline_window_is_saved_and_an_old_file_loads(tmp_path):
    model = tiny(baseline_window=3)
    model.learn(24)
    model.save(tmp_path / "new.zip")
    loaded = DiSkilL.load(tmp_path / "new.zip", env=gym.make(BANDIT))
    th.testing.assert_close(loaded.return_history, model.return_history, equal_nan=True)
    assert loaded.baseline_window == 3

    # A file written before the per-expert baseline: it carries return_rms and no return_history.
    old = tiny()
    old.return_rms = RunningMeanStd(shape=())
    old.return_rms.update(np.array([5.0, 7.0]))
    old._get_torch_save_params = lambda: (
        ["policy", "policy.expert_optimizer", "policy.critic_optimizer", "policy.context_optimizer"],
        [],
    )
    old.save(tmp_path / "old.zip")
    loaded = DiSkilL.load(tmp_path / "old.zip", env=gym.make(BANDIT))
    assert not hasattr(loaded, "return_rms")
    assert th.isnan(loaded.return_history).all()
    loaded.learn(24)
    assert th.isfinite(loaded.return_history).all()


def test_baseline_window_must_be_a_positive_integer():
    with pytest.raises(ValueError, match="baseline_window"):
        tiny(baseline_window=0)


# ----------------------------------------------------------------------- A2, A3: normalising batches
def test_sampled_log_context_probs_by_hand():
    log_ctx = th.log(th.tensor([[0.5, 0.3, 0.2], [0.1, 0.1, 0.8]], dtype=F64))  # (K=2, N=3)
    idx = th.tensor([[0, 2], [2, 2]])  # expert 1 drew context 2 twice
    env = sampled_log_context_probs(log_ctx, idx, "env_batch")
    th.testing.assert_close(env, th.log(th.tensor([[0.5, 0.2], [0.8, 0.8]], dtype=F64)))
    own = sampled_log_context_probs(log_ctx, idx, "expert_samples")
    th.testing.assert_close(own, th.log(th.tensor([[0.5 / 0.7, 0.2 / 0.7], [0.5, 0.5]], dtype=F64)))


def test_sample_gating_by_hand_and_sums_to_one():
    model = tiny(gating_normalization="expert_samples")
    # K = 3 experts, N = 4 env contexts, n = 2 samples per expert
    p = th.tensor([[0.1, 0.2, 0.3, 0.4], [0.4, 0.3, 0.2, 0.1], [0.25, 0.25, 0.25, 0.25]], dtype=F64)
    log_ctx = p.log()
    idx = th.tensor([[0, 1], [2, 3], [1, 1]])
    got = model._sample_log_gating(log_ctx, log_gating(log_ctx), idx)  # (K, K*n)
    expected = th.empty(3, 6, dtype=F64)
    for o in range(3):
        own = p[:, idx[o]]  # (K', n): every pi(c|o') on expert o's contexts
        own = own / own.sum(dim=1, keepdim=True)  # normalised over o's n contexts
        expected[:, 2 * o : 2 * o + 2] = own / own.sum(dim=0, keepdim=True)  # Bayes, uniform prior
    th.testing.assert_close(got.exp(), expected)
    th.testing.assert_close(got.exp().sum(dim=0), th.ones(6, dtype=F64))
    # the default reads the env-batch gating off at the samples
    model.gating_normalization = "env_batch"
    th.testing.assert_close(
        model._sample_log_gating(log_ctx, log_gating(log_ctx), idx), log_gating(log_ctx)[:, idx.reshape(-1)]
    )


@pytest.mark.parametrize("option", ["context_ratio_normalization", "gating_normalization"])
def test_normalization_options_change_learning_and_are_checked(option):
    """Both options change what is learned: the ratio's the context update, the gating's the responsibilities
    alpha log pi(o|c,theta) in both updates' rewards. alpha = 1 and energy networks far from uniform (output gain 1)
    so that two tiny iterations show it; the output bias of the energy networks is left out of the comparison (its
    gradient is zero, see test_energy_backprop)."""
    kwargs = {"alpha": 1.0, "policy_kwargs": {"context_output_gain": 1.0}}
    default, release = trained(**kwargs), trained(**kwargs, **{option: "expert_samples"})
    assert getattr(default, option) == "env_batch"
    diff = max(
        (a - b).abs().max().item()
        for (name, a), b in zip(default.policy.named_parameters(), release.policy.parameters(), strict=True)
        if name != "context_dist.energy_net.biases.1"
    )
    assert diff > 1e-5
    with pytest.raises(ValueError, match=option):
        tiny(**{option: "batch"})


# ------------------------------------------------------------------ A4: the trust-region regression term
def _experts(seed: int = 0):
    gen = th.Generator().manual_seed(seed)
    k, n, d = 3, 6, 4
    chol_old = th.randn(k, d, d, generator=gen, dtype=F64).mul(0.2).add(1.3 * th.eye(d, dtype=F64)).tril()
    chol_old.diagonal(dim1=-2, dim2=-1).abs_()
    mean_old = th.randn(k, n, d, generator=gen, dtype=F64)
    params = mean_old + th.randn(k, n, d, generator=gen, dtype=F64)
    adv = th.randn(k, n, generator=gen, dtype=F64)
    chol = (chol_old * 1.3).requires_grad_()  # outside the covariance bound
    mean = (mean_old + 0.5 * th.randn(k, n, d, generator=gen, dtype=F64)).requires_grad_()  # outside the mean bound
    return mean, chol, mean_old, chol_old, params, adv


def test_regression_term_mean_part_only_by_hand():
    mean, chol, mean_old, chol_old, _, _ = _experts()
    proj = TrustRegionProjection("kl", mean_bound=0.05, cov_bound=0.01)
    mean_proj, chol_proj = proj(mean, chol, mean_old, chol_old)
    mean_only = trust_region_loss(mean, chol, mean_proj, chol_proj, full_kl=False)
    by_hand = kl_mean_part(mean, mean_proj.detach(), chol_proj.detach()[:, None]).mean()
    th.testing.assert_close(mean_only, by_hand)
    full = trust_region_loss(mean, chol, mean_proj, chol_proj)
    cov = gaussian.kl_cov_part(chol, chol_proj.detach()).mean()
    th.testing.assert_close(full, by_hand + cov)
    assert cov.item() > 1e-3  # the two settings differ on this case


@pytest.mark.parametrize("proj_type", ["kl", "w2", "frob"])
def test_objective_mean_only_regression_matches_the_public_layer(proj_type):
    mean, chol, mean_old, chol_old, params, adv = _experts(1)
    proj = TrustRegionProjection(proj_type, mean_bound=0.05, cov_bound=0.01)
    mean_proj, chol_proj = proj(mean, chol, mean_old, chol_old)
    expected = trust_region_loss(mean, chol, mean_proj, chol_proj, full_kl=False)
    _, parts = ExpertObjective(proj, mean_old, chol_old, params, adv, 0.1, 100.0, full_kl=False)(mean, chol)
    th.testing.assert_close(parts["trust_region_loss"], expected.detach(), rtol=1e-10, atol=1e-12)


def test_algorithms_default_to_the_mean_part():
    assert tiny().full_kl_regression is False
    assert tiny(full_kl_regression=True).full_kl_regression is True


# --------------------------------------------------------------------------- A5: energy output gain
def test_energy_networks_start_near_uniform():
    ebm = EnergyContextDistribution(10, 2, (16, 16), context_low=[-1, -1], context_high=[1, 1])
    contexts = th.rand(5000, 2, generator=th.Generator().manual_seed(0)) * 2 - 1
    log_p = ebm.log_probs(contexts)  # (K, N)
    ratio = (log_p.max(dim=1).values - log_p.min(dim=1).values).exp()  # max/min probability per expert
    assert ratio.max().item() < 1.1
    wide = EnergyContextDistribution(10, 2, (16, 16), context_low=[-1, -1], context_high=[1, 1], output_gain=1.0)
    wide_ratio = (wide.log_probs(contexts).max(dim=1).values - wide.log_probs(contexts).min(dim=1).values).exp()
    assert wide_ratio.max().item() > 1.5
    # the policy builds its energy networks with the release's gain
    model = tiny()
    out = model.policy.context_dist.energy_net.weights[-1].detach()  # (K, H, 1)
    assert math.isclose(model.policy._constructor_kwargs["context_output_gain"], 0.01)
    assert out.abs().max().item() < 0.05
