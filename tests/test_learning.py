"""Learning checks at small budgets: multi-modality on the bandit, progress on the reacher."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_diskill import BBRL, DiSkilL

BANDIT = "diskill/MultimodalBandit-v0"
# Larger trust regions than the paper's tables: this is a 2-D toy problem learned in ~60 iterations.
BANDIT_KWARGS = dict(expert_hidden_sizes=[32], critic_hidden_sizes=[16], mean_bound=0.3, cov_bound=0.05, seed=0)


def mode_mass(model, env, contexts: np.ndarray) -> np.ndarray:
    """Gating mass of the experts whose mean lies within 0.5 of each of the two optima, (M, 2)."""
    with th.no_grad():
        means = model.policy.experts.mean(th.as_tensor(contexts)).numpy()  # (K, M, 2)
    gating = model.policy.gating(contexts).T if hasattr(model.policy, "gating") else np.ones((1, len(contexts)))
    dist = np.linalg.norm(means[:, :, None, :] - env.mode_centers(contexts)[None], axis=-1)  # (K, M, 2)
    return (gating[:, :, None] * (dist < 0.5)).sum(axis=0)  # (M, 2)


@pytest.mark.slow  # ~50 s quiet, ~100-190 s on a loaded 2-core machine: the largest share of the default suite
def test_diskill_finds_both_modes_bbrl_one():
    # The share of contexts with both optima covered varies between seeds (0.50-0.95 at this budget, before and
    # after the release's defaults of issue 9), so the check is on the mean over two seeds.
    shares = []
    for seed in (0, 1):
        diskill = DiSkilL(
            "MPPolicy",
            BANDIT,
            num_experts=4,
            samples_per_expert=50,
            context_batch_size=1000,
            num_reference_contexts=1000,
            alpha=5e-2,
            beta=0.5,
            **{**BANDIT_KWARGS, "seed": seed},
        )
        env = diskill.get_env().envs[0].unwrapped
        contexts = env.sample_contexts(300, np.random.default_rng(1))
        diskill.learn(200)
        first_return = float(np.mean(diskill._last_returns))
        diskill.learn(11_800, reset_num_timesteps=False)
        mass = mode_mass(diskill, env, contexts)
        shares.append(np.mean(mass.min(axis=1) >= 0.1))
        assert float(np.mean(diskill._last_returns)) > first_return + 0.5
    # Most contexts: at least 10% of the gating on experts at each optimum.
    assert np.mean(shares) >= 0.5

    bbrl = BBRL("MPPolicy", BANDIT, samples_per_iteration=200, **BANDIT_KWARGS)
    bbrl.learn(12_000)
    bbrl_mass = mode_mass(bbrl, env, contexts)
    # One Gaussian: for a context, its mean sits near one optimum at most (never both).
    assert np.mean(bbrl_mass.min(axis=1) >= 0.1) == 0.0
    assert np.mean(bbrl_mass.max(axis=1) > 0) > 0.5  # ... and it did find one for most contexts


def test_short_learn_raises_reacher_return():
    model = DiSkilL(
        "MPPolicy",
        "diskill/Reacher5L-v0",
        num_experts=3,
        samples_per_expert=25,
        context_batch_size=500,
        num_reference_contexts=500,
        expert_hidden_sizes=[32, 32],
        critic_hidden_sizes=[32, 32],
        alpha=1e-2,
        beta=8.0,
        cov_bound=1e-3,
        seed=0,
    )
    model.learn(75)
    first = float(np.mean(model._last_returns))
    model.learn(75 * 11, reset_num_timesteps=False)
    assert float(np.mean(model._last_returns)) > first + 20.0
