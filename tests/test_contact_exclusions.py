"""The contact exclusions of the MJCF models change no trajectory, bit for bit.

``mini_golf.xml`` and ``box_pushing_obstacle.xml`` exclude the world's geoms from the Panda's links 1 and 2
(``<exclude name="nocontact_...">``), ``reacher5l.xml`` disables the collision pass (no geom of it collides); each
file argues why no such contact can happen. Here each task runs the same episodes on its shipped model and on the
model without those cuts (the exclusions deleted and the flag cleared with ``mujoco.MjSpec``, which compiles to the
model of the files before the cuts, every array equal): the returns, every info and every recorded sensor at every
physics step must be identical bit for bit. The episodes are samples of the shipped Di-SkilL models
(``trained/diskill/``: an expert drawn from the gating, parameters drawn from its Gaussian, on fresh contexts) and
a few small random parameters as in early learning. The default suite runs 64 trained samples per task, the
``slow`` variant 1000.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch

import sb3_diskill_envs  # noqa: F401  (registers the diskill/ envs)
from sb3_diskill_envs.contact_cuts import (
    asset_path,
    load_without_contact_cuts,
    models_without_contact_cuts,
)

REPO = Path(__file__).resolve().parents[1]
# task -> whether its model carries exclusions (else: the disabled collision pass)
TASKS = {
    "diskill/MiniGolf-v0": True,
    "diskill/BoxPushingObstacle-v0": True,
    "diskill/Reacher5L-v0": False,
}


def _make(env_id: str, cuts: bool):
    if cuts:
        return gym.make(env_id).unwrapped
    with models_without_contact_cuts():
        return gym.make(env_id).unwrapped


def _model_fields(model: mujoco.MjModel) -> dict[str, np.ndarray]:
    """Every array and size of a model, and its options."""
    out = {}
    for name in dir(model):
        if name.startswith("_"):
            continue
        value = getattr(model, name)
        if isinstance(value, np.ndarray | int):
            out[name] = np.asarray(value)
    for name in dir(model.opt):
        if not name.startswith("_"):
            value = getattr(model.opt, name)
            if isinstance(value, np.ndarray | int | float):
                out[f"opt.{name}"] = np.asarray(value)
    return out


def trained_samples(env, env_id: str, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` fresh contexts and parameters sampled by the shipped Di-SkilL model of ``env_id`` (expert from the
    gating, parameters from its Gaussian: ``predict(deterministic=False)``), with ``seed``."""
    from sb3_diskill import DiSkilL

    name = env_id.replace("/", "-")
    model = DiSkilL.load(REPO / "trained" / "diskill" / f"{name}_1" / f"{name}.zip", device="cpu")
    contexts = np.asarray(env.sample_contexts(n, np.random.default_rng(seed)), dtype=np.float64)
    torch.manual_seed(seed)
    params, _ = model.predict(contexts, deterministic=False)
    return contexts, np.asarray(params, dtype=np.float64)


def _run(env, contexts: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, dict, list[np.ndarray]]:
    """``execute`` of a batch, with the sensors of every physics step its rollouts recorded."""
    recorded: list[np.ndarray] = []
    run = env._rollout.run

    def recording_run(initial_state, control):
        sensordata = run(initial_state, control)
        recorded.append(sensordata.copy())
        return sensordata

    env._rollout.run = recording_run
    try:
        returns, infos = env.execute(contexts, params)
    finally:
        del env._rollout.run
    return returns, infos, recorded


def _assert_bit_identical(env_id: str, n_trained: int, n_random: int, seed: int) -> None:
    after, before = _make(env_id, cuts=True), _make(env_id, cuts=False)
    contexts, params = trained_samples(after, env_id, n_trained, seed)
    rng = np.random.default_rng(seed + 1)
    random_contexts = np.asarray(after.sample_contexts(n_random, rng), dtype=np.float64)
    low, high = after.action_space.low, after.action_space.high
    random_params = np.clip(0.3 * rng.normal(size=(n_random, low.shape[0])), low, high)
    contexts = np.concatenate([contexts, random_contexts])
    params = np.concatenate([params, random_params])

    ret_after, infos_after, sensors_after = _run(after, contexts, params)
    ret_before, infos_before, sensors_before = _run(before, contexts, params)
    assert infos_after["executed"][:n_trained].mean() > 0.5, "most trained samples must be simulated"
    assert ret_after.tobytes() == ret_before.tobytes()
    assert sorted(infos_after) == sorted(infos_before)
    for key in infos_after:
        assert np.asarray(infos_after[key]).tobytes() == np.asarray(infos_before[key]).tobytes(), key
    assert len(sensors_after) == len(sensors_before) > 0
    for a, b in zip(sensors_after, sensors_before, strict=True):
        assert a.shape == b.shape and a.tobytes() == b.tobytes()
    after.close()
    before.close()


@pytest.mark.parametrize("env_id, has_exclusions", list(TASKS.items()))
def test_the_cuts_are_the_only_difference(env_id: str, has_exclusions: bool):
    """The shipped model differs from the one without the cuts in the collision filter only."""
    file_name = gym.make(env_id).unwrapped.model_file
    shipped = mujoco.MjModel.from_xml_path(asset_path(file_name))
    before = load_without_contact_cuts(file_name)
    a, b = _model_fields(shipped), _model_fields(before)
    assert sorted(a) == sorted(b)
    differ = {k for k in a if not (a[k].shape == b[k].shape and np.array_equal(a[k], b[k], equal_nan=True))}
    if has_exclusions:
        assert int(shipped.nexclude) == int(before.nexclude) + 2
        # the exclusions; besides, their names shift later names' addresses, and the buffer size and the model's
        # signature (a hash of its sizes) follow
        assert {"nexclude", "exclude_signature"} <= differ
        bookkeeping = ("nexclude", "exclude_signature", "nbuffer", "signature")
        assert all(k in bookkeeping or k.startswith(("name_", "names", "nnames")) for k in differ), differ
    else:
        assert differ == {"opt.disableflags"}
        assert shipped.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
        # nothing could collide: no explicit pair, every geom outside every collision class
        assert shipped.npair == 0 and not np.any(shipped.geom_contype) and not np.any(shipped.geom_conaffinity)


@pytest.mark.parametrize("env_id", list(TASKS))
def test_exclusions_change_no_episode(env_id: str):
    _assert_bit_identical(env_id, n_trained=64, n_random=16, seed=0)


@pytest.mark.slow
@pytest.mark.parametrize("env_id", list(TASKS))
def test_exclusions_change_no_episode_1000_trained_samples(env_id: str):
    _assert_bit_identical(env_id, n_trained=1000, n_random=200, seed=1)
