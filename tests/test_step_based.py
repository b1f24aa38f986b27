"""The step-based twins (``...Step-v0``): their ``reset``'s checks, and their runs in evaluate (SB3's PPO):
episodes, evaluation, exact resume."""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import yaml
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_diskill import evaluate as cli
from sb3_diskill.common.batched_vec_env import BatchedStepVecEnv
from sb3_diskill.evaluate import step_based
from sb3_diskill.evaluate.checkpoints import CHECKPOINT_NAME, read_checkpoint
from sb3_diskill.evaluate.runs import run_one
from sb3_diskill_envs import STEP_BASED_IDS

REACHER = "diskill/Reacher5L-v0"
# 2 envs x 100 steps per iteration, 200-step episodes: 2 episodes end every second iteration
TINY_PPO = {
    "n_steps": 100,
    "batch_size": 50,
    "n_epochs": 2,
    "gamma": 1.0,
    "learning_rate": 0.001,
    "policy_kwargs": "dict(net_arch=dict(pi=[8], vf=[8]))",
}
TINY_VEC_ENV = {"n_envs": 2, "normalize": True}


@pytest.mark.parametrize("env_id", STEP_BASED_IDS)
def test_step_based_reset_refuses_numeric_strings_and_complex_contexts(env_id):
    env = gym.make(env_id)
    env.reset(seed=0)
    valid = env.unwrapped.context  # (dc,)
    for context in (valid.astype(str), valid + 0j, valid.astype(str).tolist()):
        with pytest.raises(TypeError, match=r"options\['context'\] must hold real numbers"):
            env.reset(options={"context": context})
    env.reset(options={"context": valid})  # a real context still resets
    np.testing.assert_array_equal(env.unwrapped.context, valid)
    env.close()


def test_step_twin_and_horizon():
    assert step_based.step_twin(REACHER) == "diskill/Reacher5LStep-v0"
    assert step_based.step_twin("diskill/BoxPushingObstacle-v0") == "diskill/BoxPushingObstacleStep-v0"
    assert step_based.horizon_of("diskill/Reacher5LStep-v0") == 200
    assert step_based.horizon_of("diskill/BoxPushingObstacleStep-v0") == 100
    with pytest.raises(ValueError, match="step-based twin.*TableTennis"):
        step_based.step_twin("diskill/TableTennis-v0")


def test_episodes_of_envs_in_lockstep():
    model = SimpleNamespace(n_envs=16, num_timesteps=0)
    counts = []
    for steps_per_env in (0, 199, 200, 399, 400, 1024):
        model.num_timesteps = 16 * steps_per_env
        counts.append((step_based.episodes_done(model, 200), step_based.at_episode_start(model, 200)))
    assert counts == [(0, True), (0, False), (16, True), (16, False), (32, True), (80, False)]
    # 16 x 1024 steps per iteration: every env starts an episode together every 25 iterations (25,600 steps each)
    starts = [
        it
        for it in range(1, 60)
        if step_based.at_episode_start(SimpleNamespace(n_envs=16, num_timesteps=it * 16 * 1024), 200)
    ]
    assert starts == [25, 50]


class _StillPolicy:
    """A model whose mean action is zero torque (the arm stays where it starts), without normalisation."""

    def predict(self, obs, deterministic=True):
        assert deterministic
        return np.zeros((obs.shape[0], 5), dtype=np.float32), None

    def get_vec_normalize_env(self):
        return None


def test_evaluation_on_a_constructed_policy():
    env = gym.make("diskill/Reacher5LStep-v0").unwrapped
    env.reset(options={"context": np.zeros(2)})
    tip = env.data.site("fingertip").xpos[:2].copy()  # the straight arm's tip at rest
    goals = np.array([[0.3, 0.0], [0.0, 0.4], [-0.2, -0.2], [0.0, -0.5]])
    venv = DummyVecEnv([lambda: gym.make("diskill/Reacher5LStep-v0")] * 2)
    result = step_based.evaluate_step_based(_StillPolicy(), goals, venv)
    # zero torque on a planar arm at rest: no motion, no control cost, the final reward -200 ||tip - goal|| alone
    np.testing.assert_allclose(result.returns, -200 * np.linalg.norm(tip - goals, axis=1), rtol=1e-6)
    np.testing.assert_array_equal(result.lengths, 200)
    assert not result.successes.any()
    # a goal 2 cm from the tip (the tip lies just outside the goals' disk of radius 0.5) succeeds
    near = tip * (np.linalg.norm(tip) - 0.02) / np.linalg.norm(tip)
    on_tip = step_based.evaluate_step_based(_StillPolicy(), np.stack([near, near]), venv)
    assert on_tip.successes.all()
    np.testing.assert_allclose(on_tip.returns, -200 * 0.02, rtol=1e-6)
    with pytest.raises(ValueError, match="multiple of the 2"):
        step_based.evaluate_step_based(_StillPolicy(), goals[:3], venv)
    assert step_based.eval_batch(500) == 100 and step_based.eval_batch(7) == 7 and step_based.eval_batch(202) == 2


def test_evaluation_contexts_are_those_of_a_black_box_run_of_the_seed():
    callback = step_based.StepBasedEvalCallback(REACHER, "diskill/Reacher5LStep-v0", n_eval_contexts=4, seed=7)
    callback.model = _StillPolicy()
    first, second = callback._run_protocol().contexts, callback._run_protocol().contexts
    # evaluate_black_box's draws from the same seed: the contexts, then one integer (its torch seed), per evaluation
    rng, env = np.random.default_rng(7), gym.make(REACHER).unwrapped
    np.testing.assert_array_equal(first, env.sample_contexts(4, rng))
    rng.integers(2**63)
    np.testing.assert_array_equal(second, env.sample_contexts(4, rng))


def _spec(run_dir: Path, budget: int, eval_freq: int, **extra) -> dict:
    spec = cli.RunSpec(
        "ppo",
        REACHER,
        3,
        budget,
        eval_freq,
        4,
        str(run_dir),
        "MlpPolicy",
        dict(TINY_PPO),
        vec_env=TINY_VEC_ENV,
        **extra,
    )
    return asdict(spec)


def _evaluations(run_dir: Path) -> dict[str, np.ndarray]:
    with np.load(run_dir / "evaluations.npz") as data:
        return {key: data[key] for key in data.files}


def test_ppo_run_in_episodes_with_exact_resume(tmp_path):
    budget, freq = 8, 4  # 8 episodes = 1600 steps = 8 iterations
    straight = run_one(_spec(tmp_path / "straight", budget, freq))
    assert straight["status"] == "ok", straight
    assert straight["episodes"] == 8 and straight["num_timesteps"] == 1600
    a = _evaluations(tmp_path / "straight")
    np.testing.assert_array_equal(a["timesteps"], [0, 4, 8])  # in episodes
    assert a["results"].shape == (3, 4) and "diversity_active" not in a
    assert not np.array_equal(a["results"][0], a["results"][-1])  # it learned something: equality is not trivial
    assert (tmp_path / "straight" / step_based.VEC_NORMALIZE_FILE).is_file()

    # pause asked for after 600 steps (per env 300: mid-episode) waits for 800 (every env starts an episode)
    paused_dir = tmp_path / "paused"
    first = run_one(_spec(paused_dir, budget, freq, pause_at=600))
    assert first["status"] == "paused" and first["num_timesteps"] == 800 and first["episodes"] == 4, first
    _, state = read_checkpoint(paused_dir / CHECKPOINT_NAME)
    assert state["num_timesteps"] == 800 and len(state["extra"]["contexts"]) == 2
    assert {"env_0", "env_1", "eval_env"} <= set(state["random"]["envs"])
    second = run_one(_spec(paused_dir, budget, freq, resume=True))
    assert second["status"] == "ok" and second["resumed_at"] == 800, second
    b = _evaluations(paused_dir)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    m1, m2 = PPO.load(tmp_path / "straight" / "model.zip"), PPO.load(paused_dir / "model.zip")
    for (name, p1), p2 in zip(m1.policy.state_dict().items(), m2.policy.state_dict().values(), strict=True):
        assert np.array_equal(p1.numpy(), p2.numpy()), name

    # exported in rl-zoo3's layout under the twin's name, with the normalisation statistics where enjoy reads them
    from sb3_diskill.evaluate.export import export_trained

    lines = []
    (card,) = export_trained(tmp_path, tmp_path / "trained", log=lines.append)
    folder = tmp_path / "trained" / "ppo" / "diskill-Reacher5LStep-v0_1"
    assert (folder / "diskill-Reacher5LStep-v0.zip").is_file() and not (folder / "episode.gif").exists()
    assert (folder / "diskill-Reacher5LStep-v0" / step_based.VEC_NORMALIZE_FILE).is_file()
    assert card["episodes"] == 8 and any("no episode.gif" in line for line in lines)
    saved = yaml.safe_load((folder / "diskill-Reacher5LStep-v0" / "config.yml").read_text())
    assert saved["normalize"] is True and saved["n_steps"] == TINY_PPO["n_steps"] and saved["policy"] == "MlpPolicy"
    # loaded with its statistics, frozen: the observations are normalised as in the run's evaluations
    venv = make_vec_env("diskill/Reacher5LStep-v0", 2, vec_env_cls=BatchedStepVecEnv)
    stats = folder / "diskill-Reacher5LStep-v0" / step_based.VEC_NORMALIZE_FILE
    model = step_based.load_with_statistics(PPO, folder / "diskill-Reacher5LStep-v0.zip", stats, venv)
    normalizer, run_stats = model.get_vec_normalize_env(), VecNormalize.load(str(stats), venv)
    assert normalizer is not None and not normalizer.training and not normalizer.norm_reward
    np.testing.assert_array_equal(normalizer.obs_rms.mean, run_stats.obs_rms.mean)
    np.testing.assert_array_equal(normalizer.obs_rms.var, run_stats.obs_rms.var)
    assert normalizer.obs_rms.count > 0
    contexts = np.asarray(gym.make(REACHER).unwrapped.sample_contexts(4, np.random.default_rng(0)))
    once, again = (step_based.evaluate_step_based(model, contexts, venv) for _ in range(2))
    np.testing.assert_array_equal(once.returns, again.returns)  # evaluating does not update the statistics


def _args(tmp_path: Path, *extra: str) -> argparse.Namespace:
    return cli.parse_args(["--algos", "ppo", "--envs", REACHER, "--seeds", "1", "--out", str(tmp_path / "out"), *extra])


def test_specs_of_ppo(tmp_path):
    specs = cli.build_specs(_args(tmp_path, "--hyperparams-overrides", "ppo.n_envs=4"), lambda line: None)
    (spec,) = specs
    # the YAML's n_timesteps counts steps: the budget in episodes is that over the 200-step horizon
    assert spec.budget == 225_000_000 // 200 and spec.policy == "MlpPolicy"
    assert spec.vec_env == {"n_envs": 4, "normalize": True} and "n_envs" not in spec.hyperparams
    assert spec.hyperparams["n_steps"] == 1024
    hp = tmp_path / "hp"
    hp.mkdir()
    (hp / "ppo.yml").write_text(json.dumps({"diskill/Reacher5LStep-v0": {"n_steps": 64, "n_timesteps": 2000}}))
    (spec,) = cli.build_specs(_args(tmp_path, "--hyperparams-dir", str(hp)), lambda line: None)
    assert spec.budget == 10 and spec.vec_env == {} and spec.hyperparams == {"n_steps": 64}
    with pytest.raises(ValueError, match="step-based twin"):
        cli.build_specs(
            cli.parse_args(["--algos", "ppo", "--envs", "diskill/MiniGolf-v0", "--out", str(tmp_path)]), print
        )
