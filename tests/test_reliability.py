"""Reliability: transactional updates, interrupted learning, atomic saves, safe loading of crafted files, contained
writes. (The safe-load round trip of every algorithm is in test_algorithms.py.)"""

from __future__ import annotations

import base64
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
import warnings
import zipfile
from pathlib import Path

import cloudpickle
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import KVWriter, Logger

from sb3_diskill import BBRL, SVSL, DiSkilL
from sb3_diskill.common.loading import safe_custom_objects
from sb3_diskill.evaluate.paths import resolve_inside
from sb3_diskill.evaluate.policy_kwargs import eval_policy_kwargs
from sb3_diskill.moe.updates import NonFiniteUpdateError, StateSnapshot, transaction
from sb3_diskill.saving.atomic import atomic_write_text
from sb3_diskill.saving.codec import SPEC_KEY
from tests.sizes import TINY

BANDIT = "diskill/MultimodalBandit-v0"
PER_ITERATION = 24  # 3 experts x 8 samples


def tiny_diskill(seed: int = 0, **kwargs) -> DiSkilL:
    return DiSkilL("MPPolicy", BANDIT, seed=seed, **{**TINY, **kwargs})


def tiny_svsl(seed: int = 0, **kwargs) -> SVSL:
    return SVSL("MPPolicy", BANDIT, seed=seed, samples_per_component=16, **kwargs)


class Records(KVWriter):
    """Keeps every dumped key/value dict."""

    def __init__(self) -> None:
        self.rows: list[dict] = []

    def write(self, key_values, key_excluded, step=0) -> None:
        self.rows.append(dict(key_values))


def recording_logger(model) -> Records:
    records = Records()
    model.set_logger(Logger(folder=None, output_formats=[records]))
    return records


def corrupt_returns(model, value: float, call: int, index: int = 0) -> None:
    """Make the ``call``-th execute of the model's env (1-based) return ``value`` for episode ``index``."""
    env = model.env.envs[0].unwrapped
    execute, calls = env.execute, [0]

    def patched(contexts, params):
        returns, infos = execute(contexts, params)
        calls[0] += 1
        if calls[0] == call:
            returns = np.array(returns, dtype=np.float64)
            returns[index] = value
        return returns, infos

    env.execute = patched


def state_of(model) -> dict[str, th.Tensor]:
    return {k: v.detach().clone() for k, v in model.policy.state_dict().items()}


def all_finite(model) -> bool:
    return all(bool(th.isfinite(v).all()) for v in model.policy.state_dict().values() if v.is_floating_point())


def assert_same_state(a: dict[str, th.Tensor], b: dict[str, th.Tensor]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert th.equal(a[key], b[key]), key


# ------------------------------------------------------------------------------------------------ 1. transactions
def test_transaction_restores_networks_and_optimizer_after_a_non_finite_gradient():
    net = th.nn.Linear(3, 2)
    optimizer = th.optim.Adam(net.parameters(), lr=0.1)
    for _ in range(2):  # a non-empty Adam state
        optimizer.zero_grad()
        net(th.ones(4, 3)).sum().backward()
        optimizer.step()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    adam_before = {k: v.clone() for k, v in optimizer.state[net.weight].items()}
    skips = []
    with transaction("test", lambda name, reason: skips.append((name, reason)), [net], [optimizer]) as update:
        for _ in range(3):
            optimizer.zero_grad()
            (net(th.ones(4, 3)).sum() * float("inf")).backward()  # inf gradients: Adam turns them into NaN
            optimizer.step()
        update.stats = {"loss": 1.0}
    assert update.skipped and update.stats == {} and skips[0][0] == "test"
    assert "non-finite" in skips[0][1]
    for key, value in net.state_dict().items():
        assert th.equal(value, before[key])
    for key, value in optimizer.state[net.weight].items():
        assert th.equal(value, adam_before[key])
    # a finite update afterwards is kept, and the optimiser still updates the same parameters
    with transaction("test", lambda *a: skips.append(a), [net], [optimizer]) as update:
        optimizer.zero_grad()
        net(th.ones(4, 3)).sum().backward()
        optimizer.step()
    assert not update.skipped and len(skips) == 1
    assert not th.equal(net.weight, before["weight"])


def test_transaction_undoes_and_reraises_other_errors_and_skips_raised_non_finite():
    net = th.nn.Linear(2, 1)
    before = net.weight.detach().clone()
    with pytest.raises(KeyboardInterrupt), transaction("t", lambda *a: None, [net]):
        with th.no_grad():
            net.weight.add_(1.0)
        raise KeyboardInterrupt
    assert th.equal(net.weight, before)
    skips = []
    with transaction("t", lambda *a: skips.append(a), [net]) as update:
        with th.no_grad():
            net.weight.add_(1.0)
        raise NonFiniteUpdateError("loss is NaN")
    assert update.skipped and skips == [("t", "loss is NaN")] and th.equal(net.weight, before)
    holder = type("Holder", (), {})()
    holder.history = th.zeros(2)
    snapshot = StateSnapshot(attributes=[(holder, "history")])
    holder.history = th.ones(2)
    snapshot.restore()
    assert th.equal(holder.history, th.zeros(2))


def test_huge_return_leaves_diskill_finite_logs_skip_and_warns_once():
    model = tiny_diskill()
    records = recording_logger(model)
    corrupt_returns(model, 1e39, call=2)  # finite in float64, inf in the float32 context update
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.learn(3 * PER_ITERATION)
    skips = [w for w in caught if issubclass(w.category, RuntimeWarning) and "skipped" in str(w.message)]
    assert len(skips) == 1 and "context_update" in str(skips[0].message)
    assert all_finite(model)
    assert model._skipped_updates >= 1
    assert [row["train/skipped_updates"] for row in records.rows][0] == 0
    assert records.rows[-1]["train/skipped_updates"] == model._skipped_updates
    model.learn(2 * PER_ITERATION, reset_num_timesteps=False)  # was: "invalid multinomial distribution"
    assert all_finite(model) and model.num_timesteps == 5 * PER_ITERATION


def test_overflowing_critic_loss_is_skipped_in_bbrl():
    model = BBRL("MPPolicy", BANDIT, seed=0, samples_per_iteration=16, expert_epochs=3, critic_epochs=3)
    corrupt_returns(model, -1e200, call=1)  # squared error 1e400: inf in float64
    critic_before = {k: v.clone() for k, v in model.policy.critics.state_dict().items()}
    with pytest.warns(RuntimeWarning, match="critic_update"):
        model.learn(16)
    assert model._skipped_updates == 1 and all_finite(model)
    for key, value in model.policy.critics.state_dict().items():
        assert th.equal(value, critic_before[key])
    assert len(model.policy.critic_optimizer.state) == 0  # Adam's state as before the update: empty
    model.learn(32, reset_num_timesteps=False)
    assert all_finite(model)


def test_non_finite_returns_are_refused_with_a_clear_error():
    for model in (tiny_svsl(), tiny_diskill()):
        corrupt_returns(model, float("nan"), call=1)
        before = state_of(model)
        with pytest.raises(ValueError, match="returns"):
            model.learn(64)
        assert model.num_timesteps == 0
        assert_same_state(state_of(model), before)


def test_huge_return_leaves_svsl_finite():
    model = tiny_svsl()
    corrupt_returns(model, 1e39, call=2)
    with pytest.warns(RuntimeWarning, match="skipped"):
        model.learn(4 * 16)
    assert model._skipped_updates >= 1 and all_finite(model)
    model.learn(32, reset_num_timesteps=False)
    assert all_finite(model)


# ----------------------------------------------------------------------------------------- 6. interrupted learning
class RaiseAt(BaseCallback):
    """Raise ``error`` at the ``at``-th ``on_step`` call."""

    def __init__(self, at: int, error: BaseException) -> None:
        super().__init__()
        self.at, self.error = at, error

    def _on_step(self) -> bool:
        if self.n_calls == self.at:
            raise self.error
        return True


@pytest.mark.parametrize("error", [KeyboardInterrupt(), RuntimeError("callback failed")])
def test_interrupted_iteration_counts_nothing_and_changes_nothing(error):
    model = tiny_diskill()
    model.learn(PER_ITERATION)
    after_first = state_of(model)
    optimizer_state = json.dumps({k: str(v) for k, v in model.policy.context_optimizer.state_dict().items()})
    with pytest.raises(type(error)):
        model.learn(3 * PER_ITERATION, callback=RaiseAt(5, error), reset_num_timesteps=False)
    assert model.num_timesteps == PER_ITERATION  # not 24 + 5 (or 48: the aborted iteration's episodes)
    assert len(model.ep_info_buffer) == PER_ITERATION
    assert_same_state(state_of(model), after_first)
    assert json.dumps({k: str(v) for k, v in model.policy.context_optimizer.state_dict().items()}) == optimizer_state
    model.learn(PER_ITERATION, reset_num_timesteps=False)
    assert model.num_timesteps == 2 * PER_ITERATION


def test_interrupted_execute_counts_nothing():
    model = tiny_diskill()
    env = model.env.envs[0].unwrapped
    execute = env.execute

    def interrupted(*args):
        raise KeyboardInterrupt

    env.execute = interrupted
    with pytest.raises(KeyboardInterrupt):
        model.learn(2 * PER_ITERATION)
    assert model.num_timesteps == 0
    env.execute = execute
    model.learn(2 * PER_ITERATION)
    assert model.num_timesteps == 2 * PER_ITERATION


def test_svsl_component_schedule_is_idempotent_on_resume():
    model = tiny_svsl(add_component_every=2, fine_tune_every=1)
    model.learn(2 * 16)  # iterations 0, 1
    assert model.policy.num_components == 1
    # iteration 2 adds a component, then a callback fails during its episodes
    with pytest.raises(RuntimeError):
        model.learn(10 * 16, callback=RaiseAt(3, RuntimeError("stop")), reset_num_timesteps=False)
    assert model.num_timesteps == 2 * 16 and model._svsl_iteration == 2
    model.learn(16, reset_num_timesteps=False)  # iteration 2 again
    assert model.policy.num_components == 2  # was 3: the component of the aborted iteration added twice
    assert model._svsl_iteration == 3
    # the schedule itself adds nothing twice for the same iteration
    model._svsl_iteration = 4
    assert model._maybe_add_components() == 1
    assert model._maybe_add_components() == 0
    assert model.policy.num_components == 3


# ----------------------------------------------------------------------------------------------- 3. atomic saves
def test_atomic_write_replaces_and_leaves_no_temporary_file(tmp_path):
    target = tmp_path / "a" / "summary.json"
    atomic_write_text(target, "old")
    atomic_write_text(target, "new")
    assert target.read_text() == "new"
    assert sorted(p.name for p in target.parent.iterdir()) == ["summary.json"]
    model = tiny_diskill()
    model.save(tmp_path / "model")  # SB3's rule: .zip added
    assert (tmp_path / "model.zip").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "model.zip"]


SAVE_LOOP = textwrap.dedent(
    """
    import sys
    from sb3_diskill import DiSkilL
    model = DiSkilL.load(sys.argv[1])
    print("ready", flush=True)
    while True:
        model.save(sys.argv[1])
    """
)


@pytest.mark.parametrize(
    "delays", [(0.1,), pytest.param((0.01, 0.03, 0.05, 0.08, 0.13, 0.21, 0.34, 0.55, 0.89), marks=pytest.mark.slow)]
)
def test_a_save_killed_by_sigkill_leaves_the_old_file_loadable(tmp_path, delays):
    path = tmp_path / "model.zip"
    model = tiny_diskill()
    model.learn(PER_ITERATION)
    model.save(path)
    expected = model.predict(np.zeros(2), deterministic=True)[0]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for delay in delays:
        process = subprocess.Popen(
            [sys.executable, "-c", SAVE_LOOP, str(path)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env
        )
        try:
            assert process.stdout.readline().strip() == b"ready"
            time.sleep(delay)  # the loop saves back to back: the kill lands inside a save
        finally:
            process.send_signal(signal.SIGKILL)
            process.wait(timeout=60)
        loaded = DiSkilL.load(path)  # SB3 alone truncates the target first: 9 kills of 9 lost the file
        np.testing.assert_array_equal(loaded.predict(np.zeros(2), deterministic=True)[0], expected)


# ------------------------------------------------------------------------------------------------ 4. safe loading
def craft(path: Path, out: Path, key: str, value) -> None:
    """Copy the model file ``path`` to ``out`` with ``data[key] = value``."""
    with zipfile.ZipFile(path) as source, zipfile.ZipFile(out, "w") as target:
        for name in source.namelist():
            content = source.read(name)
            if name == "data":
                data = json.loads(content)
                data[key] = value
                content = json.dumps(data).encode()
            target.writestr(name, content)


def pickled(obj) -> dict:
    return {":type:": "<class 'object'>", ":serialized:": base64.b64encode(cloudpickle.dumps(obj)).decode()}


class Payload:
    """Unpickling it creates a file: stands for any code a crafted model file can run."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


def test_safe_load_refuses_a_pickled_payload_and_names_its_key(tmp_path):
    model = tiny_diskill()
    model.save(tmp_path / "model.zip")
    marker = tmp_path / "payload_ran"
    craft(tmp_path / "model.zip", tmp_path / "crafted.zip", "innocent_key", pickled(Payload(str(marker))))
    with pytest.raises(ValueError, match="'innocent_key'"):
        DiSkilL.load(tmp_path / "crafted.zip", safe=True)
    with pytest.raises(ValueError, match="'innocent_key'"):  # custom_objects for other keys do not help
        DiSkilL.load(tmp_path / "crafted.zip", safe=True, custom_objects={"learning_rate": 1e-3})
    assert not marker.exists()
    DiSkilL.load(tmp_path / "crafted.zip")  # SB3's load: the payload runs (the reason for safe=True)
    assert marker.exists()


def test_safe_load_refuses_malformed_descriptions_and_undescribed_entries(tmp_path):
    model = tiny_diskill(learning_rate=lambda progress: 1e-3 * progress)  # a lambda: no plain description
    model.save(tmp_path / "model.zip")
    with pytest.raises(ValueError, match="'learning_rate'"):
        DiSkilL.load(tmp_path / "model.zip", safe=True)
    loaded = DiSkilL.load(tmp_path / "model.zip", safe=True, custom_objects={"learning_rate": 1e-3})
    assert loaded.learning_rate == 1e-3
    with zipfile.ZipFile(tmp_path / "model.zip") as archive:
        specs = json.loads(archive.read("data"))[SPEC_KEY]
    bad = {**specs, "policy_class": {"kind": "policy_class", "alias": "os.system"}}
    craft(tmp_path / "model.zip", tmp_path / "bad.zip", SPEC_KEY, bad)
    with pytest.raises(ValueError, match="policy alias"):
        safe_custom_objects(tmp_path / "bad.zip", DiSkilL.policy_aliases, {"learning_rate": 1e-3})
    craft(tmp_path / "model.zip", tmp_path / "other.zip", "_algorithm_class", "os:system")
    with pytest.raises(ValueError, match="_algorithm_class"):
        DiSkilL.load(tmp_path / "other.zip", safe=True, custom_objects={"learning_rate": 1e-3})


def test_enjoy_loads_safely_by_default(monkeypatch):
    import rl_zoo3.enjoy

    from sb3_diskill import enjoy

    calls = []

    def fake_enjoy():
        import rl_zoo3

        algo = rl_zoo3.ALGOS["diskill"]
        calls.append(algo.load.__defaults__ if hasattr(algo.load, "__defaults__") else None)
        calls.append(type(algo).__name__)

    monkeypatch.setattr(rl_zoo3.enjoy, "enjoy", fake_enjoy)
    enjoy.main(["--algo", "diskill", "--env", BANDIT, "--no-render"])
    assert calls[1] == "SafeLoading"
    enjoy.main(["--algo", "diskill", "--env", BANDIT, "--no-render", "--unsafe-load"])
    assert calls[3] != "SafeLoading"
    import rl_zoo3

    assert rl_zoo3.ALGOS["diskill"] is DiSkilL  # put back afterwards


# ------------------------------------------------------------------------------------------- 5. contained writes
def test_resolve_inside_refuses_escapes(tmp_path):
    assert resolve_inside(tmp_path, "a/b.txt") == (tmp_path / "a" / "b.txt").resolve()
    for bad in ("../x", "a/../../x", "/etc/passwd", ""):
        with pytest.raises(ValueError):
            resolve_inside(tmp_path, bad)
    (tmp_path / "link").symlink_to(tmp_path.parent)
    with pytest.raises(ValueError, match="outside"):
        resolve_inside(tmp_path, "link/x")


def test_evaluate_writes_nothing_outside_out(tmp_path):
    from sb3_diskill import evaluate
    from sb3_diskill.evaluate import launch

    out = tmp_path / "deep" / "out"
    for env_id in ("../../x", str(tmp_path / "abs")):
        code = evaluate.main(
            ["--algos", "bbrl", "--envs", env_id, "--out", str(out), "--budget", "8", "--workers", "0"]
        )
        assert code != 0
    outside = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if out not in (p, *p.parents))
    assert outside == [Path("deep")]  # only the parent of --out, made for its log
    with pytest.raises(ValueError, match="outside"):
        evaluate.run_dir_of(out, "bbrl", "../../x", 0)
    run_dir = out / "bbrl" / "env" / "seed_0"
    for name in ("../../escape.txt", "/tmp/escape.txt"):
        with pytest.raises(ValueError):
            launch._write_files(run_dir, {"model.zip": b"ok", name: b"x"})
    assert not (out / "bbrl" / "escape.txt").exists() and not run_dir.exists()  # refused before any write
    launch._write_files(run_dir, {"tb/progress.csv": b"a,b\n"})
    assert (run_dir / "tb" / "progress.csv").read_bytes() == b"a,b\n"


def test_policy_kwargs_are_evaluated_without_builtins(tmp_path):
    from torch import nn

    text = "dict(net_arch=dict(pi=[32, 32], vf=[32, 32]), activation_fn=nn.Tanh, ortho_init=True)"
    assert eval_policy_kwargs(text) == {"net_arch": {"pi": [32, 32], "vf": [32, 32]}, "activation_fn": nn.Tanh,
                                        "ortho_init": True}  # fmt: skip
    assert eval_policy_kwargs("{'optimizer_class': th.optim.Adam, 'eps': -1e-5}")["optimizer_class"] is th.optim.Adam
    marker = tmp_path / "ran"
    for bad in (
        f"dict(x=__import__('pathlib').Path('{marker}').touch())",
        "dict(x=().__class__.__base__.__subclasses__())",
        "dict(x=nn.Module)",
        "dict(x=open('f'))",
        "dict(**{'a': 1})",
        "[1, 2]",
    ):
        with pytest.raises(ValueError):
            eval_policy_kwargs(bad)
    assert not marker.exists()
    from sb3_diskill.evaluate.runs import _materialize

    kwargs = _materialize({"policy_kwargs": "dict(dtype=None)", "learning_rate": "lin_0.001"})
    assert kwargs["policy_kwargs"] == {"dtype": None} and kwargs["learning_rate"](0.5) == pytest.approx(5e-4)
