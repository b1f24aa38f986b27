"""Registry-wide checks of every ``diskill/`` environment."""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import SubprocVecEnv

from sb3_diskill_envs import BLACK_BOX_IDS, STEP_BASED_IDS
from tests.sizes import assert_reproducible_by_seed

ALL_IDS = sorted(BLACK_BOX_IDS) + sorted(STEP_BASED_IDS)


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_gymnasium_check_env(env_id):
    env = gym.make(env_id)
    gym_check_env(env.unwrapped, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_sb3_check_env(env_id):
    env = gym.make(env_id)
    sb3_check_env(env.unwrapped, warn=True)
    env.close()


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_determinism_under_seed(env_id):
    def run(seed):
        env = gym.make(env_id)
        env.action_space.seed(seed)
        obs, _ = env.reset(seed=seed)
        action = env.action_space.sample() * 0.1
        out = env.step(action)
        env.close()
        return obs, out[1]

    assert_reproducible_by_seed(run, 3, 4)


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_pickle_round_trip(env_id):
    env = gym.make(env_id)
    env.reset(seed=0)
    clone = pickle.loads(pickle.dumps(env.unwrapped))
    options = (
        {"context": env.unwrapped.sample_contexts(1, np.random.default_rng(0))[0]} if env_id in BLACK_BOX_IDS else None
    )
    a = env.unwrapped.action_space.sample() * 0.0
    o1, _ = env.unwrapped.reset(seed=1, options=options)
    o2, _ = clone.reset(seed=1, options=options)
    np.testing.assert_array_equal(o1, o2)
    assert env.unwrapped.step(a)[1] == clone.step(a)[1]
    env.close()
    clone.close()


@pytest.mark.parametrize("env_id", sorted(BLACK_BOX_IDS))
def test_subproc_vec_env(env_id):
    # Worker processes start fresh: the "module:id" form makes gymnasium import (and so register) the ids there.
    vec = make_vec_env(f"sb3_diskill_envs:{env_id}", n_envs=2, seed=0, vec_env_cls=SubprocVecEnv)
    obs = vec.reset()
    assert obs.shape == (2, *vec.observation_space.shape)
    actions = np.zeros((2, *vec.action_space.shape))
    obs, rewards, dones, infos = vec.step(actions)
    assert rewards.shape == (2,) and np.all(dones)
    assert all("success" in info and "executed" in info for info in infos)
    vec.close()


@pytest.mark.parametrize("env_id", sorted(BLACK_BOX_IDS))
def test_batched_equals_single(env_id):
    env = gym.make(env_id).unwrapped
    rng = np.random.default_rng(0)
    contexts = env.sample_contexts(6, rng)
    assert contexts.shape == (6, env.observation_space.shape[0])
    assert np.all(env.contexts_valid(contexts))
    params = rng.normal(size=(6, env.action_space.shape[0])) * 0.5
    env.np_random = np.random.default_rng(1)  # the per-episode randomness of a task that has some (a goal switch)
    returns, infos = env.execute(contexts, params)
    assert returns.shape == (6,)
    for key in ("success", "trajectory_length", "executed"):
        assert infos[key].shape[0] == 6
    env.np_random = np.random.default_rng(1)  # ... drawn episode by episode in the same order
    for i in range(6):
        env.reset(options={"context": contexts[i]})
        _, ret, terminated, truncated, info = env.step(params[i])
        assert terminated and not truncated
        assert ret == returns[i]
        assert info["executed"] == infos["executed"][i]
    env.close()


@pytest.mark.parametrize("env_id", sorted(BLACK_BOX_IDS))
def test_bad_input_raises(env_id):
    env = gym.make(env_id).unwrapped
    dc, p = env.observation_space.shape[0], env.action_space.shape[0]
    env.reset(seed=0)
    valid = env.sample_contexts(2, np.random.default_rng(0))  # (2, dc)
    with pytest.raises(ValueError, match="action"):
        env.step(np.zeros(p + 1))
    with pytest.raises(ValueError, match="action"):
        env.step(np.full(p, np.nan))
    with pytest.raises(ValueError, match=r"options\['context'\]"):
        env.reset(options={"context": np.zeros(dc + 1)})
    with pytest.raises(ValueError, match=r"options\['context'\]"):
        env.reset(options={"context": np.full(dc, 10.0)})
    with pytest.raises(ValueError, match=r"options\['context'\]"):
        env.reset(options={"context": np.full(dc, np.nan)})
    with pytest.raises(ValueError, match="unknown"):
        env.reset(options={"ctxt": np.zeros(dc)})
    with pytest.raises(ValueError, match="contexts"):
        env.execute(np.zeros((2, dc + 1)), np.zeros((2, p)))
    with pytest.raises(ValueError, match="params"):
        env.execute(valid, np.zeros((3, p)))
    with pytest.raises(ValueError, match="params"):
        env.execute(valid, np.full((2, p), np.inf))
    env.close()


MUJOCO_BLACK_BOX_IDS = sorted(i for i in BLACK_BOX_IDS if i != "diskill/MultimodalBandit-v0")


@pytest.mark.parametrize("env_id", MUJOCO_BLACK_BOX_IDS)
def test_render_rgb_array_and_episode_gif(env_id, tmp_path, offscreen_gl):
    from sb3_diskill_envs.rendering import save_episode

    env = gym.make(env_id, render_mode="rgb_array", width=64, height=48)
    context, _ = env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8 and frame.std() > 1.0  # a picture, not a fill
    params = (env.action_space.low + env.action_space.high) / 2  # learned tau/delay inside their bounds
    frames = env.unwrapped.render_episode(context, params, every=200)
    assert frames.ndim == 4 and frames.shape[1:] == (48, 64, 3) and len(frames) >= 2
    assert save_episode(tmp_path / "episode.gif", env, context, params) >= 2
    assert (tmp_path / "episode.gif").stat().st_size > 0
    env.close()


def test_render_without_an_opengl_context_names_mujoco_gl(monkeypatch):
    import mujoco

    def no_gl(*args, **kwargs):
        raise mujoco.FatalError("an OpenGL platform library has not been loaded into this process")

    env = gym.make("diskill/Reacher5L-v0", render_mode="rgb_array", width=32, height=24)
    context, _ = env.reset(seed=0)
    monkeypatch.setattr(mujoco, "Renderer", no_gl)
    with pytest.raises(RuntimeError, match="MUJOCO_GL=egl"):
        env.render()
    env.close()


def test_tile_episodes_holds_the_shorter_episode_and_save_episode_tiles(tmp_path, request):
    from sb3_diskill_envs.rendering import tile_episodes

    a = np.zeros((3, 2, 2, 3), dtype=np.uint8)
    b = np.stack([np.full((2, 2, 3), v, dtype=np.uint8) for v in (10, 20, 30, 40, 50)])
    tiled = tile_episodes([a, b], gap=1)
    assert tiled.shape == (5, 2, 5, 3)
    assert np.all(tiled[:, :, 2] == 255)  # the gap
    assert np.all(tiled[4, :, :2] == 0) and np.all(tiled[4, :, 3:] == 50)  # a held at its last frame
    with pytest.raises(ValueError, match="one size"):
        tile_episodes([a, np.zeros((3, 4, 2, 3), dtype=np.uint8)])
    request.getfixturevalue("offscreen_gl")  # here: the tiling above is checked also where nothing renders
    from sb3_diskill_envs.rendering import save_episode

    env = gym.make("diskill/Reacher5L-v0", render_mode="rgb_array", width=32, height=24)
    contexts = env.unwrapped.sample_contexts(2, np.random.default_rng(0))
    params = np.zeros((2, env.action_space.shape[0]))
    frames = save_episode(tmp_path / "two.gif", env, contexts, params)
    assert frames >= 2
    import imageio.v3 as iio

    assert iio.imread(tmp_path / "two.gif").shape[1:3] == (24, 2 * 32 + 4)
    # every other frame, at the same real-time speed: about half the frames, the same length in seconds
    every = 2 * env.unwrapped.render_every
    assert save_episode(tmp_path / "half.gif", env, contexts, params, every=every) == frames // 2 + 1
    from PIL import Image, ImageSequence

    def seconds(name: str) -> float:  # Pillow merges equal frames, adding their durations: sum over what is left
        return sum(frame.info["duration"] for frame in ImageSequence.Iterator(Image.open(tmp_path / name))) / 1000

    assert seconds("half.gif") == pytest.approx(seconds("two.gif"), abs=0.1)
    with pytest.raises(ValueError, match=r"\(B, dc\)"):
        save_episode(tmp_path / "bad.gif", env, contexts, params[:1])
    env.close()
