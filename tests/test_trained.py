"""The committed models under ``trained/`` load and still perform as their ``card.json`` says.

Each card records the run's final evaluation (500 contexts, the paper's protocol). Here the model is loaded with
its algorithm's ``load`` and evaluated again on fresh contexts. The success rate must lie within four binomial
standard errors, and the mean return within four standard errors of the difference, of the card's numbers. A change
to a task or a policy that alters what a committed model does fails here; the models are then re-exported
(``python -m sb3_diskill.evaluate --aggregate-only --finished-only --out results/<task> --export-trained trained``).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env

import sb3_diskill_envs  # noqa: F401  (registers the diskill/ envs)
from sb3_diskill.analysis.evaluation import EvalResult, evaluate_black_box
from sb3_diskill.common.batched_vec_env import BatchedStepVecEnv
from sb3_diskill.evaluate import step_based
from sb3_diskill.evaluate.export import env_name
from sb3_diskill.evaluate.specs import load_algo_class

REPO = Path(__file__).resolve().parents[1]
CARDS = sorted((REPO / "trained").glob("*/*/card.json"))
N_CONTEXTS = 300
CARD_CONTEXTS = 500  # evaluate's --n-eval-contexts default, with which the cards' numbers were measured


def test_trained_models_are_there():
    # 5LR: Di-SkilL, BBRL, LinDi-SkilL, PPO; MG and BPO: the first three; TT: Di-SkilL, BBRL
    assert len(CARDS) >= 12, CARDS


@pytest.mark.parametrize("card_path", CARDS, ids=lambda p: f"{p.parent.parent.name}/{p.parent.name}")
def test_trained_model_reproduces_its_card(card_path: Path):
    card = json.loads(card_path.read_text())
    if card["algo"] in step_based.STEP_BASED_ALGOS:
        result = _evaluate_step_based_card(card_path, card)
    else:
        model_file = card_path.parent / f"{env_name(card['env_id'])}.zip"
        model = load_algo_class(card["algo"]).load(model_file, device="cpu")
        result = evaluate_black_box(model, card["env_id"], n_contexts=N_CONTEXTS, rng=12345)
    p = card["final_success_rate"]
    success_se = np.sqrt(max(p * (1 - p), 0.01) * (1 / N_CONTEXTS + 1 / CARD_CONTEXTS))
    assert abs(result.success_rate - p) <= 4 * success_se, (result.success_rate, p)
    return_se = result.std_reward * np.sqrt(1 / N_CONTEXTS + 1 / CARD_CONTEXTS)
    assert abs(result.mean_reward - card["final_mean_return"]) <= 4 * return_se + 1e-6, (
        result.mean_reward,
        card["final_mean_return"],
    )


def _evaluate_step_based_card(card_path: Path, card: dict) -> EvalResult:
    """A PPO card: the model on its step-based twin, with the run's observation statistics, as evaluate measured it
    (contexts from the black-box task's p(c), the deterministic action)."""
    twin = step_based.step_twin(card["env_id"])
    name = env_name(twin)
    venv = make_vec_env(twin, step_based.eval_batch(N_CONTEXTS), vec_env_cls=BatchedStepVecEnv)
    stats = card_path.parent / name / step_based.VEC_NORMALIZE_FILE
    model = step_based.load_with_statistics(
        load_algo_class(card["algo"]), card_path.parent / f"{name}.zip", stats if stats.is_file() else None, venv
    )
    black_box = gym.make(card["env_id"]).unwrapped
    contexts = np.asarray(black_box.sample_contexts(N_CONTEXTS, np.random.default_rng(12345)), dtype=np.float64)
    try:
        return step_based.evaluate_step_based(model, contexts, venv)
    finally:
        venv.close()


@pytest.mark.parametrize("algo, env_id", [("diskill", "diskill/Reacher5L-v0"), ("ppo", "diskill/Reacher5LStep-v0")])
def test_a_trained_model_runs_with_enjoy(algo: str, env_id: str):
    """The commands RESULTS.md gives for the 5LR models (rl-zoo3's ``enjoy``, headless, a few steps); PPO's with the
    observation statistics of its run (rl-zoo3 reads ``config.yml`` and ``vecnormalize.pkl`` beside the model)."""
    result = subprocess.run(
        [sys.executable, "-m", "sb3_diskill.enjoy", "--algo", algo, "--env", env_id, "-f", "trained", "--exp-id", "1",
         "--no-render", "-n", "5"],
        capture_output=True, text=True, timeout=300, cwd=REPO,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    output = result.stdout + result.stderr
    assert f"{env_name(env_id)}_1" in output
    if algo == "ppo":
        assert "Loading running average" in output and "'norm_obs': True" in output, output[-3000:]
