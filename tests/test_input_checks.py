"""Bad user input fails early with an error that names the argument (issue 36, items 5 and 8).

Item 5: an env whose ``execute`` leaves out a required info key is refused where ``execute`` returns, naming the env
and the keys. Item 8: ``predict`` refuses what the env refuses (a-c), ``learn`` checks its arguments (d), and the
step-based tasks' ``reset`` refuses numeric strings and complex contexts (e).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from sb3_diskill import BBRL, SVSL, DiSkilL
from sb3_diskill_envs import STEP_BASED_IDS
from sb3_diskill_envs.tasks.bandit import MultimodalBanditEnv
from tests.sizes import TINY, TINY_BBRL

BANDIT = "diskill/MultimodalBandit-v0"

#: one small model per predict path: DiSkilL's and LinDi-SkilL's mixture, BBRL's single expert, SVSL's own policy
MAKERS = {
    "diskill": lambda env: DiSkilL("MPPolicy", env, seed=0, **TINY),
    "lindiskill": lambda env: DiSkilL("LinearMPPolicy", env, seed=0, **{**TINY, "expert_hidden_sizes": []}),
    "bbrl": lambda env: BBRL("MPPolicy", env, seed=0, **TINY_BBRL),
    "svsl": lambda env: SVSL("MPPolicy", env, seed=0, samples_per_component=20),
}


class _BanditWithoutSuccess(MultimodalBanditEnv):
    """A custom task whose execute leaves out the required ``success``."""

    def _execute(self, contexts: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        returns, infos = super()._execute(contexts, params)
        del infos["success"]
        return returns, infos


# ------------------------------------------------------------------------------------------------- item 5
@pytest.mark.parametrize("algo", MAKERS)
def test_execute_without_a_required_info_key_names_the_env_and_the_keys(algo):
    model = MAKERS[algo](_BanditWithoutSuccess())
    with pytest.raises(ValueError, match=r"_BanditWithoutSuccess.*without the keys \['success'\]") as error:
        model.learn(1)
    assert "['success', 'executed']" in str(error.value) and "shape (B,)" in str(error.value)
    assert model.num_timesteps == 0  # refused before anything was counted


# ------------------------------------------------------------------------------------------------- item 8
def test_a_predict_outside_the_envs_context_set_is_refused_unless_extrapolating(tmp_path):
    model = DiSkilL("MPPolicy", "diskill/Reacher5L-v0", seed=0, **{**TINY, "samples_per_expert": 4})
    goal = np.array([0.45, 0.45])  # inside the context Box [-0.5, 0.5]^2, outside the reacher's disk
    with pytest.raises(ValueError, match=r"observation must lie in the disk of radius 0.5"):
        model.predict(goal)
    with pytest.raises(ValueError, match="must lie in the disk"):
        model.env.env_method("execute", goal[None], model.predict(goal, extrapolate=True)[0][None])  # as the env
    params, _ = model.predict(goal, deterministic=True, extrapolate=True)  # the documented opt-out
    assert params.shape == model.action_space.shape and np.all(np.isfinite(params))
    with pytest.raises(ValueError, match="observation must be finite"):
        model.predict(np.array([np.nan, 0.0]), extrapolate=True)  # the opt-out keeps the other checks
    # without an env (a model loaded with env=None) the context Box is the set
    bandit = MAKERS["bbrl"](BANDIT)
    bandit.save(tmp_path / "bbrl.zip")
    loaded = BBRL.load(tmp_path / "bbrl.zip", env=None)
    with pytest.raises(ValueError, match=r"observation must lie in the context Box"):
        loaded.predict(np.array([1.5, 0.0]))


@pytest.mark.parametrize("algo", MAKERS)
@pytest.mark.parametrize("observation", [np.array(["0.1", "0.2"]), np.array([0.1 + 1j, 0.2]), ["0.1", "0.2"]])
def test_predict_refuses_numeric_strings_and_complex_contexts(algo, observation):
    model = MAKERS[algo](BANDIT)
    for extrapolate in (False, True):
        with pytest.raises(TypeError, match="observation must hold real numbers"):
            model.predict(observation, extrapolate=extrapolate)
    with pytest.raises(TypeError, match="observation must hold real numbers"):
        model.policy.predict(observation)  # the policy's own predict too


@pytest.mark.parametrize("algo", MAKERS)
def test_predict_of_huge_contexts_gives_the_context_set_error(algo):
    model = MAKERS[algo](BANDIT)
    for deterministic in (False, True):
        with pytest.raises(ValueError, match=r"observation must lie in the Box"):
            model.predict(np.array([1e300, -1e300]), deterministic=deterministic)
    if algo in ("diskill", "lindiskill"):  # the mixture's gating overflows: said so, not torch's multinomial error
        with pytest.raises(ValueError, match="gating"):
            model.predict(np.array([1e300, -1e300]), deterministic=False, extrapolate=True)


#: learn's arguments as a user may get them wrong: (kwargs, error, the argument named in the message)
BAD_LEARN_ARGUMENTS = [
    ({"total_timesteps": "10"}, ValueError, "total_timesteps"),
    ({"total_timesteps": None}, ValueError, "total_timesteps"),
    ({"total_timesteps": True}, ValueError, "total_timesteps"),
    ({"total_timesteps": 24.0}, ValueError, "total_timesteps"),
    ({"total_timesteps": -1}, ValueError, "total_timesteps"),
    ({"total_timesteps": 24, "log_interval": "1"}, ValueError, "log_interval"),
    ({"total_timesteps": 24, "log_interval": 0}, ValueError, "log_interval"),
    ({"total_timesteps": 24, "callback": 5}, TypeError, "callback"),
    ({"total_timesteps": 24, "callback": [lambda _locals, _globals: True]}, TypeError, "callback"),
    ({"total_timesteps": 24, "tb_log_name": 5}, TypeError, "tb_log_name"),
]


def test_learn_refuses_bad_arguments_by_name():
    model = MAKERS["diskill"](BANDIT)
    for kwargs, error, name in BAD_LEARN_ARGUMENTS:
        with pytest.raises(error, match=f"^{name}|{name} must"):
            model.learn(**kwargs)
    assert model.num_timesteps == 0
    model.learn(np.int64(24), log_interval=None, callback=lambda _locals, _globals: True)  # numpy integers are fine
    assert model.num_timesteps == 24
    model.learn(0, reset_num_timesteps=False)  # 0 runs no iteration (a resumed run whose budget is spent)
    assert model.num_timesteps == 24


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
