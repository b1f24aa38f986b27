"""``python -m sb3_diskill.record_video``: rl-zoo3's ``record_video`` for our algorithms, one whole episode per step.

rl-zoo3's script (``python -m rl_zoo3.record_video``) records ``-n`` env steps with ``VecVideoRecorder``, one
frame per step. A black-box step is a whole episode, so it would show one frame per episode. For our algorithms
(``diskill``, ``lindiskill``, ``bbrl``, ``svsl``) this command takes the same flags, loads the model the same way
(``-f logs``, ``--exp-id``, ``--load-best``, ``--load-checkpoint``, ``--load-last-checkpoint``, the run's
``env_kwargs`` from ``args.yml``, then ``--env-kwargs``), and writes ``-n`` whole episodes, each replayed frame by
frame by the env's ``render_episode`` (the controls of ``execute``, about ``render_fps`` frames per simulated
second), one after the other into one file::

    MUJOCO_GL=egl python -m sb3_diskill.record_video --algo diskill --env diskill/Reacher5L-v0 -n 5

writes ``logs/diskill/diskill-Reacher5L-v0_<n>/videos/final-model-diskill-diskill-Reacher5L-v0-episode-0-to-
episode-5.mp4`` (``-o`` sets the folder; ``--format gif`` writes a GIF, which needs only Pillow). Without ``-f`` and
without such a run in ``logs`` it records the shipped model of ``trained/`` (as ``enjoy`` does:
:func:`sb3_diskill.zoo.model_folder`), and the videos of shipped models go to ``videos/`` under the working
directory, never into the tracked ``trained/`` (``-f trained`` too). Contexts come
from the env's ``reset`` (seeded with ``--seed``), parameters from ``model.predict`` (deterministic unless
``--stochastic``: for Di-SkilL the expert drawn from the gating, its mean). For other algorithms (e.g. ``ppo`` on
the step-based ``...Step-v0`` tasks) it runs rl-zoo3's own script, with our algorithms and env ids registered.
Headless machines need an offscreen GL: ``MUJOCO_GL=egl`` (or ``osmesa``).

The env keyword arguments are the run's (:func:`sb3_diskill.enjoy.saved_env_kwargs`: an exported model's
``card.json``, ``<env name>/config.yml``, ``<env name>/args.yml``, then ``--env-kwargs``), so a replanning run
(``replan`` in its env kwargs, docs/REPLANNING.md) is recorded on its replanning env, e.g. a model of evaluate's
``diskill_replan`` variant exported to ``trained/`` (``--algo`` takes evaluate's variant names,
:data:`sb3_diskill.zoo.VARIANTS`)::

    MUJOCO_GL=egl python -m sb3_diskill.record_video --algo diskill_replan --env diskill/Reacher5LGoalSwitch-v0 \
        -f trained --exp-id 1 -n 5

There each episode runs plan by plan, ``reset`` then per plan ``predict`` (with the state and ``episode_start`` of
SB3's recurrent convention, which keep the episode's expert) and ``step``, and the video shows all its plans. On a
task whose episodes draw randomness their contexts do not fix (the goal-switch reacher's switch; replanning or not)
the contexts and each episode's randomness come from a generator of ``--seed``, and the video replays the episode
with the randomness it was scored with (:func:`record_episodes`).
"""

from __future__ import annotations

import argparse
import importlib
import runpy
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import imageio.v3 as iio
import numpy as np
from huggingface_sb3 import EnvironmentName

from sb3_diskill.analysis.envs import episode_randomness
from sb3_diskill.analysis.protocol import replans
from sb3_diskill.enjoy import saved_env_kwargs, variant_algorithms
from sb3_diskill.zoo import (
    BLACK_BOX_ALGORITHMS,
    ENV_PACKAGE,
    ModelNotFoundError,
    is_shipped,
    model_folder,
    register_algorithms,
)

#: ``-n`` of our algorithms when it is not given (episodes; rl-zoo3's default of 1000 counts frames)
DEFAULT_EPISODES = 5
#: Default output folder (under the working directory) for videos of the shipped models, which must stay unmodified
SHIPPED_VIDEOS_DIR = Path("videos")


def _parser(algos: Sequence[str]) -> argparse.ArgumentParser:
    """rl-zoo3's ``record_video`` options (same names and defaults), ``--device`` and ``--format``."""
    from rl_zoo3.utils import StoreDict  # rl_zoo3 patches gymnasium's TimeLimit on import: only when the command runs

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", help="Environment ID", type=EnvironmentName, default="CartPole-v1")
    parser.add_argument(
        "-f", "--folder", type=str, default=None,
        help="Log folder (default: logs, or the shipped models of trained/ when logs has no such run)",
    )  # fmt: skip
    parser.add_argument(
        "-o", "--output-folder", type=str,
        help=f"Output folder (default: <run folder>/videos; {SHIPPED_VIDEOS_DIR}/ for the shipped models)",
    )  # fmt: skip
    parser.add_argument("--algo", help="RL Algorithm", default="ppo", type=str, choices=list(algos))
    parser.add_argument(
        "-n", "--n-timesteps", type=int, default=None,
        help=f"Number of steps: episodes for our algorithms (default {DEFAULT_EPISODES}), frames for rl-zoo3's (1000)",
    )  # fmt: skip
    parser.add_argument("--n-envs", help="Number of environments (rl-zoo3's algorithms only)", default=1, type=int)
    parser.add_argument("--deterministic", action="store_true", default=False, help="Use deterministic actions")
    parser.add_argument("--stochastic", action="store_true", default=False, help="Use stochastic actions")
    parser.add_argument("--seed", help="Random generator seed", type=int, default=0)
    parser.add_argument("--no-render", action="store_true", default=False, help="Do not render (rl-zoo3's only)")
    parser.add_argument("--exp-id", help="Experiment ID (default: 0: latest, -1: no exp folder)", default=0, type=int)
    parser.add_argument("--load-best", action="store_true", default=False, help="Load best model instead of last")
    parser.add_argument("--load-checkpoint", type=int, help="Load the checkpoint of this number of timesteps")
    parser.add_argument("--load-last-checkpoint", action="store_true", default=False, help="Load the last checkpoint")
    parser.add_argument(
        "--env-kwargs", type=str, nargs="+", action=StoreDict, help="Keyword arguments of the env constructor"
    )
    parser.add_argument("--custom-objects", action="store_true", default=False, help="Use custom objects to load")
    parser.add_argument("--device", default="cpu", help="torch device of our algorithms (default: cpu)")
    parser.add_argument("--format", choices=("mp4", "gif"), default="mp4", help="video file type (our algorithms)")
    parser.add_argument(
        "--frame-every", type=int, default=None,
        help="physics steps between frames (our algorithms; default: the env's render_fps in simulated time)",
    )  # fmt: skip
    return parser


def _draws_episodes(base: Any) -> bool:
    """Whether a black-box env's episodes draw randomness that their contexts do not fix (its ``draw_episodes``, e.g.
    the goal-switch reacher's switch; asked of a throwaway generator).

    :param base: the unwrapped env
    """
    draw = getattr(base, "draw_episodes", None)
    return callable(draw) and draw(1, np.random.default_rng(0)) is not None


def _drawn_episode(
    model: Any, env: gym.Env, context: np.ndarray, seed: int, deterministic: bool
) -> tuple[np.ndarray, float, Any]:
    """Run one episode in ``context`` with its randomness drawn from a generator of ``seed``, and that randomness.

    ``reset`` (replanning: its ``start_plans``) or the open-loop ``step`` draws the episode's randomness first thing
    from ``np_random``, which is a generator of ``seed`` meanwhile; the same draw from a new generator of ``seed`` is
    the episode's (as :func:`sb3_diskill.evaluate.export.replanned_mean_episodes` finds it), checked against the
    infos the env reports of the episode (its ``episode_infos``).

    :param model: the model (``predict``; on a replanning env with SB3's recurrent state)
    :param env: the black-box env
    :param context: (dc,) the start context
    :param seed: seed of the episode's randomness
    :param deterministic: passed to ``model.predict``
    :return: the parameters, (P,) or with replanning (m, P) (after a rejected plan: the last one's, which the env
        ignores), the episode's return and its randomness (a row of ``draw_episodes``; None: the task has none)
    :raises RuntimeError: the randomness drawn again is not the episode's
    """
    base: Any = env.unwrapped  # the black-box env: num_plans, draw_episodes, episode_infos beyond gym.Env's API
    with episode_randomness(base, seed):
        observation, _ = env.reset(options={"context": context})
        if replans(base):  # one step per plan; the state keeps the episode's expert (SB3's recurrent convention)
            plans, total, state, start = [], 0.0, None, np.ones(1, dtype=bool)
            for _ in range(int(base.num_plans)):
                action, state = model.predict(
                    observation[None], state=state, episode_start=start, deterministic=deterministic
                )  # (1, P)
                plans.append(np.asarray(action, dtype=np.float64).reshape(-1))  # (P,)
                observation, reward, terminated, truncated, info = env.step(plans[-1])
                total, start = total + float(reward), np.zeros(1, dtype=bool)
                if terminated or truncated:  # after the last plan, or at a rejected one
                    break
            params = np.stack(plans + plans[-1:] * (int(base.num_plans) - len(plans)))  # (m, P)
        else:
            action, _ = model.predict(observation[None], deterministic=deterministic)  # (1, P)
            params = np.asarray(action, dtype=np.float64).reshape(-1)  # (P,)
            _, reward, _, _, info = env.step(params)
            total = float(reward)
    drawn = base.draw_episodes(1, np.random.default_rng(seed))  # (1, ...) or None
    for key, value in base.episode_infos(drawn, 1).items():
        if not np.array_equal(np.asarray(info[key]), np.asarray(value)[0]):
            raise RuntimeError(
                f"the episode's randomness drawn again from its seed gives {key}={np.asarray(value)[0]}, the env "
                f"reported {key}={info[key]}: {type(base).__name__} draws something else from np_random first"
            )
    return params, float(total), None if drawn is None else drawn[0]


def record_episodes(
    model: Any,
    env: gym.Env,
    path: str | Path,
    n_episodes: int,
    seed: int = 0,
    deterministic: bool = True,
    every: int | None = None,
) -> tuple[int, np.ndarray]:
    """Write ``n_episodes`` whole episodes of a black-box env, one after the other, into one video or GIF.

    Contexts come from ``env.reset(seed=seed)`` and the following resets, parameters from ``model.predict``, each
    episode is ``step``-ped and then replayed by the env's ``render_episode``. Two kinds of env run otherwise
    (:func:`_drawn_episode`):

    - one whose episodes draw randomness their contexts do not fix (its ``draw_episodes``, e.g. whether the
      goal-switch reacher's goal switches): the contexts come from a generator of ``seed``, each episode's
      randomness from a generator of a seed drawn from it (:func:`~sb3_diskill.analysis.envs.episode_randomness`),
      and ``render_episode`` replays the episode with that randomness (drawn again from a generator of the same
      seed, as the export of :mod:`sb3_diskill.evaluate.export` does), so the video shows the episode that was
      scored; checked against the infos the env reports of it (e.g. ``goal_switched``);
    - a replanning env (``replan`` set): each episode plan by plan, ``predict`` with SB3's recurrent state and
      ``episode_start`` (the state keeps the episode's expert) and one ``step`` per plan, rendered with every plan's
      parameters (m, P).

    :param model: anything with SB3's ``predict(observation, deterministic=...)`` (e.g. a loaded DiSkilL); on a
        replanning env ``predict(observation, state, episode_start, deterministic)``, a replanning model
    :param env: a MuJoCo black-box env made with ``render_mode="rgb_array"``
    :param path: output file; ``.gif`` needs only Pillow, other suffixes (``.mp4``) imageio-ffmpeg
    :param n_episodes: number of episodes (>= 1)
    :param seed: seed of the first ``reset`` (the contexts)
    :param deterministic: passed to ``model.predict``
    :param every: physics steps between frames (default: about ``render_fps`` frames per simulated second); the
        file plays in real time either way
    :return: number of frames written and the episode returns (n_episodes,)
    :raises ValueError: for ``n_episodes < 1``, ``every < 1`` or an env that does not render episodes
    :raises RuntimeError: the episode randomness drawn again is not the one the env reports of the episode (a task
        whose ``reset`` or ``step`` draws something else from ``np_random`` before it)
    """
    if int(n_episodes) != n_episodes or n_episodes < 1:
        raise ValueError(f"n_episodes must be an integer >= 1, got {n_episodes}")
    if every is not None and (int(every) != every or every < 1):
        raise ValueError(f"every must be an integer >= 1 or None, got {every}")
    base: Any = env.unwrapped  # the black-box env: sample_contexts, render_episode, model beyond gym.Env's API
    if getattr(base, "render_mode", None) != "rgb_array" or not callable(getattr(base, "render_episode", None)):
        env_id = env.spec.id if env.spec is not None else type(base).__name__
        raise ValueError(
            f"env must be a black-box env that renders episodes (render_mode='rgb_array' and render_episode), "
            f"got {env_id} with render_mode={getattr(base, 'render_mode', None)!r}"
        )
    frames: list[np.ndarray] = []
    returns = np.zeros(int(n_episodes))  # (n_episodes,)
    if replans(base) or _draws_episodes(base):
        rng = np.random.default_rng(seed)  # the contexts and the seeds of the episodes' randomness, in turn
        for episode in range(int(n_episodes)):
            context = np.asarray(base.sample_contexts(1, rng), dtype=np.float64)[0]  # (dc,)
            episode_seed = int(rng.integers(2**63))
            params, returns[episode], randomness = _drawn_episode(model, env, context, episode_seed, deterministic)
            frames.extend(base.render_episode(context, params, every=every, episode=randomness))  # (F, H, W, 3)
    else:
        context, _ = env.reset(seed=seed)
        for episode in range(int(n_episodes)):
            if episode > 0:
                context, _ = env.reset()
            params, _ = model.predict(context[None], deterministic=deterministic)  # (1, P)
            params = np.asarray(params, dtype=np.float64).reshape(-1)  # (P,)
            _, returns[episode], _, _, _ = env.step(params)
            frames.extend(base.render_episode(context, params, every=every))  # (F, H, W, 3) of this episode
    fps = base.metadata.get("render_fps", 25) if every is None else 1.0 / (every * base.model.opt.timestep)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        iio.imwrite(path, np.stack(frames), duration=1000.0 / fps, loop=0)
    else:
        iio.imwrite(path, np.stack(frames), fps=fps)
    return len(frames), returns


def video_folder(output_folder: str | None, log_path: str | Path) -> Path:
    """Where the video goes: ``-o``, else rl-zoo3's ``<run folder>/videos``, except for the shipped models.

    :param output_folder: ``-o/--output-folder`` (None: not given)
    :param log_path: the run folder (rl-zoo3's ``get_model_path``)
    :return: the folder; :data:`SHIPPED_VIDEOS_DIR` for a run inside the shipped ``trained/``
    """
    if output_folder is not None:
        return Path(output_folder)
    if is_shipped(log_path):
        print(
            f"record_video: videos of the shipped models go to {SHIPPED_VIDEOS_DIR}/ under the working directory, "
            "not into trained/ (-o sets the folder)",
            file=sys.stderr,
            flush=True,
        )
        return SHIPPED_VIDEOS_DIR
    return Path(log_path) / "videos"


def _check_replanning(model: Any, env: gym.Env, model_path: str, env_kwargs: dict[str, Any]) -> None:
    """Refuse an env that replans where the model does not, or the other way round, naming the env kwargs used.

    :raises ValueError: on a mismatch (a replanning model's experts take plan observations, the others' contexts)
    """
    model_replans, env_replans = getattr(model, "context_space", None) is not None, replans(env.unwrapped)
    if model_replans != env_replans:
        kwargs = {key: value for key, value in env_kwargs.items() if key != "render_mode"}
        fix = (
            'give the replan schedule it was trained with: --env-kwargs replan:"dict(every=..., max_plans=...)"'
            if model_replans
            else "make the env without replanning: --env-kwargs replan:None"
        )
        raise ValueError(
            f"{model_path} {'replans' if model_replans else 'does not replan'}, and the env made with env_kwargs "
            f"{kwargs} {'replans' if env_replans else 'does not'}: {fix}"
        )


def _record_black_box(args: argparse.Namespace) -> Path:
    from rl_zoo3.utils import ALGOS, get_model_path  # rl_zoo3 patches gymnasium's TimeLimit on import

    env_name = args.env
    name_prefix, model_path, log_path = get_model_path(
        args.exp_id, args.folder, args.algo, env_name, args.load_best, args.load_checkpoint, args.load_last_checkpoint
    )
    env_kwargs = saved_env_kwargs(log_path, env_name)  # the run's (replanning: its replan schedule)
    env_kwargs.update(args.env_kwargs or {})
    env_kwargs.update(render_mode="rgb_array")
    custom_objects = {"learning_rate": 0.0, "lr_schedule": lambda _: 0.0} if args.custom_objects else {}
    print(f"Loading {model_path}")
    algorithm = ALGOS[args.algo] if args.algo in ALGOS else variant_algorithms()[args.algo]
    model = algorithm.load(model_path, device=args.device, custom_objects=custom_objects)
    n_episodes = DEFAULT_EPISODES if args.n_timesteps is None else args.n_timesteps
    path = video_folder(args.output_folder, log_path) / f"{name_prefix}-episode-0-to-episode-{n_episodes}.{args.format}"
    env = gym.make(env_name.gym_id, **env_kwargs)
    try:
        _check_replanning(model, env, model_path, env_kwargs)
        frames, returns = record_episodes(
            model, env, path, n_episodes, args.seed, deterministic=not args.stochastic, every=args.frame_every
        )
    finally:
        env.close()
    print(f"Episode returns: {np.array2string(returns, precision=3)}")
    print(f"Saved {n_episodes} episodes ({frames} frames) to {path}")
    return path


def main(argv: Sequence[str] | None = None) -> Path | None:
    """Record a video of a trained agent (the command line by default); see the module docstring.

    :param argv: command-line arguments without the program name
    :return: the video file written for our algorithms (None for rl-zoo3's, whose script names its file)
    :raises ModelNotFoundError: without ``-f``, when neither ``logs`` nor the shipped models have the run
    """
    algos = register_algorithms()
    importlib.import_module(ENV_PACKAGE)
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser([*algos, *(name for name in variant_algorithms() if name not in algos)]).parse_args(argv)
    folder_given = args.folder is not None
    if not folder_given:  # rl-zoo3's default, rl-trained-agents, holds no agents of ours: logs, else trained/
        args.folder = model_folder(args.algo, args.env, args.exp_id, script="record_video")
    if args.algo in BLACK_BOX_ALGORITHMS or args.algo in variant_algorithms():  # evaluate's variants are ours too
        return _record_black_box(args)
    # rl-zoo3's own script, with our registrations in place; it knows neither --device nor --format.
    ours = {"--device": 1, "--format": 1}
    passed: list[str] = []
    skip = 0
    for item in argv:
        if skip:
            skip -= 1
            continue
        if item.split("=")[0] in ours:
            skip = 0 if "=" in item else ours[item]
            continue
        passed.append(item)
    if not folder_given:
        passed += ["--folder", args.folder]
    if args.output_folder is None and is_shipped(args.folder):
        passed += ["--output-folder", str(video_folder(None, args.folder))]
    program, saved = sys.argv[0], sys.argv
    sys.argv = [program, *passed]
    try:
        runpy.run_module("rl_zoo3.record_video", run_name="__main__", alter_sys=False)
    finally:
        sys.argv = saved
    return None


if __name__ == "__main__":
    try:
        main()
    except ModelNotFoundError as error:  # a message, not a traceback: nothing went wrong in the code
        sys.exit(str(error))
