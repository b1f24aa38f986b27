"""What DiSkilL and BBRL share as SB3 algorithms on black-box (contextual episodic) envs.

One black-box ``step`` is one episode, so ``num_timesteps`` counts episodes; callbacks get one
``on_step`` per episode (as SB3's on-policy algorithms call it once per environment step), so
``EvalCallback(eval_freq=...)`` and ``CheckpointCallback(save_freq=...)`` count episodes too.
"""

from __future__ import annotations

import time
from typing import Any, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import safe_mean

SelfBlackBoxAlgorithm = TypeVar("SelfBlackBoxAlgorithm", bound="BlackBoxAlgorithm")


class BlackBoxAlgorithm(BaseAlgorithm):
    """Base class: env access through ``sample_contexts`` / ``execute``, the learn loop and logging.

    Subclasses implement :meth:`_iteration`, which collects one batch of episodes and updates the
    policy, returning (returns (M,), infos, stats).

    :param policy: the policy class or its alias
    :param env: a black-box env or its id (made with plain ``gym.make``)
    :param learning_rate: learning rate of the policy's main optimiser (or a schedule)
    :param policy_kwargs: extra keyword arguments of the policy
    :param stats_window_size: window of the rolling episode statistics
    :param tensorboard_log: TensorBoard log folder (None: no TensorBoard)
    :param verbose: 0 none, 1 training logs
    :param device: torch device
    :param seed: random seed
    """

    def __init__(
        self,
        policy: str | type[BasePolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule,
        *,
        policy_kwargs: dict[str, Any] | None,
        stats_window_size: int,
        tensorboard_log: str | None,
        verbose: int,
        device: th.device | str,
        seed: int | None,
    ) -> None:
        if isinstance(env, str):
            env = gym.make(env)
        super().__init__(
            policy,
            env,
            learning_rate,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            supported_action_spaces=(spaces.Box,),
        )

    @staticmethod
    def _check_integers(minimum: int, **values: float) -> None:
        """Raise a ValueError naming the first argument that is not an integer >= ``minimum``.

        :param minimum: smallest allowed value
        :param values: argument name -> value
        """
        for name, value in values.items():
            if int(value) != value or value < minimum:
                raise ValueError(f"{name} must be an integer >= {minimum}, got {value}")

    def _black_box(self, method: str, *args: Any) -> Any:
        assert self.env is not None, "the algorithm needs an env to learn"
        return self.env.env_method(method, *args, indices=[0])[0]

    def _sample_contexts(self, n: int) -> np.ndarray:
        # A fresh generator seeded from ours: the env may live in another process (SubprocVecEnv).
        return self._black_box("sample_contexts", n, np.random.default_rng(self._rng.integers(2**63)))

    def _execute(self, contexts: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        return self._black_box("execute", contexts, params)

    def _time(self, name: str, start: float) -> float:
        now = time.perf_counter()
        self._timings[name] = self._timings.get(name, 0.0) + now - start
        return now

    def _iteration(self, callback: BaseCallback) -> bool:
        raise NotImplementedError

    def _on_episodes(self, callback: BaseCallback, returns: np.ndarray, infos: dict[str, np.ndarray]) -> bool:
        """Count the episodes, remember their statistics and fire one ``on_step`` per episode."""
        self._last_returns = returns
        self._last_infos = infos
        self._sim_steps += int(np.sum(infos.get("trajectory_length", 0)))
        self.ep_info_buffer.extend({"r": float(r), "l": 1} for r in returns[-self._stats_window_size :])
        self.ep_success_buffer.extend(np.asarray(infos["success"], dtype=bool)[-self._stats_window_size :].tolist())
        continue_training = True
        for _ in range(len(returns)):
            self.num_timesteps += 1
            callback.update_locals({"returns": returns, "infos": infos})
            if not callback.on_step():
                continue_training = False
        return continue_training

    def learn(
        self: SelfBlackBoxAlgorithm,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfBlackBoxAlgorithm:
        """Train for ``total_timesteps`` episodes.

        :param total_timesteps: number of episodes to execute (whole iterations are run)
        :param callback: SB3 callback(s), called once per episode and at the iteration boundaries
        :param log_interval: log every ``log_interval`` iterations (None: never)
        :param tb_log_name: name of the TensorBoard run (default: the algorithm's class name)
        :param reset_num_timesteps: start the episode count (and the TensorBoard run) anew
        :param progress_bar: show a progress bar (needs tqdm and rich)
        :return: the trained model
        """
        tb_log_name = tb_log_name or type(self).__name__
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        callback.on_training_start(locals(), globals())
        iteration = 0
        while self.num_timesteps < total_timesteps:
            callback.on_rollout_start()
            self._timings = {}
            start = time.perf_counter()
            continue_training = self._iteration(callback)
            self._timings["iteration"] = time.perf_counter() - start
            callback.on_rollout_end()
            iteration += 1
            self._n_updates += 1
            self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
            if log_interval is not None and iteration % log_interval == 0:
                self._dump_logs(iteration)
            if not continue_training:
                break
        callback.on_training_end()
        return self

    def _dump_logs(self, iteration: int) -> None:
        elapsed = max(time.time_ns() - self.start_time, 1) / 1e9
        returns, infos = self._last_returns, self._last_infos
        self.logger.record("rollout/ep_rew_mean", float(np.mean(returns)))
        self.logger.record("rollout/ep_rew_max", float(np.max(returns)))
        self.logger.record("rollout/success_rate", float(np.mean(infos["success"])))
        self.logger.record("rollout/executed_rate", float(np.mean(infos["executed"])))
        self.logger.record("rollout/ep_rew_mean_window", safe_mean([ep["r"] for ep in self.ep_info_buffer]))
        for key, value in self._train_stats.items():
            self.logger.record(f"train/{key}", value)
        self.logger.record("train/n_updates", self._n_updates)
        self.logger.record("time/iterations", iteration, exclude="tensorboard")
        self.logger.record("time/fps", int((self.num_timesteps - self._num_timesteps_at_start) / elapsed))
        self.logger.record("time/time_elapsed", int(elapsed), exclude="tensorboard")
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.record("time/sim_steps", self._sim_steps)
        for key, value in self._timings.items():
            self.logger.record(f"time/{key}_s", value)
        self.logger.dump(step=self.num_timesteps)

    def _init_black_box_state(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)
        self._sim_steps = 0
        self._n_updates = 0
        self._timings: dict[str, float] = {}
        self._train_stats: dict[str, float] = {}
        self._last_returns = np.zeros(1)
        self._last_infos: dict[str, np.ndarray] = {"success": np.zeros(1), "executed": np.zeros(1)}

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_last_infos", "_last_returns", "_timings"]

    @staticmethod
    def _as_tensor(array: np.ndarray, like: th.Tensor) -> th.Tensor:
        return th.as_tensor(array, dtype=like.dtype, device=like.device)
