"""SB3 monitor rows for black-box episodes: a batch of episodes written as ``Monitor.step`` writes one episode."""

from __future__ import annotations

import time
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper, VecMonitor


def episode_monitor(env: VecEnv | None, owner: str) -> Monitor | VecMonitor | None:
    """The monitor that records a VecEnv's episodes: a ``VecMonitor`` around the VecEnv, else the ``Monitor``
    around the first env of a ``DummyVecEnv`` (rl-zoo3's ``make_vec_env`` and SB3's ``_wrap_env`` put one
    there). None when there is none or it lives in another process (``SubprocVecEnv``: warned about).

    :param env: the algorithm's env
    :param owner: who asks (the algorithm's class name), for the warning
    :return: the monitor, or None
    """
    while isinstance(env, VecEnvWrapper):  # VecNormalize, VecMonitor, ... around the VecEnv
        if isinstance(env, VecMonitor):
            return env
        env = env.venv
    if not isinstance(env, DummyVecEnv):
        if env is not None and any(env.env_is_wrapped(Monitor, indices=[0])):
            warnings.warn(
                f"{owner} writes monitor rows only through a Monitor in this process: the one in "
                f"{type(env).__name__} gets none (use a DummyVecEnv, rl-zoo3's default, or a VecMonitor)",
                UserWarning,
                stacklevel=2,
            )
        return None
    wrapper = env.envs[0]
    while isinstance(wrapper, gym.Wrapper):
        if isinstance(wrapper, Monitor):
            return wrapper
        wrapper = wrapper.env
    return None


def record_monitor_rows(
    monitor: Monitor | VecMonitor | None, returns: np.ndarray, infos: dict[str, np.ndarray]
) -> None:
    """Record a batch of episodes in the env's monitor, one row each, as ``Monitor.step`` does at an episode end.

    The row is SB3's: ``r`` (return, rounded to 6 digits), ``l`` (length: simulator steps, ``trajectory_length``;
    0 for episodes rejected or punished before simulation, and on the bandit), ``t`` (seconds since the
    monitor was made; one time for the whole batch) and the monitor's ``info_keywords`` (``is_success`` reads
    ``success``). The monitor file (``<n>.monitor.csv``, rl-zoo3's ``0.monitor.csv``) gets the batch through
    SB3's ``ResultsWriter`` in one write and one flush, so ``rl_zoo3.plots.plot_train`` and SB3's
    ``load_results`` read it. A ``Monitor``'s in-memory lists (``get_episode_rewards`` ...) are left alone: runs
    have millions of episodes; a ``VecMonitor`` counts them (``episode_count``).

    :param monitor: from :func:`episode_monitor` (None: nothing is recorded)
    :param returns: (M,) episode returns
    :param infos: name -> (M,) per-episode arrays
    """
    if monitor is None:
        return
    num = len(returns)
    lengths = np.asarray(infos.get("trajectory_length", np.zeros(num)), dtype=np.int64).reshape(num)  # (M,)
    elapsed = round(time.time() - monitor.t_start, 6)
    if isinstance(monitor, VecMonitor):
        monitor.episode_count += num
    writer = monitor.results_writer
    if writer is None:  # a Monitor without a file (SB3 wraps a plain env in one)
        return
    columns: dict[str, list[Any]] = {
        "r": [round(value, 6) for value in np.asarray(returns, dtype=np.float64).tolist()],
        "l": lengths.tolist(),
        "t": [elapsed] * num,
    }
    for key in tuple(writer.logger.fieldnames)[3:]:  # the monitor's info_keywords (typeshed: a Collection)
        source = "success" if key == "is_success" and key not in infos else key
        if source not in infos:
            raise KeyError(f"the monitor records info keyword {key!r}; the episodes' infos have {sorted(infos)}")
        columns[key] = np.asarray(infos[source]).tolist()
    names = list(columns)
    writer.logger.writerows(dict(zip(names, row, strict=True)) for row in zip(*columns.values(), strict=True))
    writer.file_handler.flush()
