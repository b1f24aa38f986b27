"""SB3's callbacks (evaluation, checkpoints, progress bar) and our TensorBoard analysis with the black-box algorithms.

The callback protocol itself (on_step per episode, on_rollout_end per iteration, False stops learn) is tested over
every algorithm in test_algorithms.py.
"""

from __future__ import annotations

import glob

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from tests.sizes import BANDIT, TINY, tiny_model

#: two experts x 5 episodes: two iterations in 20 episodes
TWO_EXPERTS = {**TINY, "num_experts": 2, "samples_per_expert": 5}


def test_eval_checkpoint_progress_bar_and_tensorboard_run(tmp_path):
    eval_env = gym.make(BANDIT)
    eval_cb = EvalCallback(eval_env, n_eval_episodes=4, eval_freq=24, log_path=str(tmp_path / "eval"), verbose=0)
    ckpt_cb = CheckpointCallback(save_freq=24, save_path=str(tmp_path / "ckpt"), name_prefix="diskill")
    model = tiny_model("diskill", tensorboard_log=str(tmp_path / "tb"))
    model.learn(48, callback=[eval_cb, ckpt_cb], progress_bar=True, tb_log_name="bandit")
    evaluations = np.load(tmp_path / "eval" / "evaluations.npz")
    np.testing.assert_array_equal(evaluations["timesteps"], [24, 48])
    assert sorted(p.split("_")[-2] for p in glob.glob(str(tmp_path / "ckpt" / "*.zip"))) == ["24", "48"]
    assert glob.glob(str(tmp_path / "tb" / "bandit_1" / "events.out.tfevents.*"))


def test_tensorboard_gets_expert_scalars_plots_and_hparams_by_default(tmp_path):
    model = tiny_model("lindiskill", tensorboard_log=str(tmp_path), tensorboard_analysis_freq=2,
                       **{**TWO_EXPERTS, "expert_hidden_sizes": []})  # fmt: skip
    assert model.default_tb_log_name() == "LinDiSkilL"
    model.learn(20)  # two iterations of 2 x 5
    accumulator = EventAccumulator(str(tmp_path / "LinDiSkilL_1"), size_guidance={"images": 0, "scalars": 0})
    accumulator.Reload()
    tags = accumulator.Tags()
    for key in ("gating_mass", "context_entropy", "expert_entropy", "mean_return"):
        assert {f"experts/{key}/0", f"experts/{key}/1"} <= set(tags["scalars"])
    gating = [accumulator.Scalars(f"experts/gating_mass/{o}")[-1].value for o in range(2)]
    assert sum(gating) == pytest.approx(1.0, abs=1e-6)  # pi(o|c) sums to one over the experts
    assert [e.step for e in accumulator.Images("eval/context_regions")] == [20]
    assert "_hparams_/experiment" in accumulator.PluginTagToContent("hparams")
    # DiSkilL proper is named apart; 0 turns the analysis callback off
    neural = tiny_model("diskill", tensorboard_log=str(tmp_path), tensorboard_analysis_freq=0, **TWO_EXPERTS)
    neural.learn(10)
    accumulator = EventAccumulator(str(tmp_path / "DiSkilL_1"))
    accumulator.Reload()
    assert not accumulator.Tags()["images"]
    with pytest.raises(KeyError):
        accumulator.PluginTagToContent("hparams")
