"""Every algorithm and policy through SB3's model API: learn, predict, save/load, callbacks, bad input, determinism.

One test per behaviour, parametrised over :data:`tests.sizes.ALGORITHMS` (Di-SkilL, LinDi-SkilL, BBRL, SVSL), as
stable-baselines3's ``tests/test_save_load.py`` and ``tests/test_predict.py`` are over SB3's model list. Each case is
a tiny model on the 2-D bandit (one iteration: 20-24 episodes in milliseconds). What is particular to one algorithm
(the gating, SVSL's schedule, the trust regions) is in its own module: ``test_diskill.py``, ``test_svsl.py``.
"""

from __future__ import annotations

import io
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.utils import LinearSchedule

from sb3_diskill import BBRL, SVSL, DiSkilL
from sb3_diskill.svsl.policies import SVSLPolicy
from sb3_diskill_envs.tasks.bandit import MultimodalBanditEnv
from tests.sizes import (
    ALGORITHMS,
    BANDIT,
    REACHER,
    algorithm_class,
    assert_same_state,
    per_iteration,
    policy_state,
    tiny_model,
)

NAMES = list(ALGORITHMS)


@pytest.fixture(params=NAMES)
def name(request: pytest.FixtureRequest) -> str:
    """The key of one algorithm and policy of :data:`ALGORITHMS`."""
    return request.param


def contexts(num: int = 10, seed: int = 1) -> np.ndarray:
    """(num, 2) contexts inside the bandit's context Box [-1, 1]^2."""
    return np.random.default_rng(seed).uniform(-1, 1, size=(num, 2))


def optimizers(model) -> dict[str, th.optim.Optimizer]:
    """The policy's optimisers by attribute name (none for SVSL's closed-form updates)."""
    return {key: value for key, value in vars(model.policy).items() if isinstance(value, th.optim.Optimizer)}


class Counter(BaseCallback):
    """Counts SB3's callback events; ``on_step`` returns False from the ``stop_at``-th call on."""

    def __init__(self, stop_at: int | None = None) -> None:
        super().__init__()
        self.stop_at = stop_at
        self.events = {"training_start": 0, "rollout_start": 0, "step": 0, "rollout_end": 0, "training_end": 0}

    def _on_training_start(self) -> None:
        self.events["training_start"] += 1

    def _on_rollout_start(self) -> None:
        self.events["rollout_start"] += 1

    def _on_step(self) -> bool:
        self.events["step"] += 1
        return self.stop_at is None or self.n_calls < self.stop_at

    def _on_rollout_end(self) -> None:
        self.events["rollout_end"] += 1

    def _on_training_end(self) -> None:
        self.events["training_end"] += 1


# ------------------------------------------------------------------------------------------------------ learn
def test_learn_runs_whole_iterations(name):
    model = tiny_model(name)
    n = per_iteration(name)
    assert model.learn(2 * n) is model
    assert model.num_timesteps == 2 * n and len(model.ep_info_buffer) == 2 * n
    assert np.all(np.isfinite(model._last_returns))
    model.learn(n + 1, reset_num_timesteps=False)  # one episode more than an iteration: a second whole one
    assert model.num_timesteps == 4 * n
    model.learn(n)  # reset_num_timesteps=True counts anew
    assert model.num_timesteps == n


def test_a_budget_below_one_iteration_runs_one_and_warns(name):
    model = tiny_model(name)
    n = per_iteration(name)
    with pytest.warns(UserWarning, match=rf"asked for 5 episodes, one iteration is {n}"):
        model.learn(5)
    assert model.num_timesteps == n
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model.learn(2 * n)  # a budget of whole iterations: no warning


@pytest.mark.parametrize("threads", [1, 2, None])
def test_learn_uses_its_torch_threads_and_restores_the_callers(threads):
    class ThreadProbe(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.seen: set[int] = set()

        def _on_step(self) -> bool:
            self.seen.add(th.get_num_threads())
            return True

    model = tiny_model("diskill", torch_threads=threads)
    previous = th.get_num_threads()
    caller = 3 if previous != 3 else 4
    th.set_num_threads(caller)
    try:
        probe = ThreadProbe()
        model.learn(per_iteration("diskill"), callback=probe)
        assert probe.seen == {caller if threads is None else threads}
        assert th.get_num_threads() == caller  # the process's setting is back
    finally:
        th.set_num_threads(previous)


# ---------------------------------------------------------------------------------------------------- predict
@pytest.mark.parametrize("deterministic", [True, False])
def test_predict_shapes(name, deterministic):
    model = tiny_model(name)
    dtheta = model.action_space.shape[0]
    single, state = model.predict(contexts(1)[0], deterministic=deterministic)
    assert single.shape == (dtheta,) and state is None and np.all(np.isfinite(single))
    batch, state = model.predict(contexts(7), deterministic=deterministic)
    assert batch.shape == (7, dtheta) and state is None and np.all(np.isfinite(batch))
    obs, _ = gym.make(BANDIT).reset(seed=0)  # the env's own observation
    assert model.predict(obs, deterministic=deterministic)[0].shape == model.action_space.shape


def test_predict_deterministic_is_the_mean_and_stochastic_samples(name):
    model = tiny_model(name)
    model.learn(per_iteration(name))
    batch = contexts(5)
    mean, _ = model.predict(batch, deterministic=True)
    np.testing.assert_array_equal(model.predict(batch, deterministic=True)[0], mean)
    np.testing.assert_array_equal(model.predict(batch[:1], deterministic=True)[0], mean[:1])  # no batch dependence
    np.testing.assert_array_equal(model.predict(batch[0], deterministic=True)[0], mean[0])
    samples, _ = model.predict(np.repeat(batch[:1], 500, axis=0), deterministic=False)  # (500, dtheta)
    assert samples.std(axis=0).min() > 1e-3
    assert not np.array_equal(samples[0], samples[1])


# -------------------------------------------------------------------------------------------------- save/load
@pytest.mark.parametrize("safe", [False, True], ids=["load", "safe_load"])
def test_save_load_round_trip(name, safe, tmp_path):
    model = tiny_model(name)
    model.learn(2 * per_iteration(name))
    path = tmp_path / "model.zip"
    model.save(path)
    loaded = type(model).load(path, safe=safe)  # without an env, as evaluate's resume loads (see the next test)
    assert type(loaded) is type(model) and type(loaded.policy) is type(model.policy)
    assert loaded.policy_class is model.policy_class
    assert loaded.observation_space == model.observation_space and loaded.action_space == model.action_space
    assert loaded.num_timesteps == model.num_timesteps
    assert list(loaded.ep_info_buffer) == list(model.ep_info_buffer)
    assert loaded._rng.bit_generator.state == model._rng.bit_generator.state
    assert_same_state(policy_state(loaded), policy_state(model))
    assert optimizers(loaded).keys() == optimizers(model).keys()
    for key, optimizer in optimizers(model).items():
        saved, restored = optimizer.state_dict()["state"], optimizers(loaded)[key].state_dict()["state"]
        assert saved.keys() == restored.keys() and len(saved) > 0, key
        for index in saved:
            th.testing.assert_close(restored[index]["exp_avg"], saved[index]["exp_avg"], rtol=0, atol=0)
    batch = contexts()
    np.testing.assert_array_equal(
        loaded.predict(batch, deterministic=True)[0], model.predict(batch, deterministic=True)[0]
    )
    # training goes on as it would have: the whole training state was saved (torch's global RNG aside)
    loaded.set_env(model.get_env())
    for run in (model, loaded):
        th.manual_seed(7)
        run.learn(per_iteration(name), reset_num_timesteps=False)
    assert loaded.num_timesteps == model.num_timesteps == 3 * per_iteration(name)
    assert_same_state(policy_state(loaded), policy_state(model))


def test_load_with_an_env_keeps_the_generator_and_continues_the_run(name, tmp_path):
    """Loading with an env draws nothing (Di-SkilL's reference contexts come from the file), so training goes on
    as the uninterrupted run does."""
    model = tiny_model(name)
    model.learn(per_iteration(name))
    model.save(tmp_path / "model.zip")
    loaded = type(model).load(tmp_path / "model.zip", env=gym.make(BANDIT))
    assert loaded._rng.bit_generator.state == model._rng.bit_generator.state
    for m in (model, loaded):
        th.manual_seed(7)  # torch's global generator is not the model's to save
        m.learn(per_iteration(name), reset_num_timesteps=False)
    assert_same_state(policy_state(loaded), policy_state(model))


def test_load_without_env_predicts_and_a_file_object_loads(name, tmp_path):
    model = tiny_model(name)
    model.learn(per_iteration(name))
    batch = contexts()
    expected, _ = model.predict(batch, deterministic=True)
    model.save(tmp_path / "model")  # SB3's rule: .zip added
    no_env = algorithm_class(name).load(tmp_path / "model.zip")
    assert no_env.get_env() is None
    np.testing.assert_array_equal(no_env.predict(batch, deterministic=True)[0], expected)
    buffer = io.BytesIO()
    model.save(buffer)
    buffer.seek(0)
    np.testing.assert_array_equal(algorithm_class(name).load(buffer).predict(batch, deterministic=True)[0], expected)
    with open(tmp_path / "model.zip", "rb") as file:  # a file object is rewound for SB3's own reading
        assert isinstance(algorithm_class(name).load(file), algorithm_class(name))


@pytest.mark.parametrize(("saved_by", "loaded_by"), [(BBRL, DiSkilL), (DiSkilL, SVSL), (SVSL, BBRL)])
def test_load_names_the_class_that_saved_the_file(saved_by, loaded_by, tmp_path):
    name = {DiSkilL: "diskill", BBRL: "bbrl", SVSL: "svsl"}[saved_by]
    tiny_model(name).save(tmp_path / "model.zip")
    with pytest.raises(TypeError, match=rf"saved by {saved_by.__name__} .*{saved_by.__name__}\.load"):
        loaded_by.load(tmp_path / "model.zip")


def test_safe_load_rebuilds_a_learning_rate_schedule(tmp_path):
    model = tiny_model("diskill")
    model.learning_rate = LinearSchedule(3e-4, 0.0, 1.0)  # a schedule with a plain description
    model.save(tmp_path / "model.zip")
    loaded = DiSkilL.load(tmp_path / "model.zip", safe=True)
    assert loaded.learning_rate(0.5) == pytest.approx(model.learning_rate(0.5))


# -------------------------------------------------------------------------------------------------- callbacks
def test_callback_events(name):
    n = per_iteration(name)
    counter = Counter()
    tiny_model(name).learn(2 * n, callback=counter)
    assert counter.events == {"training_start": 1, "rollout_start": 2, "step": 2 * n, "rollout_end": 2,
                              "training_end": 1}  # fmt: skip
    assert counter.locals["returns"].shape == (n,)  # update_locals: the iteration's returns


def test_a_callback_returning_false_stops_learn_after_the_iteration(name):
    n = per_iteration(name)
    model = tiny_model(name)
    counter = Counter(stop_at=3)
    model.learn(5 * n, callback=counter)
    assert model.num_timesteps == n  # the iteration's episodes are counted, no further iteration runs
    assert counter.events["rollout_end"] == 1 and counter.events["training_end"] == 1
    model.learn(5 * n, callback=lambda _locals, _globals: False)  # a function callback, as in SB3
    assert model.num_timesteps == n


# -------------------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("observation", "error", "message"),
    [
        (np.zeros(3), ValueError, r"observation \(the contexts\) must have shape \(2,\) or \(M, 2\)"),
        (np.zeros((2, 3)), ValueError, r"observation \(the contexts\) must have shape"),
        (np.zeros((2, 2, 2)), ValueError, r"observation \(the contexts\) must have shape"),
        (np.array([np.nan, 0.0]), ValueError, "observation must be finite"),
        (np.array([[0.0, 0.0], [np.inf, 0.0]]), ValueError, "observation must be finite"),
        (np.array([1.5, 0.0]), ValueError, "observation must lie in the Box"),
        (np.array([1e300, -1e300]), ValueError, "observation must lie in the Box"),
        (np.array(["0.1", "0.2"]), TypeError, "observation must hold real numbers"),
        (["0.1", "0.2"], TypeError, "observation must hold real numbers"),
        (np.array([0.1 + 1j, 0.2]), TypeError, "observation must hold real numbers"),
    ],
    ids=["short", "wide", "3d", "nan", "inf", "outside", "huge", "strings", "list_of_strings", "complex"],
)
def test_predict_refuses_bad_observations(name, observation, error, message):
    model = tiny_model(name)
    for deterministic in (True, False):
        with pytest.raises(error, match=message):
            model.predict(observation, deterministic=deterministic)


def test_extrapolate_answers_outside_the_context_set_and_keeps_the_other_checks(name):
    model = tiny_model(name)
    params, _ = model.predict(np.array([1.5, 0.0]), deterministic=True, extrapolate=True)  # the documented opt-out
    assert params.shape == model.action_space.shape and np.all(np.isfinite(params))
    with pytest.raises(ValueError, match="observation must be finite"):
        model.predict(np.array([np.nan, 0.0]), extrapolate=True)
    with pytest.raises(TypeError, match="observation must hold real numbers"):
        model.predict(np.array(["0.1", "0.2"]), extrapolate=True)
    with pytest.raises(TypeError, match="observation must hold real numbers"):
        model.policy.predict(np.array(["0.1", "0.2"]))  # the policy's own predict too
    if name in ("diskill", "lindiskill"):  # the mixture's gating overflows: said so, not torch's multinomial error
        with pytest.raises(ValueError, match="gating"):
            model.predict(np.array([1e300, -1e300]), deterministic=False, extrapolate=True)


def test_predict_refuses_what_the_env_refuses(tmp_path):
    """The reacher's contexts are a disk inside the context Box: predict checks the env's set, not the Box."""
    model = tiny_model("diskill", env=REACHER, samples_per_expert=4)
    goal = np.array([0.45, 0.45])  # inside the context Box [-0.5, 0.5]^2, outside the reacher's disk
    with pytest.raises(ValueError, match=r"observation must lie in the disk of radius 0.5"):
        model.predict(goal)
    with pytest.raises(ValueError, match="must lie in the disk"):
        model.env.env_method("execute", goal[None], model.predict(goal, extrapolate=True)[0][None])  # as the env
    # without an env (a model loaded with env=None) the context Box is the set
    model.save(tmp_path / "model.zip")
    loaded = DiSkilL.load(tmp_path / "model.zip", env=None)
    assert loaded.predict(goal)[0].shape == model.action_space.shape
    with pytest.raises(ValueError, match=r"observation must lie in the context Box"):
        loaded.predict(np.array([0.6, 0.0]))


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


def test_learn_refuses_bad_arguments_by_name(name):
    model = tiny_model(name)
    for kwargs, error, argument in BAD_LEARN_ARGUMENTS:
        with pytest.raises(error, match=f"^{argument}|{argument} must"):
            model.learn(**kwargs)
    assert model.num_timesteps == 0
    n = per_iteration(name)
    model.learn(np.int64(n), log_interval=None, callback=lambda _locals, _globals: True)  # numpy integers are fine
    assert model.num_timesteps == n
    model.learn(0, reset_num_timesteps=False)  # 0 runs no iteration (a resumed run whose budget is spent)
    assert model.num_timesteps == n


class _BanditWithoutSuccess(MultimodalBanditEnv):
    """A custom task whose execute leaves out the required ``success``."""

    def _execute(self, contexts: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        returns, infos = super()._execute(contexts, params)
        del infos["success"]
        return returns, infos


def test_execute_without_a_required_info_key_names_the_env_and_the_keys(name):
    model = tiny_model(name, env=_BanditWithoutSuccess())
    with pytest.raises(ValueError, match=r"_BanditWithoutSuccess.*without the keys \['success'\]") as error:
        model.learn(1)
    assert "['success', 'executed']" in str(error.value) and "shape (B,)" in str(error.value)
    assert model.num_timesteps == 0  # refused before anything was counted


@pytest.mark.parametrize("cls", [DiSkilL, BBRL, SVSL])
def test_constructor_refuses_envs_policies_and_threads_it_cannot_use(cls):
    with pytest.raises(TypeError, match=r"needs a black-box env .*Pendulum-v1.*diskill/Reacher5L-v0"):
        cls("MPPolicy", "Pendulum-v1")
    with pytest.raises(TypeError, match=r"Step-v0 envs are for PPO"):
        cls("MPPolicy", "diskill/Reacher5LStep-v0")
    with pytest.raises(ValueError, match=r"no policy 'MlpPolicy'; valid aliases: 'MPPolicy'"):
        cls("MlpPolicy", BANDIT)
    if cls is not SVSL:  # a policy class of another family, passed as a class (SB3 takes classes as well as aliases)
        with pytest.raises(TypeError, match=rf"{cls.__name__} needs a policy of Gaussian experts .*SVSLPolicy"):
            cls(SVSLPolicy, BANDIT)
    assert cls("MPPolicy", BANDIT).torch_threads == 1  # one thread by default: the networks are tiny
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="torch_threads"):
            cls("MPPolicy", BANDIT, torch_threads=bad)


# ------------------------------------------------------------------------------------------------ determinism
def test_same_seed_same_parameters_other_seed_other_parameters(name):
    def trained(seed: int) -> dict[str, th.Tensor]:
        model = tiny_model(name, seed=seed)
        model.learn(2 * per_iteration(name))
        return policy_state(model)

    first = trained(3)
    assert_same_state(trained(3), first)
    other = trained(4)
    assert any(not th.equal(other[key], first[key]) for key in first)
