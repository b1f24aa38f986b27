"""DiSkilL, LinDi-SkilL and BBRL as SB3 algorithms: inference, gating, save/load, determinism, callbacks, logs."""

from __future__ import annotations

import glob

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.logger import configure

from sb3_diskill import BBRL, DiSkilL
from tests.sizes import TINY

BANDIT = "diskill/MultimodalBandit-v0"


def tiny_diskill(policy="MPPolicy", env=BANDIT, seed=0, **kwargs):
    return DiSkilL(policy, env, seed=seed, **{**TINY, **kwargs})


def test_import_registers_envs_and_readme_example_runs():
    model = DiSkilL("MPPolicy", "diskill/Reacher5L-v0", **{**TINY, "samples_per_expert": 4})
    model.learn(12)
    assert model.num_timesteps == 12
    assert model.policy.experts.mean_net.num_layers == 2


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


def test_predict_shapes_and_no_clipping():
    model = tiny_diskill()
    context = np.array([0.1, -0.2])
    single, state = model.predict(context, deterministic=True)
    assert single.shape == (2,) and state is None
    batch, _ = model.predict(np.stack([context, -context]), deterministic=True)
    assert batch.shape == (2, 2)
    np.testing.assert_allclose(batch[0], single)
    # stochastic parameters are samples (init std 1) and are not clipped to the parameter Box
    samples, _ = model.predict(np.tile(context, (2000, 1)), deterministic=False)
    assert samples.std(axis=0).min() > 0.5
    assert np.abs(samples).max() > model.action_space.high[0]
    with pytest.raises(ValueError, match="contexts"):
        model.predict(np.zeros((2, 3)))


def test_save_load_identical_predictions_and_optimizer_state(tmp_path):
    model = tiny_diskill()
    model.learn(48)
    contexts = np.random.default_rng(1).uniform(-1, 1, size=(10, 2))
    path = tmp_path / "diskill.zip"
    model.save(path)
    loaded = DiSkilL.load(path, env=gym.make(BANDIT))
    np.testing.assert_array_equal(
        loaded.predict(contexts, deterministic=True)[0], model.predict(contexts, deterministic=True)[0]
    )
    np.testing.assert_array_equal(loaded.policy.gating(contexts), model.policy.gating(contexts))
    for name in ("expert_optimizer", "critic_optimizer", "context_optimizer"):
        saved = getattr(model.policy, name).state_dict()["state"]
        restored = getattr(loaded.policy, name).state_dict()["state"]
        assert saved.keys() == restored.keys() and len(saved) > 0
        for key in saved:
            th.testing.assert_close(saved[key]["exp_avg"], restored[key]["exp_avg"])
    loaded.learn(24, reset_num_timesteps=False)
    assert loaded.num_timesteps == 48 + 24


def test_same_seed_same_returns():
    def returns(seed):
        model = tiny_diskill(env="diskill/Reacher5L-v0", seed=seed, samples_per_expert=4)
        out = []
        for _ in range(3):
            model.learn(12, reset_num_timesteps=False)
            out.append(model._last_returns.copy())
        return np.concatenate(out)

    np.testing.assert_array_equal(returns(3), returns(3))
    assert not np.array_equal(returns(3), returns(4))


def test_callbacks_progress_bar_and_tensorboard(tmp_path):
    eval_env = gym.make(BANDIT)
    eval_cb = EvalCallback(eval_env, n_eval_episodes=4, eval_freq=24, log_path=str(tmp_path / "eval"), verbose=0)
    ckpt_cb = CheckpointCallback(save_freq=24, save_path=str(tmp_path / "ckpt"), name_prefix="diskill")
    model = tiny_diskill(tensorboard_log=str(tmp_path / "tb"))
    model.learn(48, callback=[eval_cb, ckpt_cb], progress_bar=True, tb_log_name="bandit")
    evaluations = np.load(tmp_path / "eval" / "evaluations.npz")
    np.testing.assert_array_equal(evaluations["timesteps"], [24, 48])
    assert sorted(p.split("_")[-2] for p in glob.glob(str(tmp_path / "ckpt" / "*.zip"))) == ["24", "48"]
    assert glob.glob(str(tmp_path / "tb" / "bandit_1" / "events.out.tfevents.*"))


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


def test_bbrl_save_load_and_learn(tmp_path):
    model = BBRL(
        "MPPolicy",
        BANDIT,
        samples_per_iteration=16,
        expert_hidden_sizes=[8],
        critic_hidden_sizes=[8],
        expert_epochs=5,
        critic_epochs=5,
        seed=0,
    )
    model.learn(32)
    assert model.num_timesteps == 32
    contexts = np.random.default_rng(2).uniform(-1, 1, size=(5, 2))
    model.save(tmp_path / "bbrl.zip")
    loaded = BBRL.load(tmp_path / "bbrl.zip", env=gym.make(BANDIT))
    np.testing.assert_array_equal(
        loaded.predict(contexts, deterministic=True)[0], model.predict(contexts, deterministic=True)[0]
    )
    loaded.learn(16, reset_num_timesteps=False)
    assert loaded.num_timesteps == 48
