"""Trained models: the best seed of each (algorithm, task) of a results folder, in rl-zoo3's layout, with a GIF.

``export_trained(out, trained)`` writes, per (algorithm, task) with finished runs,
``<trained>/<algo>/<env name>_1/<env name>.zip`` (the env name is rl-zoo3's: ``/`` becomes ``-``), so that::

    python -m sb3_diskill.enjoy --algo diskill --env diskill/Reacher5L-v0 -f trained --exp-id 1 --no-render

runs it, ``DiSkilL.load(path)`` (or ``load(path, safe=True)``) loads it, and beside it ``card.json`` (which run it
is: seed, budget, episodes, final return and success, the commits it ran on, the results folder) and
``episode.gif``: one evaluation episode by the paper's protocol (expert sampled from the gating, its mean
executed) in a context the model solves, the first of 64 seeded candidates (if it solves none, the candidate with
the highest return, and the card says so); for a mixture with two or more successful skills in some candidate,
also ``skills.gif``: those skills side by side in one context (:func:`diverse_episodes`). Rendering needs an
offscreen OpenGL (``MUJOCO_GL=egl`` where there is no display).

A replanning model (its run's ``env_kwargs`` hold ``replan``; :mod:`sb3_diskill.moe.replanning`) gets the GIFs of
replanned episodes: the expert kept for the episode, its mean at every plan's observation, every plan rendered
(the env's ``render_episode`` with the plans' parameters (m, P) and the episode's randomness, e.g. whether the goal
switches; on a goal-switch task the GIF shows a solved episode in which the goal switched where there is one,
:func:`shown_episode`). The episodes' randomness is drawn from a generator of the export's seed
(:func:`replanned_mean_episodes`), so the rendered episode is the one whose success the card reports; the skills
of ``skills.gif`` all run in the same episode (the same randomness), and the card says whether each succeeds there.

A step-based run (PPO, :mod:`sb3_diskill.evaluate.step_based`) is exported under its step-based twin's name, with
its ``VecNormalize`` statistics in ``<env name>/vecnormalize.pkl`` and the run's hyperparameters in
``<env name>/config.yml``, where rl-zoo3's ``enjoy`` looks for them::

    python -m sb3_diskill.enjoy --algo ppo --env diskill/Reacher5LStep-v0 -f trained --exp-id 1 --no-render

and without a GIF (``save_episode`` renders black-box episodes).

"Best" is the seed with the highest mean return at the final checkpoint; only runs with a ``summary.json`` count.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import gymnasium as gym
import imageio.v3 as iio
import numpy as np
import torch as th
import yaml

import sb3_diskill_envs  # noqa: F401  (registers the diskill/ envs)
from sb3_diskill.analysis.diversity import evaluate_diversity
from sb3_diskill.analysis.envs import episode_randomness, has_env_attr
from sb3_diskill.analysis.evaluation import black_box_env, evaluate_black_box, expert_params
from sb3_diskill.analysis.protocol import execute_episodes, replans
from sb3_diskill.evaluate import step_based
from sb3_diskill.evaluate.specs import load_algo_class
from sb3_diskill.saving.atomic import atomic_write_text
from sb3_diskill_envs.rendering import TILE_GAP, save_episode, tile_episodes
from sb3_diskill_envs.tasks.goal_switch import SWITCH_INFO

if TYPE_CHECKING:
    from sb3_diskill_envs.mp.mujoco_black_box import MuJoCoBlackBoxEnv

#: Width (px) of the tiled frames of ``skills.gif``: GitHub shows a README image about 880 px wide, and a GIF's size
#: grows with its pixels (the first 5LR ``skills.gif``, three 480 px tiles, was 2.6 MB).
SKILLS_GIF_WIDTH = 960


def env_name(env_id: str) -> str:
    """rl-zoo3's folder name of an env id (``diskill/Reacher5L-v0`` -> ``diskill-Reacher5L-v0``)."""
    from rl_zoo3.utils import EnvironmentName  # rl_zoo3 patches gymnasium's TimeLimit on import (and takes ~0.4 s)

    return str(EnvironmentName(env_id))


def finished_runs(out: Path) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """(algo, env id) -> the finished runs under ``out``: their folder, seed and final mean return / success."""
    runs: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for summary_path in sorted(out.rglob("summary.json")):
        run_dir = summary_path.parent
        summary = json.loads(summary_path.read_text())
        if summary.get("status") != "ok" or not (run_dir / "model.zip").is_file():
            continue
        with np.load(run_dir / "evaluations.npz") as data:
            final_return = float(data["results"][-1].mean())
            final_success = float(data["successes"][-1].mean()) if "successes" in data.files else float("nan")
        entry = {"run_dir": run_dir, "summary": summary, "final_return": final_return, "final_success": final_success}
        runs.setdefault((summary["algo"], summary["env_id"]), []).append(entry)
    return runs


def replanned_mean_episodes(
    model: Any, env: Any, contexts: np.ndarray, experts: np.ndarray, seed: int, shared: bool = False
) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray, list[Any]]:
    """The closed-loop episodes of given experts' means on a replanning env, with the randomness each episode drew,
    so that :meth:`render_episode` can show exactly these episodes.

    The episodes' randomness (the env's ``draw_episodes``, e.g. whether a goal switches) comes from a generator of
    ``seed`` (:func:`~sb3_diskill.analysis.envs.episode_randomness`; the env's own generator is put back): the
    env's ``start_plans`` draws it first thing, so the rows drawn again from a generator of the same seed are the
    episodes'.

    :param model: the algorithm (a replanning one)
    :param env: its black-box env (replanning)
    :param contexts: (B, dc) start contexts
    :param experts: (B,) the expert of each episode, kept for the episode
    :param seed: seed of the episodes' randomness
    :param shared: every episode the same randomness (one batch of one episode each, all from ``seed``), e.g. the
        skills of one context side by side; else one batch, each row its own draw
    :return: returns (B,), infos, the plans' parameters (B, m, P) and each episode's randomness (a row of
        ``draw_episodes``, or None where the task has none)
    """
    policy, bb_env = model.policy, black_box_env(env)
    experts = np.asarray(experts, dtype=np.int64)
    groups = [np.array([i]) for i in range(len(contexts))] if shared else [np.arange(len(contexts))]
    results = []
    for rows in groups:
        with episode_randomness(bb_env, int(seed)):
            experts_t = th.as_tensor(experts[rows], device=policy.device)
            results.append(execute_episodes(policy, bb_env, contexts[rows], experts_t, sample=False))
    returns = np.concatenate([r[0] for r in results])
    infos = {key: np.concatenate([np.asarray(r[1][key]) for r in results]) for key in results[0][1]}
    params = np.concatenate([r[2] for r in results])  # (B, m, P)
    drawn = None
    if has_env_attr(bb_env, "draw_episodes"):
        drawn = bb_env.draw_episodes(1 if shared else len(contexts), np.random.default_rng(int(seed)))
    episodes = [None if drawn is None else drawn[0 if shared else i] for i in range(len(contexts))]
    return returns, infos, params, episodes


def solved_replanned_episode(
    model: Any, env: Any, n_candidates: int = 64, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, Any, bool]:
    """:func:`solved_episode` on a replanning env: the experts the protocol draws from the gating at
    ``n_candidates`` seeded contexts, their replanned episodes (:func:`replanned_mean_episodes`), and the one
    :func:`shown_episode` picks (a solved one in which the goal switched first).

    :param model: the algorithm (a replanning one)
    :param env: its black-box env
    :param n_candidates: contexts tried (one batch, plan by plan)
    :param seed: seed of the contexts, the expert choice and the episodes' randomness
    :return: context (dc,), the plans' parameters (m, P), the episode's randomness (for ``render_episode``'s
        ``episode``; None: the task has none), whether it is solved
    """
    result = evaluate_black_box(model, env, n_candidates, np.random.default_rng(seed))  # the experts pi(o|c) draws
    returns, infos, params, episodes = replanned_mean_episodes(model, env, result.contexts, result.experts, seed)
    index, solved = shown_episode(returns, infos)
    return result.contexts[index], params[index], episodes[index], solved


def shown_episode(returns: np.ndarray, infos: dict[str, np.ndarray]) -> tuple[int, bool]:
    """Which of a batch of candidate episodes a GIF shows: the first solved one in which the goal switched
    (``infos["goal_switched"]``, :mod:`sb3_diskill_envs.tasks.goal_switch`: a replanned skill reacting to the
    change), else the first solved one, else the one of the highest return.

    :param returns: (B,) the episodes' returns
    :param infos: their infos (``success``; ``goal_switched`` where the task has it)
    :return: the episode's index and whether it is solved
    """
    success = np.asarray(infos["success"], dtype=bool)  # (B,)
    switched = np.asarray(infos.get(SWITCH_INFO, np.zeros_like(success)), dtype=bool)  # (B,)
    for candidates in (np.flatnonzero(success & switched), np.flatnonzero(success)):
        if len(candidates):
            return int(candidates[0]), True
    return int(np.argmax(returns)), False


def save_replanned_episode(
    path: Path, env: Any, context: np.ndarray, params: np.ndarray, episode: Any, every: int | None = None
) -> int:
    """Render one replanned episode, all its plans, into a GIF or video (as
    :func:`~sb3_diskill_envs.rendering.save_episode` does one primitive).

    :param path: output file (``.gif`` or a video suffix)
    :param env: the replanning MuJoCo env made with ``render_mode="rgb_array"``
    :param context: (dc,) start context
    :param params: (m, P) every plan's parameters
    :param episode: the episode's randomness (:func:`replanned_mean_episodes`; None: the task has none)
    :param every: physics steps between frames (default: about ``render_fps`` frames per second)
    :return: number of frames written
    """
    base = env.unwrapped
    frames = base.render_episode(context, params, every=every, episode=episode)  # (F, H, W, 3)
    return _write_frames(path, base, frames, every)


def _write_frames(path: Path, base: Any, frames: np.ndarray, every: int | None) -> int:
    """Write frames in real time (save_episode's speed): ``render_fps``, or one frame per ``every`` physics steps."""
    fps = base.metadata.get("render_fps", 25) if every is None else 1.0 / (every * base.model.opt.timestep)
    if Path(path).suffix.lower() == ".gif":
        iio.imwrite(path, frames, duration=1000.0 / fps, loop=0)
    else:
        iio.imwrite(path, frames, fps=fps)
    return len(frames)


def solved_episode(model: Any, env: Any, n_candidates: int = 64, seed: int = 0) -> tuple[np.ndarray, np.ndarray, bool]:
    """A context the model solves and the parameters it executes there (the paper's evaluation protocol).

    :param model: the algorithm
    :param env: its black-box env
    :param n_candidates: contexts tried (one batched ``execute``)
    :param seed: seed of the contexts and the expert choice
    :return: context (dc,), parameters (P,), whether it is solved (else the highest-return candidate)
    """
    result = evaluate_black_box(model, env, n_candidates, np.random.default_rng(seed))
    solved = np.flatnonzero(result.successes)
    index = int(solved[0]) if len(solved) else int(np.argmax(result.returns))
    policy = model.policy

    with th.no_grad():
        contexts = policy._as_contexts(result.contexts[index : index + 1])  # (1, dc)
        experts = th.as_tensor(result.experts[index : index + 1])  # (1,) the expert the protocol chose
        params = expert_params(policy, contexts, experts, sample=False)  # (1, P)
    return result.contexts[index], params.cpu().numpy()[0], bool(len(solved))


def diverse_episodes(
    model: Any, env: Any, n_candidates: int = 64, seed: int = 0, max_skills: int = 4
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]] | None:
    """The successful skills of the model in one context, for a side-by-side GIF of its diversity.

    Among ``n_candidates`` seeded contexts, the one with the most distinct solution modes among its successful
    skills (then the most successful skills; :func:`~sb3_diskill.analysis.diversity.evaluate_diversity`), and the
    mean parameters of those skills, one skill per mode first.

    :param model: the algorithm
    :param env: its black-box env
    :param n_candidates: contexts tried
    :param seed: seed of the contexts
    :param max_skills: at most this many episodes
    :return: contexts (B, dc) (the same context B times), parameters (B, P) and a description; None when no
        candidate has two successful skills. A replanning model: the plans' parameters (B, m, P) of the skills'
        replanned episodes, all with the same randomness (:func:`replanned_mean_episodes` from ``seed``), the
        description with ``episode`` (that randomness, for ``render_episode``) and ``success`` (whether each skill
        succeeds in it)
    """
    bb_env = black_box_env(env)
    contexts = np.asarray(bb_env.sample_contexts(n_candidates, np.random.default_rng(seed)), dtype=np.float64)
    result = evaluate_diversity(model, bb_env, contexts)
    modes = np.nan_to_num(result.n_modes, nan=0.0)  # (n,)
    best = int(np.lexsort((result.n_successful, modes))[-1])  # most modes, then most skills
    if result.n_successful[best] < 2:
        return None
    experts = np.flatnonzero(result.successful[best])  # (S,)
    labels = result.modes[best, experts]
    order = np.argsort([label in labels[:i] for i, label in enumerate(labels)], kind="stable")  # new modes first
    experts = experts[order][:max_skills]
    names = tuple(getattr(bb_env, "mode_names", ()) or ())
    description = {
        "context": contexts[best].tolist(),
        "experts": experts.tolist(),
        "modes": [names[m] if 0 <= m < len(names) else None for m in result.modes[best, experts].tolist()],
    }
    if replans(bb_env):  # the skills' replanned episodes, all in one episode (the same randomness)
        skill_contexts = np.repeat(contexts[best : best + 1], len(experts), axis=0)  # (B, dc)
        _, infos, params, episodes = replanned_mean_episodes(model, bb_env, skill_contexts, experts, seed, shared=True)
        description["success"] = np.asarray(infos["success"], dtype=bool).tolist()
        description["episode"] = None if episodes[0] is None else np.asarray(episodes[0]).tolist()
        return skill_contexts, params, description
    policy = model.policy
    with th.no_grad():
        context_t = policy._as_contexts(np.repeat(contexts[best : best + 1], len(experts), axis=0))  # (B, dc)
        params_t = expert_params(policy, context_t, th.as_tensor(experts), sample=False)  # (B, P)
    return context_t.cpu().numpy(), params_t.cpu().numpy(), description


def save_skills_gif(
    path: Path,
    env_id: str,
    env_kwargs: dict[str, Any],
    contexts: np.ndarray,
    params: np.ndarray,
    episode: Any = None,
) -> int:
    """Several skills side by side in one GIF, in square tiles that fill :data:`SKILLS_GIF_WIDTH` (at most the
    env's default 480 px), at every other frame of ``episode.gif`` (the same real-time speed).

    :param path: the GIF
    :param env_id: a MuJoCo black-box task
    :param env_kwargs: its keyword arguments (the run's)
    :param contexts: (S, dc), one per skill
    :param params: (S, P), one per skill; a replanning env: (S, m, P), every plan of each skill's episode
    :param episode: a replanning env: the episodes' randomness, the same for every skill (:func:`diverse_episodes`'s
        ``episode``; None: the task has none)
    :return: number of frames written
    """
    side = min(480, (SKILLS_GIF_WIDTH - TILE_GAP * (len(contexts) - 1)) // len(contexts))
    env = gym.make(env_id, render_mode="rgb_array", **{**env_kwargs, "width": side, "height": side})
    try:
        base = cast("MuJoCoBlackBoxEnv", env.unwrapped)  # a MuJoCo black-box task
        every = 2 * base.render_every
        if np.ndim(params) == 3:  # replanned episodes: every plan of each
            row = None if episode is None else np.asarray(episode)
            tiles = [base.render_episode(c, p, every=every, episode=row) for c, p in zip(contexts, params, strict=True)]
            return _write_frames(path, base, tile_episodes(tiles), every)
        return save_episode(path, env, contexts, params, every=every)
    finally:
        env.close()


def export_trained(
    out: Path,
    trained: Path,
    gif: bool = True,
    log: Callable[[str], None] = print,
    algos: Sequence[str] | None = None,
    envs: Sequence[str] | None = None,
) -> list[dict[str, Any]]:
    """Copy the best seed's model of every (algorithm, task) under ``out`` into ``trained`` (see the module).

    :param out: a results folder of ``python -m sb3_diskill.evaluate``
    :param trained: where the models go
    :param gif: also render ``episode.gif`` (needs an offscreen OpenGL without a display)
    :param log: where messages go
    :param algos: only these algorithms (None: all found), as ``evaluate``'s ``--algos``: an algorithm whose seeds
        have all finished can be exported while the others of its campaign still run
    :param envs: only these tasks (None: all found)
    :return: the cards written
    """
    cards = []
    for (algo, env_id), runs in sorted(finished_runs(out).items()):
        if (algos is not None and algo not in algos) or (envs is not None and env_id not in envs):
            continue
        best = max(runs, key=lambda run: run["final_return"])
        is_step_based = algo in step_based.STEP_BASED_ALGOS
        # a step-based model runs on the twin: rl-zoo3's layout under the twin's name, VecNormalize in <name>/
        name = env_name(step_based.step_twin(env_id) if is_step_based else env_id)
        folder = trained / algo / f"{name}_1"
        folder.mkdir(parents=True, exist_ok=True)
        target = folder / f"{name}.zip"
        shutil.copyfile(best["run_dir"] / "model.zip", target)
        statistics = best["run_dir"] / step_based.VEC_NORMALIZE_FILE
        config = json.loads((best["run_dir"] / "config.json").read_text())
        if is_step_based:
            # rl-zoo3's enjoy normalises observations only where <name>/config.yml says `normalize`
            (folder / name).mkdir(exist_ok=True)
            saved = {"policy": config.get("policy"), **config.get("hyperparams", {}), **config.get("vec_env", {})}
            atomic_write_text(folder / name / "config.yml", yaml.safe_dump(dict(sorted(saved.items()))))
            if statistics.is_file():
                shutil.copyfile(statistics, folder / name / step_based.VEC_NORMALIZE_FILE)
        card: dict[str, Any] = {
            "algo": algo,
            "env_id": env_id,
            "seed": best["summary"]["seed"],
            "budget": best["summary"]["budget"],
            "episodes": best["summary"].get("episodes", best["summary"]["num_timesteps"]),
            "final_mean_return": best["final_return"],
            "final_success_rate": best["final_success"],
            "seeds_compared": sorted(run["summary"]["seed"] for run in runs),
            "commits": _commits(best["run_dir"]),
            "results_folder": str(out),
            "hyperparams": config.get("hyperparams"),
            "env_kwargs": config.get("env_kwargs"),
        }
        if gif and is_step_based:
            log(f"{algo} on {env_id}: no episode.gif (save_episode renders black-box episodes)")
        elif gif:
            model = load_algo_class(algo).load(target, safe=True, device="cpu")
            env = gym.make(env_id, render_mode="rgb_array", **config.get("env_kwargs", {}))
            if replans(env.unwrapped):  # a replanned episode: every plan, with the episode's randomness
                context, params, episode, solved = solved_replanned_episode(model, env)
                frames = save_replanned_episode(folder / "episode.gif", env, context, params, episode)
                card["gif"] = {"context": context.tolist(), "solved": solved, "frames": frames, "plans": len(params)}
                card["gif"]["episode"] = None if episode is None else np.asarray(episode).tolist()  # e.g. goal switched
            else:
                context, params, solved = solved_episode(model, env)
                frames = save_episode(folder / "episode.gif", env, context, params)
                card["gif"] = {"context": context.tolist(), "solved": solved, "frames": frames}
            skills = diverse_episodes(model, env)  # None for one expert (BBRL) or fewer than 2 successful skills
            if skills is not None:
                save_skills_gif(
                    folder / "skills.gif",
                    env_id,
                    config.get("env_kwargs", {}),
                    skills[0],
                    skills[1],
                    episode=skills[2].get("episode"),
                )
                card["skills_gif"] = skills[2]
            env.close()
        atomic_write_text(folder / "card.json", json.dumps(card, indent=2, default=str))
        log(
            f"{algo} on {env_id}: seed {card['seed']} of {card['seeds_compared']} (final return "
            f"{card['final_mean_return']:.4g}, success {card['final_success_rate']:.2f}) -> {target}"
        )
        cards.append(card)
    if not cards:
        which = "" if algos is None and envs is None else f" of --algos {algos} --envs {envs}"
        log(f"no finished run{which} (summary.json and model.zip) under {out}: nothing exported")
    return cards


def _commits(run_dir: Path) -> list[str]:
    path = run_dir / "attempts.jsonl"
    if not path.is_file():
        return []
    commits = [json.loads(line).get("commit") for line in path.read_text().splitlines() if line.strip()]
    return list(dict.fromkeys(c for c in commits if c))
