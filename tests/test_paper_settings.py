"""The paper's settings from Python: ``from_paper`` builds a model with a task's YAML entry, and a model built
directly warns (once per calling line) when its class defaults differ from that entry; models whose settings are
chosen on purpose (``from_paper``, rl-zoo3's ``ExperimentManager``) do not."""

from __future__ import annotations

import argparse
import warnings

import gymnasium as gym
import pytest

from sb3_diskill import BBRL, SVSL, DiSkilL, zoo
from sb3_diskill.common.paper_settings import PaperSettingsWarning, chosen_settings, load_hyperparams, settings_chosen
from tests.sizes import TINY

TT = "diskill/TableTennis-v0"
BANDIT = "diskill/MultimodalBandit-v0"


def _paper_warnings(build) -> list[str]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        build()
    return [str(w.message) for w in caught if issubclass(w.category, PaperSettingsWarning)]


def test_from_paper_gives_the_entry():
    entry = load_hyperparams("diskill")[TT]
    model = DiSkilL.from_paper(TT, seed=0)
    assert model.num_experts == entry["num_experts"]
    assert model.samples_per_expert == entry["samples_per_expert"]
    assert model.beta == entry["beta"]
    assert model.expert_hidden_sizes == entry["expert_hidden_sizes"]
    assert type(model.policy).__name__ == entry["policy"]
    assert model.paper_n_timesteps == entry["n_timesteps"]
    assert DiSkilL("MPPolicy", BANDIT, **TINY).paper_n_timesteps is None  # only from_paper knows the budget


def test_from_paper_overrides_win_and_learn_runs_the_budget():
    entry = load_hyperparams("diskill")[BANDIT]
    sizes = {key: value for key, value in TINY.items() if key != "num_experts"}
    model = DiSkilL.from_paper(BANDIT, num_experts=2, seed=0, **sizes)
    assert model.num_experts == 2 and model.samples_per_expert == TINY["samples_per_expert"]
    assert model.alpha == entry["alpha"] and model.beta == entry["beta"]  # not overridden: the entry's
    model.learn(2 * 2 * TINY["samples_per_expert"])  # two iterations
    assert model.num_timesteps == 2 * 2 * TINY["samples_per_expert"]


def test_from_paper_other_algorithms_and_env_objects():
    lin = load_hyperparams("lindiskill")[BANDIT]
    model = DiSkilL.from_paper(gym.make(BANDIT), policy="LinearMPPolicy")  # the env's id selects the entry
    assert type(model.policy).__name__ == "LinearMPPolicy" and model.num_experts == lin["num_experts"]
    assert BBRL.from_paper(BANDIT).samples_per_iteration == load_hyperparams("bbrl")[BANDIT]["samples_per_iteration"]
    assert SVSL.from_paper(BANDIT).max_components == load_hyperparams("svsl")[BANDIT]["max_components"]


def test_from_paper_without_an_entry_names_the_ids():
    with pytest.raises(ValueError, match="lindiskill.yml has no entry for 'diskill/TableTennis-v0'") as error:
        DiSkilL.from_paper(TT, policy="LinearMPPolicy")  # the tables list no LinDi-SkilL on TT
    assert "diskill/Reacher5L-v0" in str(error.value)
    with pytest.raises(ValueError, match="Pendulum-v1"):
        DiSkilL.from_paper("Pendulum-v1")


def test_design_card_call_warns_with_the_differing_settings():
    entry = load_hyperparams("diskill")[TT]
    messages = _paper_warnings(lambda: DiSkilL("MPPolicy", TT))
    assert len(messages) == 1
    message = messages[0]
    assert f"num_experts 10 (paper {entry['num_experts']})" in message
    assert f"DiSkilL.from_paper({TT!r}" in message
    assert "samples_per_expert" not in message  # the default, 50, is the entry's


def test_no_warning_from_from_paper_or_matching_or_chosen_settings():
    assert _paper_warnings(lambda: DiSkilL.from_paper(TT)) == []
    entry = {k: v for k, v in load_hyperparams("diskill")[TT].items() if k not in ("n_timesteps", "policy")}
    assert _paper_warnings(lambda: DiSkilL("MPPolicy", TT, **entry)) == []  # rl-zoo3's train passes these
    # settings that differ from the class defaults are the caller's choice, not a default that went unnoticed
    assert _paper_warnings(lambda: DiSkilL("MPPolicy", TT, num_experts=3, beta=1.0)) == []
    assert _paper_warnings(lambda: DiSkilL("MPPolicy", BANDIT, **TINY)) == []


def test_no_warning_without_a_registered_id():
    env = gym.make(BANDIT).unwrapped  # no spec: nothing to compare with
    env.spec = None
    assert _paper_warnings(lambda: DiSkilL("MPPolicy", env, num_experts=4)) == []


def test_chosen_settings_silences_the_warning_inside_its_block_only():
    with chosen_settings():
        assert settings_chosen()
        assert _paper_warnings(lambda: DiSkilL("MPPolicy", BANDIT)) == []
    assert not settings_chosen()
    assert len(_paper_warnings(lambda: DiSkilL("MPPolicy", BANDIT))) == 1  # 10 experts, the entry's 4


def _built_by_rl_zoo3(tmp_path, **hyperparams) -> DiSkilL:
    """A model built as ``python -m sb3_diskill.train`` builds it (rl-zoo3's ExperimentManager, our YAML)."""
    from rl_zoo3.exp_manager import ExperimentManager

    zoo.register_algorithms()
    manager = ExperimentManager(
        argparse.Namespace(),
        "diskill",
        BANDIT,
        str(tmp_path),
        eval_freq=-1,
        hyperparams=hyperparams,
        seed=0,
        verbose=0,
        device="cpu",
        config=str(zoo.hyperparams_path("diskill")),
    )
    model, _ = manager.setup_experiment()
    return model


def test_models_built_by_rl_zoo3_do_not_warn(tmp_path):
    chosen = {"num_experts": 10}  # -params num_experts:10: the class default, not the entry's 4, chosen on purpose
    assert _paper_warnings(lambda: DiSkilL("MPPolicy", BANDIT, **chosen))  # built directly, the same value warns
    models = []
    assert _paper_warnings(lambda: models.append(_built_by_rl_zoo3(tmp_path, **chosen))) == []
    assert models[0].num_experts == 10 and not settings_chosen()
