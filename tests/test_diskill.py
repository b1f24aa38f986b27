"""Di-SkilL and LinDi-SkilL in particular: the gating, the logged keys, the trust regions, the constructor's checks.

What every algorithm does (learn, predict, save/load, callbacks, bad input, determinism) is in test_algorithms.py.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.logger import configure

from sb3_diskill import DiSkilL
from tests.sizes import BANDIT, TINY


def tiny_diskill(policy="MPPolicy", env=BANDIT, seed=0, **kwargs):
    return DiSkilL(policy, env, seed=seed, **{**TINY, **kwargs})


def test_gating_sums_to_one_and_single_context_is_not_uniform():
    model = tiny_diskill()
    model.learn(24)
    contexts = np.random.default_rng(0).uniform(-1, 1, size=(20, 2))
    gating = model.policy.gating(contexts)  # (M, K)
    assert gating.shape == (20, 3)
    np.testing.assert_allclose(gating.sum(axis=1), 1.0, atol=1e-12)
    # Normalised over the reference batch: a context's gating does not depend on the batch it comes in.
    np.testing.assert_allclose(model.policy.gating(contexts[:1]), gating[:1], atol=1e-12)
    assert np.ptp(gating[0]) > 1e-6  # not the uniform 1/K that normalising over a batch of one would give
    probs = model.policy.context_probabilities(contexts)  # (K, M)
    assert probs.shape == (3, 20) and np.all(probs > 0)


def test_stochastic_parameters_are_not_clipped_to_the_parameter_box():
    """Samples of the experts (init std 1) go beyond the parameter Box: the env, not predict, bounds them."""
    samples, _ = tiny_diskill().predict(np.tile([0.1, -0.2], (2000, 1)), deterministic=False)
    assert samples.std(axis=0).min() > 0.5
    assert np.abs(samples).max() > gym.make(BANDIT).action_space.high[0]


def test_logged_keys(tmp_path):
    model = tiny_diskill()
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(48)
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    for key in (
        "rollout/ep_rew_mean",
        "rollout/success_rate",
        "train/kl_mean_raw",
        "train/kl_cov_raw",
        "train/kl_mean_projected",
        "train/kl_cov_projected",
        "train/expert_entropy",
        "train/context_entropy",
        "train/active_experts",
        "train/expert_loss",
        "train/critic_loss",
        "train/context_loss",
        "time/fps",
        "time/sim_steps",
    ):
        assert key in header, key


@pytest.mark.parametrize("proj_type", ["kl", "w2", "frob"])
def test_trust_region_holds_during_learning(proj_type, tmp_path):
    model = tiny_diskill(projection_type=proj_type, mean_bound=0.05, cov_bound=0.005, expert_epochs=20)
    model.learn(48)
    if proj_type == "kl":  # the logged KL parts are KL quantities: the KL layer bounds exactly them
        assert model._train_stats["kl_mean_projected"] <= 0.05 + 1e-6
        assert model._train_stats["kl_cov_projected"] <= 0.005 + 1e-6
    assert np.isfinite(model._train_stats["expert_loss"])


def test_linear_policy_and_curriculum_switch():
    assert tiny_diskill().policy.experts.mean_net.num_layers == 2  # TINY's one hidden layer
    model = tiny_diskill(policy="LinearMPPolicy", curriculum=False, beta=2000.0)
    assert model.policy.experts.mean_net.num_layers == 1
    model.learn(24)
    assert np.isfinite(model._train_stats["context_loss"])
    with pytest.raises(ValueError, match="expert_hidden_sizes"):
        tiny_diskill(policy="LinearMPPolicy", policy_kwargs=dict(expert_hidden_sizes=[4]))


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match="num_experts"):
        tiny_diskill(num_experts=0)
    with pytest.raises(ValueError, match="alpha"):
        tiny_diskill(alpha=-1.0)
    with pytest.raises(ValueError, match="proj_type"):
        tiny_diskill(projection_type="hellinger")
    with pytest.raises(ValueError, match=r"no policy 'MlpPolicy'; valid aliases: 'MPPolicy', 'LinearMPPolicy'"):
        tiny_diskill(policy="MlpPolicy")
