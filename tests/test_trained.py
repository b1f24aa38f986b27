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

import numpy as np
import pytest

from sb3_diskill.common.evaluation import evaluate_black_box
from sb3_diskill.evaluate.export import env_name
from sb3_diskill.evaluate.specs import load_algo_class

REPO = Path(__file__).resolve().parents[1]
CARDS = sorted((REPO / "trained").glob("*/*/card.json"))
N_CONTEXTS = 300
CARD_CONTEXTS = 500  # evaluate's --n-eval-contexts default, with which the cards' numbers were measured


def test_trained_models_are_there():
    assert len(CARDS) >= 8, CARDS  # 5LR and MG: Di-SkilL, BBRL, LinDi-SkilL; TT: Di-SkilL, BBRL


@pytest.mark.parametrize("card_path", CARDS, ids=lambda p: f"{p.parent.parent.name}/{p.parent.name}")
def test_trained_model_reproduces_its_card(card_path: Path):
    card = json.loads(card_path.read_text())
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


def test_a_trained_model_runs_with_enjoy():
    """The command RESULTS.md gives for the 5LR model (rl-zoo3's ``enjoy``, headless, a few episodes)."""
    result = subprocess.run(
        [sys.executable, "-m", "sb3_diskill.enjoy", "--algo", "diskill", "--env", "diskill/Reacher5L-v0", "-f",
         "trained", "--exp-id", "1", "--no-render", "-n", "5"],
        capture_output=True, text=True, timeout=300, cwd=REPO,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert "diskill-Reacher5L-v0_1" in result.stdout + result.stderr
